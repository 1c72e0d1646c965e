"""The identifiable corner parameters (paper eq. 16) by name, and their map to the physics.

The linearised corner dynamics (eq. 21) depend on the physical parameters only through
the total inertia about the pivot with the wheels locked ``Theta`` (symmetric 3 x 3), the
first mass moment ``c = m_h r_h + sum m_wi r_wi`` [kg m], and the wheels' ``Theta_w``,
``C_w`` and ``K_m``. A fit estimates these, by the scalar names of :data:`FIT_PARAMETERS3D`
(``Theta_11 .. Theta_23``, ``c_1 .. c_3``, ``Theta_w_1 .. 3``, ``C_w_1 .. 3``, ``K_m_1 .. 3``).

:func:`with_values3d` writes such values into a :class:`CornerParams`: the masses, the wheel
positions and the transverse wheel inertias are kept, the housing centre of mass ``r_h`` is
moved so that ``c`` is the given one, and the housing inertia ``Theta_h`` is back-computed
so that ``Theta`` is the given one (eq. 16's sum).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from cubli_sysid.corner.params import CornerParams
from cubli_sysid.errors import CubliError

#: Index pairs (0-based) of the six independent entries of Theta.
THETA_ENTRIES: dict[str, tuple[int, int]] = {
    "Theta_11": (0, 0), "Theta_22": (1, 1), "Theta_33": (2, 2),
    "Theta_12": (0, 1), "Theta_13": (0, 2), "Theta_23": (1, 2),
}

_VECTORS = ("c", "Theta_w", "C_w", "K_m")

#: The fit parameters of the corner model, in their canonical order.
FIT_PARAMETERS3D: tuple[str, ...] = (
    *THETA_ENTRIES,
    *(f"{v}_{i}" for v in _VECTORS for i in (1, 2, 3)),
)

#: Unit and meaning of every fit parameter.
FIT_PARAM3D_INFO: dict[str, tuple[str, str]] = {
    **{n: ("kg m^2", f"inertia about the pivot O, wheels locked, entry ({i + 1},{j + 1}) in {{B}}")
       for n, (i, j) in THETA_ENTRIES.items()},
    **{f"c_{i}": ("kg m", f"first mass moment about O, component {i} in {{B}}")
       for i in (1, 2, 3)},
    **{f"Theta_w_{i}": ("kg m^2", f"axial inertia of wheel {i} and its rotor")
       for i in (1, 2, 3)},
    **{f"C_w_{i}": ("N m s/rad", f"viscous friction of wheel {i}") for i in (1, 2, 3)},
    **{f"K_m_{i}": ("N m/A", f"torque constant of motor {i}") for i in (1, 2, 3)},
}


def _split(name: str) -> tuple[str, int | tuple[int, int]]:
    if name in THETA_ENTRIES:
        return "Theta", THETA_ENTRIES[name]
    base, _, idx = name.rpartition("_")
    if base in _VECTORS and idx in ("1", "2", "3"):
        return base, int(idx) - 1
    raise CubliError(f"unknown corner parameter {name!r}; known: {', '.join(FIT_PARAMETERS3D)}")


def value3d(p: CornerParams, name: str) -> float:
    """The value of fit parameter ``name`` of ``p`` [its unit, :data:`FIT_PARAM3D_INFO`]."""
    base, idx = _split(name)
    return float(getattr(p, base)[idx])


def values3d(p: CornerParams, names: Sequence[str] = FIT_PARAMETERS3D) -> np.ndarray:
    """``[value3d(p, n) for n in names]`` as an array [SI units]."""
    return np.array([value3d(p, n) for n in names], dtype=float)


def as_dict3d(p: CornerParams) -> dict[str, float]:
    """Every fit parameter of ``p`` as ``{name: value}``."""
    return {n: value3d(p, n) for n in FIT_PARAMETERS3D}


def with_values3d(p: CornerParams, values: Mapping[str, float]) -> CornerParams:
    """``p`` with some fit parameters set (see the module docstring for what is kept).

    Raises
    ------
    CubliError
        An unknown name, a non-finite value, or values no physical body has (the
        back-computed housing inertia not positive definite, a wheel inertia not positive,
        ``c = 0``); the message names the cause.
    """
    Theta = np.array(p.Theta, dtype=float)
    vec = {v: np.array(getattr(p, v), dtype=float) for v in _VECTORS}
    for name, v in values.items():
        v = float(v)
        if not np.isfinite(v):
            raise CubliError(f"corner parameter {name} must be finite, got {v}")
        base, idx = _split(name)
        if base == "Theta":
            i, j = idx
            Theta[i, j] = Theta[j, i] = v
        else:
            vec[base][idx] = v
    q = p.replace(Theta_w=vec["Theta_w"], C_w=vec["C_w"], K_m=vec["K_m"])
    r_h = (vec["c"] - q.m_w @ q.r_w) / q.m_h
    try:
        q = q.replace(r_h=r_h)
        return q.with_total_inertia(Theta)
    except CubliError as exc:
        raise CubliError(f"corner parameters {_short(values)} describe no physical body: "
                         f"{exc}") from None


def _short(values: Mapping[str, float]) -> str:
    items = list(values.items())
    text = ", ".join(f"{k} = {float(v):.4g}" for k, v in items[:4])
    return text + (", ..." if len(items) > 4 else "")
