"""State-space models of a fit as MAT-file variables and as JSON (docs/export.md)."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import numpy as np

from cubli_sysid.edge.statespace import StateSpaceModel

#: Schema of the state-space JSON.
SCHEMA = "cubli-sysid/statespace"
SCHEMA_VERSION = 1


def statespace_variables(discrete: StateSpaceModel, continuous: StateSpaceModel,
                         parameters: Mapping[str, float] | None = None,
                         source: str = "") -> dict[str, object]:
    """MATLAB variables of the discrete and the continuous model.

    Returns
    -------
    dict
        Discrete: ``A_d, B_d, C_d, D_d``, ``Ts`` [s], ``StateName_d``, ``StateUnit_d``;
        continuous: ``A_c, B_c, C_c, D_c``, ``InputDelay_c`` [s], ``StateName_c``,
        ``StateUnit_c``; both: ``InputName``, ``InputUnit``, ``OutputName``,
        ``OutputUnit`` (cell columns); ``ParameterName`` (cell) and ``ParameterValue``
        [SI] of the fitted model; ``Notes``. ``ss(A_d, B_d, C_d, D_d, Ts)`` and
        ``ss(A_c, B_c, C_c, D_c, 'InputDelay', InputDelay_c)`` rebuild the models.
    """
    params = dict(parameters or {})
    out: dict[str, object] = {}
    for m, sfx in ((discrete, "_d"), (continuous, "_c")):
        out.update({f"A{sfx}": m.A, f"B{sfx}": m.B, f"C{sfx}": m.C, f"D{sfx}": m.D,
                    f"StateName{sfx}": list(m.state_names),
                    f"StateUnit{sfx}": list(m.state_units)})
    out["Ts"] = float(discrete.dt)
    out["InputDelay_c"] = float(continuous.input_delay)
    out.update({"InputName": list(discrete.input_names), "InputUnit": list(discrete.input_units),
                "OutputName": list(discrete.output_names),
                "OutputUnit": list(discrete.output_units)})
    if params:
        out["ParameterName"] = list(params)
        out["ParameterValue"] = np.array(list(params.values()), dtype=float)
    out["Notes"] = ("fitted model exported by cubli-sysid" + (f" from {source}" if source
                                                             else "")
                    + "; discrete: zero-order hold at 1/Ts, delay in states u_k-i")
    return out


def _model_doc(m: StateSpaceModel) -> dict:
    return {
        "A": np.asarray(m.A, dtype=float).tolist(), "B": np.asarray(m.B, dtype=float).tolist(),
        "C": np.asarray(m.C, dtype=float).tolist(), "D": np.asarray(m.D, dtype=float).tolist(),
        "dt": float(m.dt), "input_delay": float(m.input_delay),
        "states": list(m.state_names), "state_units": list(m.state_units),
        "inputs": list(m.input_names), "input_units": list(m.input_units),
        "outputs": list(m.output_names), "output_units": list(m.output_units),
    }


def statespace_document(discrete: StateSpaceModel, continuous: StateSpaceModel,
                        model_name: str = "edge",
                        parameters: Mapping[str, float] | None = None,
                        source: Mapping[str, object] | None = None) -> dict:
    """The state-space JSON document (``schema = "cubli-sysid/statespace"``).

    Keys: ``schema``, ``schema_version``, ``model_name``, ``discrete`` and ``continuous``
    (each ``{A, B, C, D, dt, input_delay, states, state_units, inputs, input_units, outputs,
    output_units}``; ``dt = 0`` for the continuous one), ``parameters`` (``{name: value}``
    [SI]), ``source`` (fit file name and SHA-256) and ``tool_version``.
    """
    from cubli_sysid import __version__

    return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "model_name": model_name,
            "discrete": _model_doc(discrete), "continuous": _model_doc(continuous),
            "parameters": {k: float(v) for k, v in (parameters or {}).items()},
            "source": dict(source or {}), "tool_version": __version__}


def model_from_document(doc: Mapping, which: str = "discrete") -> StateSpaceModel:
    """The :class:`StateSpaceModel` ``which`` (``"discrete"`` or ``"continuous"``) of a
    state-space JSON document."""
    d = doc[which]
    return StateSpaceModel(
        np.asarray(d["A"], dtype=float).reshape(len(d["states"]), len(d["states"])),
        np.asarray(d["B"], dtype=float).reshape(len(d["states"]), len(d["inputs"])),
        np.asarray(d["C"], dtype=float).reshape(len(d["outputs"]), len(d["states"])),
        np.asarray(d["D"], dtype=float).reshape(len(d["outputs"]), len(d["inputs"])),
        float(d["dt"]), tuple(d["states"]), tuple(d["inputs"]), tuple(d["outputs"]),
        tuple(d["state_units"]), tuple(d["input_units"]), tuple(d["output_units"]),
        float(d["input_delay"]))


def write_statespace_json(path: str | os.PathLike[str], doc: Mapping) -> None:
    """Write a state-space document as JSON (not atomic; floats round-trip exactly)."""
    with open(path, "w", encoding="utf-8") as fo:
        fo.write(json.dumps(doc, indent=1, allow_nan=False) + "\n")
