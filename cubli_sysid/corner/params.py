"""Physical parameters of the 3D Cubli on its corner (paper eq. 16)."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.corner.rotations import skew
from cubli_sysid.errors import CubliError

# --------------------------------------------------------------------------- parameters


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    a.setflags(write=False)
    return a


_SCHEMA = "cubli-sysid/corner-params"


def _vec(name: str, v, shape: tuple[int, ...], positive: bool = False,
         nonneg: bool = False) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise CubliError(f"parameter {name} must be numeric with shape {shape}") from None
    if a.shape != shape and a.ndim == 0 and len(shape) == 1:
        a = np.full(shape, float(a))
    if a.shape != shape:
        raise CubliError(f"parameter {name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CubliError(f"parameter {name} must be finite")
    if positive and np.any(a <= 0):
        raise CubliError(f"parameter {name} must be > 0, got {a.tolist()}")
    if nonneg and np.any(a < 0):
        raise CubliError(f"parameter {name} must be >= 0, got {a.tolist()}")
    a.setflags(write=False)
    return a


#: Units and meaning of the 3D parameters.
PARAM3D_INFO: dict[str, tuple[str, str]] = {
    "Theta_h": ("kg m^2", "housing inertia tensor about the housing centre of mass, in {B}"),
    "m_h": ("kg", "housing mass (frame, electronics, motor stators)"),
    "r_h": ("m", "pivot O to housing centre of mass, in {B}"),
    "m_w": ("kg", "mass of each wheel (with motor rotor)"),
    "r_w": ("m", "pivot O to wheel i centre of mass (row i), in {B}"),
    "Theta_w": ("kg m^2", "axial inertia of each wheel + rotor about B e_i"),
    "Theta_w_t": ("kg m^2", "transverse inertia of each wheel about its centre of mass"),
    "K_m": ("N m/A", "torque constant of each motor"),
    "C_w": ("N m s/rad", "viscous friction of each wheel bearing"),
    "g0": ("m/s^2", "gravitational acceleration"),
    "i_max": ("A", "motor current limit"),
}


@dataclass(frozen=True, eq=False)
class CornerParams:
    """Physical parameters of the 3D Cubli (SI units, vectors in {B}).

    Attributes
    ----------
    Theta_h : ndarray (3, 3)
        Housing inertia about the housing centre of mass [kg m^2] (symmetric positive
        definite; cross couplings allowed).
    m_h : float
        Housing mass [kg].
    r_h : ndarray (3,)
        Position of the housing centre of mass [m].
    m_w : ndarray (3,)
        Wheel masses [kg].
    r_w : ndarray (3, 3)
        Row i: position of wheel i's centre of mass [m].
    Theta_w : ndarray (3,)
        Axial inertia of wheel i about ``B e_i`` [kg m^2] (the diagonal ``Theta_w`` of eq. 16).
    Theta_w_t : ndarray (3,)
        Transverse inertia of wheel i about its centre of mass [kg m^2] (wheels are
        axisymmetric about ``B e_i``, as eq. 9 assumes).
    K_m : ndarray (3,)
        Motor torque constants [N m/A].
    C_w : ndarray (3,)
        Wheel viscous friction [N m s/rad].
    g0 : float
        Gravitational acceleration [m/s^2].
    i_max : float
        Current limit of every motor [A].
    """

    Theta_h: np.ndarray = field(default_factory=lambda: np.diag([3.6e-3] * 3))
    m_h: float = 0.76
    r_h: np.ndarray = field(default_factory=lambda: np.full(3, 0.075))
    m_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.204))
    r_w: np.ndarray = field(default_factory=lambda: np.full((3, 3), 0.075) + 0.05 * np.eye(3))
    Theta_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.57e-3))
    Theta_w_t: np.ndarray = field(default_factory=lambda: np.full(3, 0.30e-3))
    K_m: np.ndarray = field(default_factory=lambda: np.full(3, 25.1e-3))
    C_w: np.ndarray = field(default_factory=lambda: np.full(3, 0.05e-3))
    g0: float = 9.81
    i_max: float = 5.0

    def __post_init__(self) -> None:
        s = object.__setattr__
        Th = _vec("Theta_h", self.Theta_h, (3, 3))
        if not np.allclose(Th, Th.T, rtol=0, atol=1e-12 * max(1.0, np.abs(Th).max())):
            raise CubliError("parameter Theta_h must be symmetric")
        if np.linalg.eigvalsh(Th).min() <= 0:
            raise CubliError("parameter Theta_h must be positive definite")
        s(self, "Theta_h", Th)
        s(self, "r_h", _vec("r_h", self.r_h, (3,)))
        s(self, "r_w", _vec("r_w", self.r_w, (3, 3)))
        s(self, "m_w", _vec("m_w", self.m_w, (3,), positive=True))
        s(self, "Theta_w", _vec("Theta_w", self.Theta_w, (3,), positive=True))
        s(self, "Theta_w_t", _vec("Theta_w_t", self.Theta_w_t, (3,), positive=True))
        s(self, "K_m", _vec("K_m", self.K_m, (3,), positive=True))
        s(self, "C_w", _vec("C_w", self.C_w, (3,), nonneg=True))
        for name in ("m_h", "g0", "i_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise CubliError(f"parameter {name} must be a number, got {v!r}")
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise CubliError(f"parameter {name} must be finite and > 0, got {v}")
            s(self, name, float(v))
        if np.linalg.eigvalsh(self.Theta_hat).min() <= 0:
            raise CubliError("Theta - diag(Theta_w) must be positive definite")
        if np.linalg.norm(self.c) == 0:
            raise CubliError("centre of mass at the pivot: r_h and r_w give c = 0")

    # derived quantities -------------------------------------------------------------
    @functools.cached_property
    def m_total(self) -> float:
        """Total mass [kg]."""
        return float(self.m_h + self.m_w.sum())

    @functools.cached_property
    def c(self) -> np.ndarray:
        """First mass moment about O, ``m_h r_h + sum m_wi r_wi`` [kg m]."""
        return _ro(self.m_h * self.r_h + self.m_w @ self.r_w)

    @functools.cached_property
    def M(self) -> np.ndarray:
        """``M = m_h [r_h x] + sum m_wi [r_wi x]`` of eq. (16) [kg m]; ``M g = c x g``."""
        return _ro(skew(self.c))

    @functools.cached_property
    def Theta_w_tensors(self) -> np.ndarray:
        """Wheel inertia tensors about their centres of mass, (3, 3, 3) [kg m^2]."""
        T = np.zeros((3, 3, 3))
        for i in range(3):
            T[i] = np.eye(3) * self.Theta_w_t[i]
            T[i, i, i] = self.Theta_w[i]
        return T

    @functools.cached_property
    def Theta(self) -> np.ndarray:
        """Total inertia about O, wheels locked (eq. 16): ``Theta_h - m_h r~_h^2 + ...``."""
        def steiner(m: float, r: np.ndarray) -> np.ndarray:
            return m * (r @ r * np.eye(3) - np.outer(r, r))

        T = self.Theta_h + steiner(self.m_h, self.r_h)
        Tw = self.Theta_w_tensors
        for i in range(3):
            T = T + Tw[i] + steiner(self.m_w[i], self.r_w[i])
        return _ro(T)

    @functools.cached_property
    def Theta_hat(self) -> np.ndarray:
        """``Theta - diag(Theta_w)`` [kg m^2]."""
        return _ro(self.Theta - np.diag(self.Theta_w))

    @functools.cached_property
    def Theta_hat_inv(self) -> np.ndarray:
        """``Theta_hat^-1`` [1/(kg m^2)]."""
        return _ro(np.linalg.inv(self.Theta_hat))

    def with_total_inertia(self, Theta: np.ndarray) -> CornerParams:
        """A copy whose total inertia about O (wheels locked) is ``Theta`` (3 x 3).

        ``Theta`` is what an identification estimates (the paper's eta). The housing
        inertia is back-computed from eq. (16)'s sum, ``Theta_h = Theta + m_h r~_h^2 -
        sum(Theta_wi - m_wi r~_wi^2)``, keeping masses, positions and wheel inertias.
        """
        T = _vec("Theta", Theta, (3, 3))
        return self.replace(Theta_h=np.asarray(T) - (self.Theta - self.Theta_h))

    def replace(self, **changes) -> CornerParams:
        """A validated copy with some fields changed."""
        unknown = set(changes) - set(PARAM3D_INFO)
        if unknown:
            raise CubliError(f"unknown 3D parameter(s) {', '.join(sorted(unknown))}")
        d = self.as_dict()
        d.update(changes)
        return CornerParams(**d)

    def as_dict(self) -> dict:
        """Fields as plain Python values (lists for arrays), JSON/TOML friendly."""
        out = {}
        for k in PARAM3D_INFO:
            v = getattr(self, k)
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


#: Nominal parameters (mostly estimates; see ``data/params/cubli-3d-nominal.toml``).
NOMINAL3D = CornerParams()


#: Plausible range ``(low, high)`` of every entry of each 3D parameter [its unit]
#: (``Theta_h``: of its eigenvalues; ``r_h``, ``r_w``: of each coordinate's magnitude);
#: as :data:`cubli_sysid.edge.params.PLAUSIBLE`, values outside are typing or unit errors.
PLAUSIBLE3D: dict[str, tuple[float, float]] = {
    "Theta_h": (1e-7, 100.0),
    "m_h": (1e-3, 1e3),
    "r_h": (0.0, 10.0),
    "m_w": (1e-3, 1e3),
    "r_w": (0.0, 10.0),
    "Theta_w": (1e-8, 10.0),
    "Theta_w_t": (1e-8, 10.0),
    "K_m": (1e-5, 10.0),
    "C_w": (0.0, 1.0),
    "g0": (0.1, 100.0),
    "i_max": (1e-3, 1e3),
}


def check_plausible3d(p: CornerParams, origin: str = "parameters") -> CornerParams:
    """``p`` if every parameter lies in its :data:`PLAUSIBLE3D` range.

    Raises
    ------
    CubliError
        ``ORIGIN: Theta_w = 1e-300 kg m^2 is outside the plausible range ...`` naming
        the parameter (and the entry of a vector or matrix).
    """
    for name, (lo, hi) in PLAUSIBLE3D.items():
        v = getattr(p, name)
        if name == "Theta_h":
            vals, what = np.linalg.eigvalsh(v), "eigenvalue"
        elif name in ("r_h", "r_w"):
            vals, what = np.abs(np.asarray(v, dtype=float)).ravel(), "coordinate magnitude"
        else:
            vals, what = np.atleast_1d(np.asarray(v, dtype=float)), "value"
        bad = np.flatnonzero(~((vals >= lo) & (vals <= hi)))
        if bad.size:
            unit, meaning = PARAM3D_INFO[name]
            which = "" if vals.size == 1 else f" ({what} {int(bad[0])})"
            raise CubliError(f"{origin}: {name}{which} = {vals[bad[0]]:g} {unit} is outside "
                             f"the plausible range {lo:g} .. {hi:g} {unit} ({meaning}); "
                             "check its value and unit")
    for i in range(3):  # a wheel stopped by friction within 1 ms: a unit error, and stiff
        if p.C_w[i] > 0 and p.Theta_w[i] / p.C_w[i] < 1e-3:
            raise CubliError(f"{origin}: wheel {i + 1}: Theta_w / C_w = "
                             f"{p.Theta_w[i] / p.C_w[i]:.3g} s is not a plausible friction "
                             "time constant (at least 0.001 s); check Theta_w and C_w")
    return p


def params3d_from_mapping(doc: Mapping, origin: str = "parameters") -> CornerParams:
    """Validate a parsed 3D parameter document (``[parameters]`` table; see the TOML file).

    The table takes the fields of :class:`CornerParams`; instead of ``Theta_h`` it may give
    ``Theta``, the total inertia about O with the wheels locked (what identification yields).
    """
    allowed = {"schema", "description", "parameters", "sources", "imu"}
    unknown = set(doc) - allowed
    if unknown:
        raise CubliError(f"{origin}: unknown top-level key(s) {', '.join(sorted(unknown))}")
    if "schema" in doc and doc["schema"] != _SCHEMA:
        raise CubliError(f"{origin}: schema is {doc['schema']!r}, expected {_SCHEMA!r}")
    table = doc.get("parameters")
    if not isinstance(table, Mapping):
        raise CubliError(f"{origin}: missing [parameters] table")
    unknown = set(table) - set(PARAM3D_INFO) - {"Theta"}
    if unknown:
        raise CubliError(
            f"{origin}: unknown parameter(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(PARAM3D_INFO)}, Theta"
        )
    fields = dict(table)
    total = fields.pop("Theta", None)
    if total is not None and "Theta_h" in fields:
        raise CubliError(f"{origin}: give either Theta (total about O) or Theta_h, not both")
    try:
        p = CornerParams(**fields)
        return p if total is None else p.with_total_inertia(total)
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None


def parameter_table3d(p: CornerParams):
    """Rows ``(name, value, unit, meaning)`` for printing."""
    for name, (unit, meaning) in PARAM3D_INFO.items():
        yield name, getattr(p, name), unit, meaning
