"""Physical parameters of the Cubli on an edge: names, units, nominal values."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from cubli_sysid.errors import CubliError

#: Output names of the edge model, in state order.
OUTPUTS: tuple[str, ...] = ("theta_h", "omega_h", "omega_w")


#: Units of the outputs.
OUTPUT_UNITS: dict[str, str] = {"theta_h": "rad", "omega_h": "rad/s", "omega_w": "rad/s"}


#: Parameters a fit may estimate (the paper's eta, eq. 22), plus the input delay.
FIT_PARAMETERS: tuple[str, ...] = ("K_m", "C_w", "Theta", "Theta_w", "l_h", "tau")


@dataclass(frozen=True)
class ParamInfo:
    """Unit and meaning of one parameter."""

    unit: str
    meaning: str
    allow_zero: bool = False


PARAM_INFO: dict[str, ParamInfo] = {
    "K_m": ParamInfo("N m/A", "motor torque constant"),
    "C_w": ParamInfo("N m s/rad", "wheel viscous friction", allow_zero=True),
    "Theta": ParamInfo("kg m^2", "total inertia about the edge, wheel included"),
    "Theta_w": ParamInfo("kg m^2", "wheel + rotor inertia about its axis"),
    "m_h": ParamInfo("kg", "housing mass"),
    "m_w": ParamInfo("kg", "wheel mass"),
    "l_h": ParamInfo("m", "edge to housing centre of mass"),
    "l_w": ParamInfo("m", "edge to wheel axis"),
    "g0": ParamInfo("m/s^2", "gravitational acceleration"),
    "i_max": ParamInfo("A", "motor current limit"),
    "C_c": ParamInfo("N m", "wheel Coulomb friction torque", allow_zero=True),
    "tau": ParamInfo("s", "input (transport) delay", allow_zero=True),
}


@dataclass(frozen=True)
class EdgeParams:
    """Physical parameters of the Cubli on one edge (SI units).

    Attributes
    ----------
    K_m : float
        Motor torque constant [N m/A].
    C_w : float
        Wheel viscous friction [N m s/rad].
    Theta : float
        Total inertia about the edge, wheel included [kg m^2].
    Theta_w : float
        Wheel + rotor inertia about its own axis [kg m^2].
    m_h, m_w : float
        Housing and wheel mass [kg].
    l_h, l_w : float
        Distance edge to housing centre of mass, edge to wheel axis [m].
    g0 : float
        Gravitational acceleration [m/s^2].
    i_max : float
        Motor current limit [A].
    C_c : float
        Wheel Coulomb friction torque [N m] (0: none).
    tau : float
        Input (transport) delay [s] (0: none).
    """

    K_m: float = 25.1e-3
    C_w: float = 0.05e-3
    Theta: float = 5.38e-3
    Theta_w: float = 0.57e-3
    m_h: float = 0.419
    m_w: float = 0.204
    l_h: float = 0.075
    l_w: float = 0.085
    g0: float = 9.81
    i_max: float = 5.0
    C_c: float = 0.0
    tau: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise CubliError(f"parameter {f.name} must be a number, got {v!r}")
            v = float(v)
            object.__setattr__(self, f.name, v)
            if not math.isfinite(v):
                raise CubliError(f"parameter {f.name} must be finite, got {v}")
            info = PARAM_INFO[f.name]
            if info.allow_zero and v < 0:
                raise CubliError(f"parameter {f.name} must be >= 0 [{info.unit}], got {v}")
            if not info.allow_zero and v <= 0:
                raise CubliError(f"parameter {f.name} must be > 0 [{info.unit}], got {v}")
        if self.Theta <= self.Theta_w:
            raise CubliError(
                f"Theta ({self.Theta}) must exceed Theta_w ({self.Theta_w}): "
                "Theta is the total inertia about the edge, wheel included"
            )

    @property
    def Theta_hat(self) -> float:
        """``Theta - Theta_w`` [kg m^2]."""
        return self.Theta - self.Theta_w

    @property
    def mgl(self) -> float:
        """Gravity moment ``g0 (m_h l_h + m_w l_w)`` [N m]."""
        return self.g0 * (self.m_h * self.l_h + self.m_w * self.l_w)

    def replace(self, **changes: float) -> EdgeParams:
        """A copy with some parameters changed (validated)."""
        unknown = set(changes) - set(PARAM_INFO)
        if unknown:
            raise CubliError(
                f"unknown parameter(s) {', '.join(sorted(unknown))}; "
                f"known: {', '.join(PARAM_INFO)}"
            )
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        """Parameters as a plain ``{name: value}`` dict."""
        return dataclasses.asdict(self)


#: Nominal parameters (the 1D Cubli of Gajamohan et al., IROS 2012); see
#: ``data/params/cubli-edge-nominal.toml`` for the sources.
NOMINAL = EdgeParams()


#: Plausible range ``(low, high)`` of each parameter [its unit] for a reaction-wheel
#: pendulum, from a palm-sized one to a large lab rig: values outside (``Theta_w = 1e-300``,
#: ``l_h = 1e6``) are typing or unit errors, and they make the models overflow. Parameter
#: files and ``--fix`` values are checked against it (:func:`check_plausible`); the fit's
#: search stays within a factor 1000 of its start.
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "K_m": (1e-5, 10.0),
    "C_w": (0.0, 1.0),
    "Theta": (1e-7, 100.0),
    "Theta_w": (1e-8, 10.0),
    "m_h": (1e-3, 1e3),
    "m_w": (1e-3, 1e3),
    "l_h": (1e-4, 10.0),
    "l_w": (1e-4, 10.0),
    "g0": (0.1, 100.0),
    "i_max": (1e-3, 1e3),
    "C_c": (0.0, 10.0),
    "tau": (0.0, 1.0),
}


def check_plausible_value(name: str, value: float, origin: str = "parameter") -> float:
    """``value`` if it lies in the :data:`PLAUSIBLE` range of parameter ``name``.

    Raises
    ------
    CubliError
        ``ORIGIN: Theta_w = 1e-300 kg m^2 is outside the plausible range 1e-08 .. 10 ...``
        (names without a range pass).
    """
    rng = PLAUSIBLE.get(name)
    if rng is None:
        return value
    lo, hi = rng
    if not (math.isfinite(value) and lo <= value <= hi):
        unit = PARAM_INFO[name].unit
        raise CubliError(f"{origin}: {name} = {value:g} {unit} is outside the plausible range "
                         f"{lo:g} .. {hi:g} {unit} ({PARAM_INFO[name].meaning}); check its "
                         "value and unit")
    return value


def check_plausible(params: EdgeParams, origin: str = "parameters",
                    derived: bool = True) -> EdgeParams:
    """``params`` if every value lies in its :data:`PLAUSIBLE` range and, with
    ``derived``, the wheel's friction time constant and Coulomb deceleration are plausible
    (:data:`MIN_WHEEL_TIME_CONSTANT`, :data:`MAX_COULOMB_DECELERATION`); CubliError naming
    the first parameter that is not."""
    for name, value in params.as_dict().items():
        check_plausible_value(name, value, origin)
    if not derived:
        return params
    if params.C_w > 0 and params.Theta_w / params.C_w < MIN_WHEEL_TIME_CONSTANT:
        raise CubliError(
            f"{origin}: Theta_w / C_w = {params.Theta_w / params.C_w:.3g} s is not a "
            f"plausible wheel friction time constant (at least {MIN_WHEEL_TIME_CONSTANT:g} s; "
            f"nominal {NOMINAL.Theta_w / NOMINAL.C_w:.3g} s); check Theta_w and C_w")
    if params.C_c / params.Theta_w > MAX_COULOMB_DECELERATION:
        raise CubliError(
            f"{origin}: C_c / Theta_w = {params.C_c / params.Theta_w:.3g} rad/s^2 of "
            f"Coulomb deceleration of the wheel is not plausible (above "
            f"{MAX_COULOMB_DECELERATION:g} rad/s^2); check C_c and Theta_w")
    return params


#: Shortest plausible wheel friction time constant ``Theta_w / C_w`` [s] (nominal 11 s).
#: Shorter ones are unit errors, and they make the wheel's dynamics stiff enough for the
#: simulator's RK4 steps to run for hours.
MIN_WHEEL_TIME_CONSTANT = 1e-3


#: Largest plausible Coulomb deceleration ``C_c / Theta_w`` of the wheel [rad/s^2]: one
#: that stops it from 100 rad/s in 0.1 s by dry friction alone (as stiff as the above).
MAX_COULOMB_DECELERATION = 1e3


# --------------------------------------------------------------------------- TOML files

_SCHEMA = "cubli-sysid/edge-params"


def params_from_mapping(doc: Mapping, origin: str = "parameters") -> EdgeParams:
    """Validate a parsed parameter document (see :func:`read_params`)."""
    allowed_top = {"schema", "description", "parameters", "sources"}
    unknown = set(doc) - allowed_top
    misplaced = sorted(unknown & set(PARAM_INFO))
    if misplaced:
        raise CubliError(
            f"{origin}: {', '.join(misplaced)} must be inside the [parameters] table "
            "(missing [parameters] header?)"
        )
    if unknown:
        raise CubliError(
            f"{origin}: unknown top-level key(s) {', '.join(sorted(unknown))}; "
            f"expected {', '.join(sorted(allowed_top))}"
        )
    if "schema" in doc and doc["schema"] != _SCHEMA:
        raise CubliError(f"{origin}: schema is {doc['schema']!r}, expected {_SCHEMA!r}")
    table = doc.get("parameters")
    if not isinstance(table, Mapping):
        raise CubliError(f"{origin}: missing [parameters] table")
    unknown = set(table) - set(PARAM_INFO)
    if unknown:
        raise CubliError(
            f"{origin}: unknown parameter(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(PARAM_INFO)}"
        )
    try:
        return EdgeParams(**{k: table[k] for k in table})
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None


def format_params(
    params: EdgeParams,
    description: str = "",
    sources: Mapping[str, str] | None = None,
) -> str:
    """TOML text of a parameter file, each value commented with its unit and meaning."""

    def q(s: str) -> str:
        # TOML basic string: escape backslash, quote and every control character
        body = s.replace("\\", "\\\\").replace('"', '\\"')
        return '"' + "".join(
            f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in body
        ) + '"'

    lines = [
        "# cubli-sysid edge parameters; SI units (see the comment of each value)",
        f"schema = {q(_SCHEMA)}",
    ]
    if description:
        lines.append(f"description = {q(' '.join(description.split()))}")
    lines += ["", "[parameters]"]
    for name, value in params.as_dict().items():
        info = PARAM_INFO[name]
        lines.append(f"{name:<8}= {value!r:<24}# [{info.unit}] {info.meaning}")
    if sources:
        lines += ["", "[sources]"]
        for name, text in sources.items():
            key = name if re.fullmatch(r"[A-Za-z0-9_-]+", name) else q(name)
            lines.append(f"{key} = {q(' '.join(str(text).split()))}")
    return "\n".join(lines) + "\n"


def parameter_table(params: EdgeParams) -> Iterable[tuple[str, float, str, str]]:
    """Rows ``(name, value, unit, meaning)`` of a parameter set, for printing."""
    for name, value in params.as_dict().items():
        info = PARAM_INFO[name]
        yield name, value, info.unit, info.meaning
