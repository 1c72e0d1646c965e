"""The Cubli balancing on one edge: parameters, dynamics, linearisation, FRFs, LQR.

State ``x = (theta_h, omega_h, omega_w)``: housing tilt from upright [rad], housing rate
[rad/s], wheel rate relative to the housing [rad/s]. Input ``u``: motor current [A].
The equations of motion are paper eq. (16) restricted to one edge::

    Theta_hat * d omega_h      = mgl sin(theta_h) - T_w
    Theta_w * (d omega_w + d omega_h) = T_w
    T_w = K_m u(t - tau) - C_w omega_w - C_c sign(omega_w)

with ``Theta_hat = Theta - Theta_w`` and ``mgl = g0 (m_h l_h + m_w l_w)``. Linearised
at upright (paper eq. 23) they give the matrices of :func:`linearize`; the frequency
response the workbench measures is the *sampled-data* one of :func:`frf_sampled`
(zero-order hold on u, outputs sampled at the same instants), not ``G(j omega)``.

All quantities are SI. Frequencies are in Hz.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from .errors import CubliError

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


# --------------------------------------------------------------------------- TOML files

_SCHEMA = "cubli-sysid/edge-params"


def read_params(path: str | Path) -> EdgeParams:
    """Read and validate a parameter TOML file.

    The file has a ``[parameters]`` table with any subset of the names of
    :class:`EdgeParams` (missing ones take the nominal values), and optional
    ``schema``, ``description`` and ``[sources]`` entries.

    Raises
    ------
    CubliError
        Missing or unparsable file, unknown keys, non-numeric or non-positive values.
    """
    from .io.files import load_toml

    return params_from_mapping(load_toml(path, "parameter file"), origin=str(path))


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


def write_params(
    path: str | Path,
    params: EdgeParams,
    description: str = "",
    sources: Mapping[str, str] | None = None,
    force: bool = False,
) -> Path:
    """Write a parameter file atomically (refuses to replace one without ``force``)."""
    from .io.files import atomic_output

    with atomic_output(path, force=force) as tmp:
        tmp.write_text(format_params(params, description, sources), encoding="utf-8")
    return Path(path)


def nominal_params_path() -> Path:
    """Path of the shipped nominal parameter file."""
    from .io.files import data_path

    return data_path("params", "cubli-edge-nominal.toml")


def load_nominal() -> EdgeParams:
    """The nominal parameters, read from the shipped file."""
    return read_params(nominal_params_path())


# --------------------------------------------------------------------------- dynamics


def rhs(x: np.ndarray, u: np.ndarray, params: EdgeParams, friction_eps: float = 1e-2) -> np.ndarray:
    """Nonlinear edge dynamics ``dx/dt = f(x, u)``, vectorised over many states.

    Parameters
    ----------
    x : ndarray, shape (..., 3)
        States ``(theta_h [rad], omega_h [rad/s], omega_w [rad/s])``.
    u : ndarray, shape (...)
        Motor current actually applied [A] (any delay is the caller's business).
    params : EdgeParams
    friction_eps : float
        Wheel speed [rad/s] over which the Coulomb friction ``C_c sign(omega_w)`` is
        smoothed as ``C_c tanh(omega_w / friction_eps)`` (keeps the ODE integrable).

    Returns
    -------
    ndarray, shape (..., 3)
        ``(d theta_h, d omega_h, d omega_w)`` [rad/s, rad/s^2, rad/s^2].
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    theta, omega_w = x[..., 0], x[..., 2]
    torque = params.K_m * u - params.C_w * omega_w
    if params.C_c:
        torque = torque - params.C_c * np.tanh(omega_w / friction_eps)
    domega_h = (params.mgl * np.sin(theta) - torque) / params.Theta_hat
    domega_w = torque / params.Theta_w - domega_h
    return np.stack([x[..., 1], domega_h, domega_w], axis=-1)


def _primitives(params: EdgeParams) -> dict[str, float]:
    return {
        "a": 1.0 / params.Theta_hat,  # 1/Theta_hat
        "w": 1.0 / params.Theta_w,  # 1/Theta_w
        "mgl": params.mgl,
        "K_m": params.K_m,
        "C_w": params.C_w,
    }


def _ab_from_primitives(a: float, w: float, mgl: float, K_m: float, C_w: float):
    A = np.array(
        [
            [0.0, 1.0, 0.0],
            [mgl * a, 0.0, C_w * a],
            [-mgl * a, 0.0, -C_w * (a + w)],
        ]
    )
    B = np.array([0.0, -K_m * a, K_m * (a + w)])
    return A, B


def linearize(params: EdgeParams) -> tuple[np.ndarray, np.ndarray]:
    """Linearisation at upright (paper eq. 23).

    Returns
    -------
    A : ndarray, shape (3, 3)
        ``[[0, 1, 0], [mgl/Th, 0, C_w/Th], [-mgl/Th, 0, -C_w (1/Th + 1/Theta_w)]]``.
    B : ndarray, shape (3,)
        ``[0, -K_m/Th, K_m (1/Th + 1/Theta_w)]``, ``Th = Theta_hat``.

    Notes
    -----
    Coulomb friction is not part of the linear model (it is a nonlinearity whose
    effect the FRF shows as stochastic distortion).
    """
    return _ab_from_primitives(**_primitives(params))


def _primitive_derivatives(params: EdgeParams, name: str) -> dict[str, float]:
    """d(primitive)/d(name) for the primitives of :func:`_primitives`."""
    a, w = 1.0 / params.Theta_hat, 1.0 / params.Theta_w
    d = {"a": 0.0, "w": 0.0, "mgl": 0.0, "K_m": 0.0, "C_w": 0.0}
    if name == "K_m":
        d["K_m"] = 1.0
    elif name == "C_w":
        d["C_w"] = 1.0
    elif name == "Theta":
        d["a"] = -(a**2)
    elif name == "Theta_w":
        d["a"] = a**2
        d["w"] = -(w**2)
    elif name == "l_h":
        d["mgl"] = params.g0 * params.m_h
    elif name == "l_w":
        d["mgl"] = params.g0 * params.m_w
    elif name == "m_h":
        d["mgl"] = params.g0 * params.l_h
    elif name == "m_w":
        d["mgl"] = params.g0 * params.l_w
    elif name == "g0":
        d["mgl"] = params.m_h * params.l_h + params.m_w * params.l_w
    else:
        raise CubliError(f"no sensitivity for parameter {name!r}")
    return d


def linearize_derivative(params: EdgeParams, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Analytic derivatives ``dA/d name``, ``dB/d name`` of :func:`linearize`."""
    p = _primitives(params)
    dp = _primitive_derivatives(params, name)
    a, w, mgl, K_m, C_w = p["a"], p["w"], p["mgl"], p["K_m"], p["C_w"]
    da, dw, dmgl, dK, dC = dp["a"], dp["w"], dp["mgl"], dp["K_m"], dp["C_w"]
    dA = np.array(
        [
            [0.0, 0.0, 0.0],
            [dmgl * a + mgl * da, 0.0, dC * a + C_w * da],
            [-(dmgl * a + mgl * da), 0.0, -(dC * (a + w) + C_w * (da + dw))],
        ]
    )
    dB = np.array([0.0, -(dK * a + K_m * da), dK * (a + w) + K_m * (da + dw)])
    return dA, dB


# --------------------------------------------------------------------------- discretisation


def _hold_blocks(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(expm(A t), int_0^t expm(A s) ds B)`` via one block matrix exponential."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = scipy.linalg.expm(M * t)
    return E[:n, :n], E[:n, n]


def _hold_blocks_derivative(
    A: np.ndarray, B: np.ndarray, dA: np.ndarray, dB: np.ndarray, t: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Blocks of :func:`_hold_blocks` and their derivatives (Frechet derivative of expm)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    dM = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    dM[:n, :n], dM[:n, n] = dA, dB
    E, dE = scipy.linalg.expm_frechet(M * t, dM * t)
    return E[:n, :n], E[:n, n], dE[:n, :n], dE[:n, n]


@dataclass(frozen=True)
class DiscreteModel:
    """Exact zero-order-hold discretisation with an input delay.

    ``x[k+1] = A_d x[k] + B_0 u[k - d] + B_1 u[k - d - 1]``, where the delay is
    ``tau = d T + tau_f`` with ``0 <= tau_f < T``. Without delay ``B_0 = B_d`` and
    ``B_1 = 0``.

    Attributes
    ----------
    A_d : ndarray (3, 3)
    B_0, B_1 : ndarray (3,)
    d : int
        Whole samples of delay.
    T : float
        Sample time [s].
    """

    A_d: np.ndarray
    B_0: np.ndarray
    B_1: np.ndarray
    d: int
    T: float

    @property
    def B_d(self) -> np.ndarray:
        """Total input matrix ``B_0 + B_1`` (the ZOH ``B_d`` when there is no delay)."""
        return self.B_0 + self.B_1


def delay_augmented(dm: DiscreteModel) -> tuple[np.ndarray, np.ndarray]:
    """State-space form of a delayed :class:`DiscreteModel` without delayed inputs.

    The state is ``(x_k, u_{k-1}, ..., u_{k-d-1})`` (3 + d + 1 entries) and
    ``xi_{k+1} = Phi xi_k + Gamma u_k``; without delay the extra entry ``u_{k-1}``
    does not act on ``x``.

    Returns
    -------
    Phi : ndarray, shape (4 + d, 4 + d)
    Gamma : ndarray, shape (4 + d,)
    """
    n, d = dm.A_d.shape[0], dm.d
    m = n + d + 1
    Phi = np.zeros((m, m))
    Gam = np.zeros(m)
    Phi[:n, :n] = dm.A_d
    if d == 0:
        Gam[:n] = dm.B_0
    else:
        Phi[:n, n + d - 1] = dm.B_0
    Phi[:n, n + d] += dm.B_1
    Gam[n] = 1.0
    for i in range(1, d + 1):
        Phi[n + i, n + i - 1] = 1.0
    return Phi, Gam


def closed_loop_spectral_radius(params: EdgeParams, K: np.ndarray, fs: float) -> float:
    """Spectral radius of the linearised loop ``u_k = -K x_k`` on the plant ``params``.

    The plant's input delay ``params.tau`` is included (:func:`delay_augmented`), so a
    controller designed without it can be checked against a delayed plant. Below 1 the
    loop is stable.
    """
    Phi, Gam = delay_augmented(discretize(params, fs))
    Kx = np.zeros(Phi.shape[0])
    Kx[:3] = np.asarray(K, dtype=float)
    return float(np.max(np.abs(np.linalg.eigvals(Phi - np.outer(Gam, Kx)))))


def split_delay(tau: float, T: float) -> tuple[int, float]:
    """Split a delay ``tau`` [s] into whole samples ``d`` and a fraction ``0 <= tau_f < T``."""
    d = int(math.floor(tau / T + 1e-12))
    tau_f = tau - d * T
    if tau_f < 1e-12 * T:
        tau_f = 0.0
    return d, tau_f


def discretize(params: EdgeParams, fs: float, tau: float | None = None) -> DiscreteModel:
    """Exact ZOH discretisation of :func:`linearize` at sample rate ``fs`` [Hz].

    Parameters
    ----------
    params : EdgeParams
    fs : float
        Sample rate [Hz]; ``T = 1/fs``.
    tau : float, optional
        Input delay [s], any value >= 0 (fractional samples included); default
        ``params.tau``.
    """
    if fs <= 0:
        raise CubliError(f"sample rate must be > 0 Hz, got {fs}")
    T = 1.0 / fs
    tau = params.tau if tau is None else float(tau)
    if tau < 0:
        raise CubliError(f"delay must be >= 0 s, got {tau}")
    A, B = linearize(params)
    d, tau_f = split_delay(tau, T)
    if tau_f == 0.0:
        A_d, B_d = _hold_blocks(A, B, T)
        return DiscreteModel(A_d, B_d, np.zeros(3), d, T)
    A_d, _ = _hold_blocks(A, B, T)
    Phi_late, Gam_late = _hold_blocks(A, B, T - tau_f)
    _, Gam_early = _hold_blocks(A, B, tau_f)
    # Over [kT, kT + tau_f) the previous command acts, then the current one.
    return DiscreteModel(A_d, Gam_late, Phi_late @ Gam_early, d, T)


# --------------------------------------------------------------------------- FRFs


def _as_freqs(f: Sequence[float] | np.ndarray) -> np.ndarray:
    f = np.atleast_1d(np.asarray(f, dtype=float))
    if f.ndim != 1:
        raise CubliError("frequencies must be a 1-D array [Hz]")
    return f


def frf_continuous(params: EdgeParams, f: np.ndarray, tau: float | None = None) -> np.ndarray:
    """Continuous-time FRF ``G(j 2 pi f) = (sI - A)^-1 B e^{-s tau}`` (paper eq. 24, corrected).

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    ndarray, shape (3, F), complex
        Rows ``theta_h/u`` [rad/A], ``omega_h/u`` [rad/s/A], ``omega_w/u`` [rad/s/A].
    """
    f = _as_freqs(f)
    tau = params.tau if tau is None else float(tau)
    A, B = linearize(params)
    s = 2j * np.pi * f
    M = s[:, None, None] * np.eye(3) - A
    G = np.linalg.solve(M, np.broadcast_to(B, (f.size, 3))[..., None])[..., 0]
    return (G * np.exp(-s * tau)[:, None]).T


def frf_sampled(
    params: EdgeParams, f: np.ndarray, fs: float, tau: float | None = None
) -> np.ndarray:
    """Sampled-data FRF ``(z I - A_d)^-1 B_d`` at ``z = exp(j 2 pi f / fs)``.

    This is what a periodic experiment measures when ``u`` is held over each sample
    (zero-order hold) and the outputs are sampled at the same instants. With an input
    delay ``tau = d T + tau_f`` it is ``(zI - A_d)^-1 (B_0 + B_1 z^-1) z^-d``.

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    ndarray, shape (3, F), complex
        Same rows and units as :func:`frf_continuous`; numpy's FFT sign convention.
    """
    f = _as_freqs(f)
    dm = discretize(params, fs, tau)
    z = np.exp(2j * np.pi * f / fs)
    return _frf_from_discrete(dm, z)


def _frf_from_discrete(dm: DiscreteModel, z: np.ndarray) -> np.ndarray:
    M = z[:, None, None] * np.eye(3) - dm.A_d
    Bz = (dm.B_0[None, :] + dm.B_1[None, :] / z[:, None]) * (z ** (-dm.d))[:, None]
    return np.linalg.solve(M, Bz[..., None])[..., 0].T


def frf_sampled_sensitivity(
    params: EdgeParams,
    f: np.ndarray,
    fs: float,
    names: Sequence[str],
    tau: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data FRF and its analytic derivatives with respect to parameters.

    Parameters
    ----------
    params : EdgeParams
    f : array_like, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    names : sequence of str
        Parameter names (any of :data:`FIT_PARAMETERS` and ``m_h, m_w, l_w, g0``).
        ``"tau"`` is the input delay.
    tau : float, optional
        Input delay [s]; default ``params.tau``.

    Returns
    -------
    G : ndarray, shape (3, F), complex
    dG : ndarray, shape (len(names), 3, F), complex
        ``dG[i] = dG / d names[i]`` (per unit of that parameter).

    Notes
    -----
    The derivatives of ``A_d`` and the hold integrals come from the Frechet derivative
    of the matrix exponential of the augmented matrix ``[[A, B], [0, 0]]`` (exact, no
    finite differences). The delay derivative uses ``d Gamma(t)/dt = expm(A t) B``.
    """
    f = _as_freqs(f)
    if fs <= 0:
        raise CubliError(f"sample rate must be > 0 Hz, got {fs}")
    T = 1.0 / fs
    tau = params.tau if tau is None else float(tau)
    A, B = linearize(params)
    d, tau_f = split_delay(tau, T)
    z = np.exp(2j * np.pi * f / fs)
    dm = discretize(params, fs, tau)
    G = _frf_from_discrete(dm, z)
    M = z[:, None, None] * np.eye(3) - dm.A_d  # (F,3,3)
    Minv = np.linalg.inv(M)
    zd = z ** (-d)
    Bz = (dm.B_0[None, :] + dm.B_1[None, :] / z[:, None]) * zd[:, None]  # (F,3)
    X = np.einsum("fij,fj->fi", Minv, Bz)  # = G.T
    dG = np.zeros((len(names), 3, f.size), dtype=complex)
    for i, name in enumerate(names):
        if name == "tau":
            if tau_f == 0.0:
                # one-sided (right) derivative at whole samples: tau_f -> 0+
                Phi_late, _ = _hold_blocks(A, B, T)
                dB0 = -Phi_late @ B
                dB1 = dm.A_d @ B  # d/dtau_f of Phi(T - tau_f) Gamma(tau_f) at tau_f = 0
                dAd = np.zeros((3, 3))
            else:
                Phi_late, Gam_late = _hold_blocks(A, B, T - tau_f)
                _, Gam_early = _hold_blocks(A, B, tau_f)
                dB0 = -Phi_late @ B
                dB1 = -A @ Phi_late @ Gam_early + dm.A_d @ B
                dAd = np.zeros((3, 3))
        else:
            dA, dB = linearize_derivative(params, name)
            _, _, dAd, dGamT = _hold_blocks_derivative(A, B, dA, dB, T)
            if tau_f == 0.0:
                dB0, dB1 = dGamT, np.zeros(3)
            else:
                Pl, Gl, dPl, dGl = _hold_blocks_derivative(A, B, dA, dB, T - tau_f)
                _, Ge, _, dGe = _hold_blocks_derivative(A, B, dA, dB, tau_f)
                dB0 = dGl
                dB1 = dPl @ Ge + Pl @ dGe
        dBz = (dB0[None, :] + dB1[None, :] / z[:, None]) * zd[:, None]
        rhs_ = np.einsum("ij,fj->fi", dAd, X) + dBz
        dG[i] = np.einsum("fij,fj->fi", Minv, rhs_).T
    return G, dG


# --------------------------------------------------------------------------- identifiability


@dataclass(frozen=True)
class Identifiability:
    """Result of :func:`identifiability`.

    Attributes
    ----------
    names : tuple of str
        Free parameters examined.
    rank : int
        Numerical rank of the relative sensitivity matrix.
    singular_values : ndarray
        Its singular values, largest first.
    null_directions : ndarray, shape (len(names) - rank, len(names))
        Unit vectors of relative parameter changes ``d eta_i / eta_i`` that leave the
        FRF unchanged (to first order).
    message : str
        Plain-words verdict; names the invariance and what to fix when deficient.
    """

    names: tuple[str, ...]
    rank: int
    singular_values: np.ndarray
    null_directions: np.ndarray
    message: str

    @property
    def identifiable(self) -> bool:
        """True when the sensitivity matrix has full column rank."""
        return self.rank == len(self.names)


#: Parameters that scale together in the invariance of the edge model.
SCALE_GROUP: tuple[str, ...] = ("K_m", "C_w", "Theta", "Theta_w", "l_h")


def scaling_direction(params: EdgeParams, names: Sequence[str]) -> np.ndarray:
    """Relative parameter change of the common-scale invariance, restricted to ``names``.

    Multiplying ``K_m, C_w, Theta, Theta_w`` and the gravity moment ``mgl`` by one
    factor ``(1 + eps)`` leaves every transfer function unchanged. With ``mgl`` moved
    through ``l_h``, ``d l_h / l_h = eps * mgl / (g0 m_h l_h)``.
    """
    v = np.zeros(len(names))
    for i, n in enumerate(names):
        if n in ("K_m", "C_w", "Theta", "Theta_w"):
            v[i] = 1.0
        elif n == "l_h":
            v[i] = params.mgl / (params.g0 * params.m_h * params.l_h)
        elif n == "l_w":
            v[i] = params.mgl / (params.g0 * params.m_w * params.l_w)
        elif n in ("m_h",):
            v[i] = params.mgl / (params.g0 * params.m_h * params.l_h)
        elif n in ("m_w",):
            v[i] = params.mgl / (params.g0 * params.m_w * params.l_w)
    return v


def default_lines(fs: float = 50.0, f_min: float = 0.1, f_max: float = 5.0, df: float = 0.1):
    """Frequencies [Hz] of the default experiment's excited lines (0.1 to 5 Hz by 0.1 Hz)."""
    n = int(round(f_max / df))
    k0 = int(round(f_min / df))
    return np.arange(k0, n + 1) * df


def identifiability(
    params: EdgeParams,
    names: Sequence[str],
    f: np.ndarray | None = None,
    fs: float = 50.0,
    outputs: Sequence[int] = (0, 1, 2),
    rtol: float = 1e-7,
) -> Identifiability:
    """Check that the FRF determines a set of free parameters (local identifiability).

    The relative sensitivity matrix ``S[:, i] = eta_i dG/d eta_i`` (real and imaginary
    parts of the chosen outputs at the frequencies ``f``) is decomposed by SVD; a
    singular value below ``rtol`` times the largest marks an invariant direction.

    Parameters
    ----------
    params : EdgeParams
        Where to evaluate (the start or nominal values).
    names : sequence of str
        Free parameters.
    f : ndarray, optional
        Frequencies [Hz]; default :func:`default_lines`.
    fs : float
        Sample rate [Hz].
    outputs : sequence of int
        Output rows used (0 theta_h, 1 omega_h, 2 omega_w).
    rtol : float
        Relative singular-value threshold.

    Returns
    -------
    Identifiability
    """
    names = tuple(names)
    unknown = [n for n in names if n not in PARAM_INFO or n in ("i_max", "C_c")]
    if unknown:
        raise CubliError(f"unknown parameter(s) {', '.join(unknown)}")
    if not names:
        raise CubliError("no free parameters")
    f = default_lines(fs) if f is None else _as_freqs(f)
    values = np.array(
        [getattr(params, n) if n != "tau" else max(params.tau, 1.0 / fs) for n in names]
    )
    _, dG = frf_sampled_sensitivity(params, f, fs, names)
    dG = dG[:, list(outputs), :] * values[:, None, None]
    # each output scaled by its own magnitude, so that units do not decide the rank
    G = frf_sampled(params, f, fs)[list(outputs), :]
    dG = dG / np.abs(G)[None]
    S = np.concatenate([dG.real.reshape(len(names), -1), dG.imag.reshape(len(names), -1)], 1).T
    _, sv, Vt = np.linalg.svd(S, full_matrices=True)
    rank = int(np.sum(sv > rtol * sv[0]))
    null = Vt[rank:]
    if rank == len(names):
        message = f"identifiable: {', '.join(names)} (condition number {sv[0] / sv[-1]:.3g})"
    else:
        scale = scaling_direction(params, names)
        involved = [n for n in names if n in SCALE_GROUP]
        in_span = False
        if np.linalg.norm(scale) > 0:
            u = scale / np.linalg.norm(scale)
            in_span = np.linalg.norm(null @ u) > 1 - 1e-6
        if in_span:
            message = (
                "not identifiable: multiplying K_m, C_w, Theta, Theta_w and the gravity "
                f"moment mgl (through l_h) by one common factor leaves every transfer "
                f"function unchanged, so {', '.join(involved)} cannot all be free; fix one "
                "of them from an independent source (K_m from the motor datasheet, or "
                "Theta, or l_h from a scale and a ruler), e.g. --fix K_m=0.0251"
            )
        else:
            parts = []
            for v in null:
                big = np.abs(v) > 0.1 * np.abs(v).max()
                parts.append(
                    " + ".join(f"{v[j]:+.2f} d{names[j]}/{names[j]}" for j in np.flatnonzero(big))
                )
            message = (
                "not identifiable: the FRF does not change along "
                + "; ".join(parts)
                + "; fix one of the parameters involved"
            )
    return Identifiability(names, rank, sv, null, message)


# --------------------------------------------------------------------------- control


@dataclass(frozen=True)
class LQRDesign:
    """A discrete LQR for the edge: ``u_k = r_k - K x_k``.

    Attributes
    ----------
    K : ndarray, shape (3,)
        Feedback gain [A/rad, A s/rad, A s/rad].
    Q : ndarray (3, 3)
    R : float
    fs : float
        Controller rate [Hz].
    closed_loop_poles : ndarray
        Eigenvalues of ``A_d - B_d K`` (z-plane).
    gain_margin : tuple of float
        Lower and upper factors on the loop gain at the plant input that keep the
        closed loop stable (the controller tolerates any gain factor in between).
    phase_margin_deg : float
        Phase margin of the loop broken at the plant input [deg].
    """

    K: np.ndarray
    Q: np.ndarray
    R: float
    fs: float
    closed_loop_poles: np.ndarray
    gain_margin: tuple[float, float]
    phase_margin_deg: float


#: Bryson's-rule scales of the nominal LQR: the largest acceptable tilt [rad], housing
#: rate [rad/s] and wheel rate [rad/s], and current [A].
LQR_SCALES = {"theta_h": 0.02, "omega_h": 0.5, "omega_w": 20.0, "u": 1.0}


def lqr_edge(
    params: EdgeParams,
    fs: float = 50.0,
    Q: np.ndarray | None = None,
    R: float | None = None,
) -> LQRDesign:
    """Nominal discrete LQR of the edge (``scipy.linalg.solve_discrete_are``).

    Default weights follow Bryson's rule with :data:`LQR_SCALES`:
    ``Q = diag(1/0.02^2, 1/0.5^2, 1/20^2)`` (tilt 0.02 rad, housing rate 0.5 rad/s,
    wheel rate 20 rad/s, which brings the wheel-speed mode to about 1.3 s) and
    ``R = 1/1^2`` (current 1 A). The design uses the delay-free ZOH model at ``fs``.

    Returns
    -------
    LQRDesign
        Gain ``K`` (``u = r - K x``), closed-loop poles and stability margins.
    """
    if Q is None:
        Q = np.diag(
            [
                1 / LQR_SCALES["theta_h"] ** 2,
                1 / LQR_SCALES["omega_h"] ** 2,
                1 / LQR_SCALES["omega_w"] ** 2,
            ]
        )
    if R is None:
        R = 1 / LQR_SCALES["u"] ** 2
    dm = discretize(params, fs, tau=0.0)
    Ad, Bd = dm.A_d, dm.B_d[:, None]
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, np.array([[R]]))
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)[0]
    poles = np.linalg.eigvals(Ad - Bd @ K[None, :])
    gm, pm = loop_margins(params, K, fs)
    return LQRDesign(K, np.asarray(Q), float(R), float(fs), poles, gm, pm)


