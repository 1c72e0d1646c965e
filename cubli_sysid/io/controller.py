"""Corner controller files (TOML): the LQR gains with the parameters they were designed on.

``cubli-sysid design-controller`` writes one, ``cubli-sysid simulate --mode corner
--controller`` reads it. The file holds everything the controller is and where it came
from (layout in ``docs/corner.md``, section "Redesigning the controller"):

    schema = "cubli-sysid/corner-controller"
    schema_version = 1
    [controller]        fs [Hz], integrator, law, states, phi0 [rad] (and phi0_deg),
                        setpoint_deg, K (3 x 8), K_i (3 x 3), closed-loop poles, radius
    [weights]           Bryson's-rule scales of the LQR (LQR3D_SCALES names)
    [design]            source file name, its SHA-256, and the balance point
    [design.parameters] the full 3D parameters (the [parameters] table of a 3D file)
    [design.fit_parameters]  Theta_11 .. K_m_3 of those parameters (for reading only)

The reader rebuilds the :class:`~cubli_sysid.corner.control.CornerLQR` from the stored
gains and the design parameters (the canonical coordinates and the reduced model depend on
the parameters only) and says whether the gains are still those the weights give.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cubli_sysid.corner.control import LQR3D_SCALES, CornerLQR, lqr_corner
from cubli_sysid.corner.fitparams import FIT_PARAM3D_INFO, as_dict3d
from cubli_sysid.corner.params import (
    PARAM3D_INFO,
    CornerParams,
    check_plausible3d,
    params3d_from_mapping,
)
from cubli_sysid.errors import CubliError

#: Schema name and version of a corner controller file.
CONTROLLER_SCHEMA = "cubli-sysid/corner-controller"
CONTROLLER_SCHEMA_VERSION = 1

#: The state the gains multiply, in order.
STATES = ("beta - beta0", "gamma - gamma0", "omega_h1", "omega_h2", "omega_h3",
          "omega_w1", "omega_w2", "omega_w3")

#: Units and meaning of the LQR scales (Bryson's rule: weight 1 / scale^2).
SCALE_INFO: dict[str, tuple[str, str]] = {
    "tilt": ("rad", "pitch and roll deviation"),
    "omega_h": ("rad/s", "housing rate"),
    "omega_w": ("rad/s", "wheel rate"),
    "integral": ("rad", "wheel-angle integral"),
    "u": ("A", "motor current"),
}

LAW = ("u = r - K x - K_i xi, x = (beta - beta0, gamma - gamma0, omega_h1..3, omega_w1..3), "
       "xi_k+1 = xi_k + omega_w,k / fs (wheel angles)")


@dataclass(frozen=True, eq=False)
class ControllerFile:
    """A corner controller and where it came from.

    Attributes
    ----------
    lqr : CornerLQR
        The controller (gains, rate, the balance point ``phi0`` it regulates about).
    params : CornerParams
        The parameters it was designed on.
    scales : dict of str to float
        Bryson's-rule scales of the weights (keys of :data:`SCALE_INFO`).
    source : str
        Name of the file the design parameters came from ("" if none).
    source_sha256 : str
    description : str
    gains_match_design : bool
        The stored gains equal (to 1e-6 relative) the LQR the weights give on the design
        parameters; False for a file whose gains were edited by hand.
    """

    lqr: CornerLQR
    params: CornerParams
    scales: dict[str, float]
    source: str = ""
    source_sha256: str = ""
    description: str = ""
    gains_match_design: bool = True


def check_scales(scales: Mapping[str, float] | None) -> dict[str, float]:
    """The LQR scales with the defaults of :data:`LQR3D_SCALES` filled in, checked (> 0)."""
    out = dict(LQR3D_SCALES)
    for k, v in (scales or {}).items():
        if k not in SCALE_INFO:
            raise CubliError(f"unknown LQR scale {k!r}; known: {', '.join(SCALE_INFO)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(float(v)) and float(v) > 0):
            raise CubliError(f"LQR scale {k} must be a finite number > 0 "
                             f"[{SCALE_INFO[k][0]}], got {v!r}")
        out[k] = float(v)
    return out


def lqr_from_scales(params: CornerParams, fs: float, scales: Mapping[str, float],
                    integrator: bool = True) -> CornerLQR:
    """:func:`~cubli_sysid.corner.control.lqr_corner` with Bryson's-rule weights: state
    weight ``diag(1/tilt^2 x 2, 1/omega_h^2 x 3, 1/omega_w^2 x 3)``, integrator weight
    ``I / integral^2``, input weight ``I / u^2``."""
    s = check_scales(scales)
    Q = np.diag([1 / s["tilt"] ** 2] * 2 + [1 / s["omega_h"] ** 2] * 3
                + [1 / s["omega_w"] ** 2] * 3)
    return lqr_corner(params, fs, Q=Q, R=np.eye(3) / s["u"] ** 2, integrator=integrator,
                      Q_i=np.eye(3) / s["integral"] ** 2)


def _q(s: str) -> str:
    """A TOML basic string (backslash, quote and control characters escaped)."""
    body = s.replace("\\", "\\\\").replace('"', '\\"')
    return '"' + "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c
                         for c in body) + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _q(v)
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return repr(float(a))
    return "[" + ", ".join(_toml_value(x) for x in a) + "]"


def format_controller(cf: ControllerFile, tool_version: str = "") -> str:
    """The TOML text of a controller file (floats written exactly, ``repr``)."""
    c = cf.lqr
    poles = np.asarray(c.closed_loop_poles)
    lines = ["# cubli-sysid corner controller (LQR); SI units, see docs/corner.md",
             f"schema = {_q(CONTROLLER_SCHEMA)}",
             f"schema_version = {CONTROLLER_SCHEMA_VERSION}"]
    if tool_version:
        lines.append(f"tool_version = {_q(tool_version)}")
    if cf.description:
        lines.append(f"description = {_q(' '.join(cf.description.split()))}")
    lines += ["", "[controller]",
              f"fs = {_toml_value(c.fs)}  # controller rate [Hz]",
              f"integrator = {_toml_value(bool(c.integrator))}  # wheel-angle integrators",
              f"law = {_q(LAW)}",
              f"states = [{', '.join(_q(s) for s in STATES)}]",
              f"phi0 = {_toml_value(c.phi0)}  # [rad] yaw, pitch, roll regulated about",
              f"phi0_deg = {_toml_value(np.degrees(c.phi0))}  # the same [deg], for reading",
              f"K = {_toml_value(c.K)}  # (3 x 8) [A/rad, A s/rad]",
              f"K_i = {_toml_value(c.K_i)}  # (3 x 3) [A/rad]",
              f"closed_loop_poles_re = {_toml_value(poles.real)}",
              f"closed_loop_poles_im = {_toml_value(poles.imag)}",
              f"spectral_radius = {_toml_value(np.abs(poles).max())}  # largest |z| (design "
              "model, conserved momentum excluded)",
              "", "[weights]  # Bryson's rule: weight = 1 / scale^2"]
    for k, (unit, meaning) in SCALE_INFO.items():
        lines.append(f"{k} = {_toml_value(cf.scales[k])}  # [{unit}] {meaning}")
    lines += ["", "[design]",
              f"source = {_q(cf.source)}",
              f"source_sha256 = {_q(cf.source_sha256)}",
              "balance_point = \"the corner equilibrium of the design parameters\"",
              "", "[design.parameters]  # the 3D parameters the LQR was designed on"]
    for name, value in cf.params.as_dict().items():
        lines.append(f"{name} = {_toml_value(value)}  # [{PARAM3D_INFO[name][0]}]")
    lines += ["", "[design.fit_parameters]  # the same as fit parameters, for reading only"]
    for name, value in as_dict3d(cf.params).items():
        lines.append(f"{name} = {_toml_value(value)}  # [{FIT_PARAM3D_INFO[name][0]}]")
    return "\n".join(lines) + "\n"


def write_controller(path: str | Path, cf: ControllerFile, force: bool = False,
                     inputs=()) -> Path:
    """Write a controller file atomically (an existing file needs ``force``)."""
    from cubli_sysid import __version__
    from cubli_sysid.io.files import atomic_output

    text = format_controller(cf, __version__)
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def is_controller_file(path: str | Path, what: str = "parameter file") -> bool:
    """Whether a TOML file says it is a corner controller file (its ``schema``); ``what``
    names the file in the errors of an unreadable one."""
    from cubli_sysid.io.files import load_toml

    return load_toml(path, what).get("schema") == CONTROLLER_SCHEMA


def _matrix(table: Mapping, key: str, shape: tuple[int, ...], origin: str) -> np.ndarray:
    if key not in table:
        raise CubliError(f"{origin}: [controller] has no {key}")
    try:
        a = np.array(table[key], dtype=float)
    except (TypeError, ValueError):
        raise CubliError(f"{origin}: [controller] {key} must be numbers of shape "
                         f"{shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise CubliError(f"{origin}: [controller] {key} must be finite numbers of shape "
                         f"{shape}, got shape {a.shape}")
    return a


def controller_from_mapping(doc: Mapping, origin: str = "controller file") -> ControllerFile:
    """Validate a parsed controller document and rebuild the controller.

    Raises
    ------
    CubliError
        Wrong schema or version, missing tables, gains of the wrong shape or not finite,
        design parameters no physical body has, or a controller that does not stabilise its
        own design model.
    """
    if doc.get("schema") != CONTROLLER_SCHEMA:
        raise CubliError(f"{origin}: not a corner controller file (schema "
                         f"{doc.get('schema')!r}, expected {CONTROLLER_SCHEMA!r}); "
                         "write one with cubli-sysid design-controller")
    if doc.get("schema_version") != CONTROLLER_SCHEMA_VERSION:
        raise CubliError(f"{origin}: controller schema_version {doc.get('schema_version')!r} "
                         f"is not one this tool reads ({CONTROLLER_SCHEMA_VERSION})")
    ctl, design = doc.get("controller"), doc.get("design")
    if not isinstance(ctl, Mapping) or not isinstance(design, Mapping):
        raise CubliError(f"{origin}: missing [controller] or [design] table")
    table = design.get("parameters")
    if not isinstance(table, Mapping):
        raise CubliError(f"{origin}: missing [design.parameters] table")
    params = check_plausible3d(params3d_from_mapping({"parameters": dict(table)}, origin),
                               origin)
    weights = doc.get("weights", {})
    if not isinstance(weights, Mapping):
        raise CubliError(f"{origin}: [weights] must be a table")
    try:
        scales = check_scales(weights)
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None
    fs = _matrix(ctl, "fs", (), origin)
    integrator = ctl.get("integrator", True)
    if not isinstance(integrator, bool):
        raise CubliError(f"{origin}: [controller] integrator must be true or false")
    K = _matrix(ctl, "K", (3, 8), origin)
    K_i = _matrix(ctl, "K_i", (3, 3), origin)
    phi0 = _matrix(ctl, "phi0", (3,), origin)
    try:
        ref = lqr_from_scales(params, float(fs), scales, integrator)
    except CubliError as exc:
        raise CubliError(f"{origin}: {exc}") from None
    lqr = with_gains(ref, K, K_i, phi0)
    if not np.abs(lqr.closed_loop_poles).max() < 1.0:
        raise CubliError(f"{origin}: the gains do not stabilise their own design model "
                         f"(largest |z| {np.abs(lqr.closed_loop_poles).max():.4f})")
    scale = max(np.abs(ref.K).max(), np.abs(ref.K_i).max())
    match = bool(np.abs(ref.K - K).max() <= 1e-6 * scale
                 and np.abs(ref.K_i - K_i).max() <= 1e-6 * scale
                 and np.abs(np.asarray(phi0) - ref.phi0).max() <= 1e-9)  # balance point
    return ControllerFile(lqr, params, scales, str(design.get("source", "")),
                          str(design.get("source_sha256", "")), str(doc.get("description", "")),
                          match)


def with_gains(ref: CornerLQR, K: np.ndarray, K_i: np.ndarray, phi0: np.ndarray) -> CornerLQR:
    """``ref`` (a design on the same parameters, rate and integrator choice) with other gains
    and balance point; its closed-loop poles recomputed on the reduced design model."""
    V = ref.T_canon[:, :7]
    Kc = K @ V if not ref.integrator else np.hstack([K @ V, K_i])
    poles = np.linalg.eigvals(ref.A_c - ref.B_c @ Kc)
    return dataclasses.replace(ref, K=np.asarray(K, float), K_i=np.asarray(K_i, float),
                               phi0=np.asarray(phi0, float), closed_loop_poles=poles)


def read_controller(path: str | Path) -> ControllerFile:
    """Read and check a corner controller file (see :func:`controller_from_mapping`)."""
    from cubli_sysid.io.files import load_toml

    return controller_from_mapping(load_toml(path, "controller file"), origin=str(path))
