"""The model interface the fit uses, and the models of the workbench.

A model (:class:`PlantModel`) is what a grey-box fit needs of a physical model: the names,
units and meanings of its parameters and the map between a parameter object and a vector;
its sampled-data FRF at given frequencies with shape (ny, nu, F) (outputs, inputs, lines)
and the derivatives of that FRF; the local identifiability of a free set; nominal values;
and the text of a parameter file (:mod:`cubli_sysid.io.params` reads and writes the files).
The edge model (:data:`cubli_sysid.edge.plant.EDGE_MODEL`) and the corner model
(:data:`cubli_sysid.corner.plant.CORNER_MODEL`) implement it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from cubli_sysid.corner.plant import CORNER_MODEL
from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError


class PlantModel(Protocol):
    """What the fit uses of a model (see the module docstring)."""

    name: str
    description: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    input_units: Mapping[str, str]
    output_units: Mapping[str, str]
    param_info: Mapping[str, Any]
    fit_parameters: tuple[str, ...]
    default_free: tuple[str, ...]
    nominal: Any

    def value(self, params: Any, name: str) -> float: ...

    def to_vector(self, params: Any, names: Sequence[str]) -> np.ndarray: ...

    def from_vector(self, params: Any, names: Sequence[str], x: np.ndarray) -> Any: ...

    def with_values(self, params: Any, values: Mapping[str, float]) -> Any: ...

    def as_dict(self, params: Any) -> dict[str, float]: ...

    def from_mapping(self, doc: Mapping, origin: str = "parameters") -> Any: ...

    def from_values(self, values: Mapping[str, float]) -> Any: ...

    def format(self, params: Any, description: str = "",
               sources: Mapping[str, str] | None = None) -> str: ...

    def coordinate(self, name: str) -> str: ...

    def linear_scale(self, name: str, fs: float) -> float: ...

    def linear_bounds(self, name: str) -> tuple[float, float]: ...

    def fit_description(self, params: Any, free: Sequence[str], fs: float) -> str: ...

    def frf(self, params: Any, f: np.ndarray, fs: float) -> np.ndarray: ...

    def frf_sensitivity(self, params: Any, f: np.ndarray, fs: float,
                        names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]: ...

    def identifiability(self, params: Any, names: Sequence[str], f: np.ndarray, fs: float,
                        rows: Sequence[int]) -> Any: ...


#: The models by name.
MODELS: dict[str, PlantModel] = {EDGE_MODEL.name: EDGE_MODEL, CORNER_MODEL.name: CORNER_MODEL}


def get_model(name: str) -> PlantModel:
    """The model called ``name`` (CubliError listing the known ones)."""
    try:
        return MODELS[name]
    except KeyError:
        raise CubliError(f"unknown model {name!r}; known: {', '.join(MODELS)}") from None


def model_for(inputs: Sequence[str], outputs: Sequence[str]) -> PlantModel:
    """The model whose inputs and outputs an FRF has.

    A model fits when it has as many inputs as the FRF (names must match for several
    inputs; a single input may have any name) and at least one of the FRF's outputs.

    Raises
    ------
    CubliError
        No model fits; the message lists the models and their signals.
    """
    inputs, outputs = tuple(inputs), tuple(outputs)
    for m in MODELS.values():
        same_inputs = len(m.inputs) == len(inputs) and (len(inputs) == 1
                                                         or m.inputs == inputs)
        if same_inputs and any(o in m.outputs for o in outputs):
            return m
    known = "; ".join(f"{m.name}: {', '.join(m.inputs)} -> {', '.join(m.outputs)}"
                      for m in MODELS.values())
    raise CubliError(f"no model has inputs {', '.join(inputs)} and outputs "
                     f"{', '.join(outputs)}; known models: {known}")