def loop_margins(
    params: EdgeParams, K: np.ndarray, fs: float, n_freq: int = 20000
) -> tuple[tuple[float, float], float]:
    """Gain and phase margins of the loop ``L(z) = K G(z)`` broken at the plant input.

    ``G(z) = (zI - A_d)^-1 (B_0 + B_1 z^-1) z^-d`` includes the input delay
    ``params.tau`` (``(zI - A_d)^-1 B_d`` without delay).

    Returns
    -------
    gain_margin : (float, float)
        Smallest and largest factor ``k`` for which the loop ``u_k = -k K x_k`` stays
        stable (bisection on the spectral radius of the delay-augmented closed loop,
        see :func:`delay_augmented`).
    phase_margin_deg : float
        Smallest distance [deg] of ``arg L`` from -180 deg where ``|L| = 1``
        (``inf`` if ``|L|`` never crosses 1).
    """
    dm = discretize(params, fs, tau=params.tau)
    Phi, Gam = delay_augmented(dm)
    K = np.asarray(K, dtype=float)
    K_aug = np.concatenate([K, np.zeros(Phi.shape[0] - K.size)])

    def stable(k: float) -> bool:
        return bool(np.max(np.abs(np.linalg.eigvals(Phi - k * np.outer(Gam, K_aug)))) < 1.0)

    def edge(lo: float, hi: float) -> float:  # lo stable, hi unstable
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if stable(mid) else (lo, mid)
        return lo

    if not stable(1.0):
        return (float("nan"), float("nan")), float("nan")
    upper = edge(1.0, 1e6) if not stable(1e6) else float("inf")
    lower = edge(1.0, 1e-6) if not stable(1e-6) else 0.0
    f = np.linspace(1e-4, fs / 2, n_freq)
    L = K @ _frf_from_discrete(dm, np.exp(2j * np.pi * f / fs))
    mag = np.abs(L)
    cross = np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0)
    if cross.size == 0:
        return (lower, upper), float("inf")
    ph = np.degrees(np.angle(-L[cross]))  # distance from -180 deg
    return (lower, upper), float(np.min(np.abs(ph)))


def closed_loop_frf(
    params: EdgeParams, K: np.ndarray, f: np.ndarray, fs: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data closed-loop responses from the reference ``r`` to ``u`` and ``y``.

    With ``u = r - K y`` and ``y = G u``: ``U/R = 1 / (1 + K G)``, ``Y/R = G U/R``.

    Returns
    -------
    U_over_R : ndarray (F,), complex
    Y_over_R : ndarray (3, F), complex
    """
    G = frf_sampled(params, f, fs)
    S = 1.0 / (1.0 + np.asarray(K) @ G)
    return S, G * S


def parameter_table(params: EdgeParams) -> Iterable[tuple[str, float, str, str]]:
    """Rows ``(name, value, unit, meaning)`` of a parameter set, for printing."""
    for name, value in params.as_dict().items():
        info = PARAM_INFO[name]
        yield name, value, info.unit, info.meaning
