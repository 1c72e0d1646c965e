"""The edge model behind the model interface the fit uses (:mod:`cubli_sysid.models`).

:data:`EDGE_MODEL` gathers what a fit needs of the edge model, parameter names and units,
the map between parameters and vectors, the sampled-data FRF of shape (ny, nu, F) with
its sensitivities, the identifiability check and the nominal values, in the form every
model of the workbench shares (:class:`cubli_sysid.models.PlantModel`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.edge.identifiability import Identifiability, identifiability
from cubli_sysid.edge.model import frf_sampled, frf_sampled_sensitivity
from cubli_sysid.edge.params import (
    FIT_PARAMETERS,
    NOMINAL,
    OUTPUT_UNITS,
    OUTPUTS,
    PARAM_INFO,
    EdgeParams,
    ParamInfo,
    format_params,
    params_from_mapping,
)

#: Upper bound of a fitted input delay [s].
TAU_MAX = 0.2


@dataclass(frozen=True)
class EdgeModel:
    """The sampled-data (ZOH) edge model ``u -> (theta_h, omega_h, omega_w)``.

    Attributes
    ----------
    name : str
        ``"edge"``, recorded in fit files.
    description : str
        One line for reports.
    inputs, outputs : tuple of str
        Signal names of the columns and rows of the FRF.
    input_units, output_units : dict
        Their units.
    param_info : dict of str to ParamInfo
        Every parameter's unit and meaning.
    fit_parameters : tuple of str
        Parameters a fit may estimate.
    default_free : tuple of str
        Free by default (``K_m`` is fixed: the datasheet value).
    nominal : EdgeParams
    """

    name: str = "edge"
    description: str = "Cubli on an edge, sampled-data (zero-order hold) model"
    inputs: tuple[str, ...] = ("u",)
    outputs: tuple[str, ...] = OUTPUTS
    input_units: Mapping[str, str] = field(default_factory=lambda: {"u": "A"})
    output_units: Mapping[str, str] = field(default_factory=lambda: dict(OUTPUT_UNITS))
    param_info: Mapping[str, ParamInfo] = field(default_factory=lambda: dict(PARAM_INFO))
    fit_parameters: tuple[str, ...] = FIT_PARAMETERS
    default_free: tuple[str, ...] = ("C_w", "Theta", "Theta_w", "l_h")
    nominal: EdgeParams = NOMINAL

    # ------------------------------------------------------------------ parameters

    def value(self, params: EdgeParams, name: str) -> float:
        """The value of parameter ``name`` [its unit]."""
        return float(getattr(params, name))

    def to_vector(self, params: EdgeParams, names: Sequence[str]) -> np.ndarray:
        """``[params.name for name in names]`` as an array [SI units]."""
        return np.array([getattr(params, n) for n in names], dtype=float)

    def from_vector(self, params: EdgeParams, names: Sequence[str],
                    x: np.ndarray) -> EdgeParams:
        """``params`` with ``names`` set to ``x`` (validated; CubliError outside the domain)."""
        return params.replace(**{n: float(v) for n, v in zip(names, x, strict=True)})

    def with_values(self, params: EdgeParams, values: Mapping[str, float]) -> EdgeParams:
        """``params`` with some values changed (validated)."""
        return params.replace(**{k: float(v) for k, v in values.items()})

    def as_dict(self, params: EdgeParams) -> dict[str, float]:
        """Every parameter as ``{name: value}``."""
        return params.as_dict()

    def from_mapping(self, doc: Mapping, origin: str = "parameters") -> EdgeParams:
        """Parameters from a parsed parameter file (``[parameters]`` table)."""
        return params_from_mapping(doc, origin)

    def from_values(self, values: Mapping[str, float]) -> EdgeParams:
        """Parameters from ``{name: value}`` (missing ones nominal)."""
        return EdgeParams(**dict(values))

    def format(self, params: EdgeParams, description: str = "",
               sources: Mapping[str, str] | None = None) -> str:
        """The TOML text of a parameter file."""
        return format_params(params, description, sources)

    def coordinate(self, name: str) -> str:
        """How a fit searches ``name``: ``"log"`` (positive) or ``"linear"`` (tau)."""
        return "linear" if name == "tau" else "log"

    def linear_scale(self, name: str, fs: float) -> float:
        """Unit step of a linear coordinate [its unit]: one sample for ``tau``."""
        return 1.0 / float(fs)

    def linear_bounds(self, name: str) -> tuple[float, float]:
        """Search range of a linear coordinate [its unit]: ``tau`` in 0 .. :data:`TAU_MAX`."""
        return 0.0, TAU_MAX

    def fit_description(self, params: EdgeParams, free: Sequence[str], fs: float) -> str:
        """One line on the model a fit used, for the fit file."""
        delay = ("input delay tau fitted" if "tau" in free else
                 f"input delay tau = {params.tau:g} s fixed")
        return f"sampled-data edge model (zero-order hold at fs = {fs:g} Hz, {delay})"

    # ------------------------------------------------------------------ responses

    def frf(self, params: EdgeParams, f: np.ndarray, fs: float) -> np.ndarray:
        """Sampled-data FRF, shape (ny, nu, F) = (3, 1, F) [rad/A, rad/(s A), rad/(s A)]."""
        return frf_sampled(params, f, fs)[:, None, :]

    def frf_sensitivity(self, params: EdgeParams, f: np.ndarray, fs: float,
                        names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """FRF (3, 1, F) and its derivatives (n, 3, 1, F) per unit of each parameter."""
        G, dG = frf_sampled_sensitivity(params, f, fs, names)
        return G[:, None, :], dG[:, :, None, :]

    def identifiability(self, params: EdgeParams, names: Sequence[str], f: np.ndarray,
                        fs: float, rows: Sequence[int]) -> Identifiability:
        """Local identifiability of ``names`` from the vec(G) elements ``rows``."""
        return identifiability(params, names, f, fs, outputs=list(rows))


#: The edge model.
EDGE_MODEL = EdgeModel()
