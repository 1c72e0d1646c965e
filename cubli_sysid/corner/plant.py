"""The corner model behind the model interface the fit uses (:mod:`cubli_sysid.models`).

:data:`CORNER_MODEL` is the sampled-data corner model: paper eq. (21) linearised at the
candidate parameters' own corner equilibrium (which moves with the first mass moment
``c``), yaw dropped (section VI: ``A_hat``, ``B_hat``), zero-order hold at ``fs``, from the
wheel currents ``u1, u2, u3`` to ``beta, gamma, omega_h1..3, omega_w1..3`` (``omega_w``
relative to the housing, as the state and the log). The tilt outputs are what the
complementary filter of the tilt estimator (time constant ``tau_c``, paper section V and
``docs/corner.md``) makes of them: its linearised error ``e_k = (1 - kappa) (e_k-1 - F
(int omega dt - T (omega_k + omega_k-1) / 2))``, ``kappa = T / (tau_c + T)``, is part of
the FRF (``tau_c = 0``: the exact tilt). Parameters are the scalar names of
:data:`cubli_sysid.corner.fitparams.FIT_PARAMETERS3D` on a :class:`CornerParams`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from cubli_sysid.corner.fitparams import (
    FIT_PARAM3D_INFO,
    FIT_PARAMETERS3D,
    THETA_ENTRIES,
    as_dict3d,
    value3d,
    values3d,
    with_values3d,
)
from cubli_sysid.corner.model import linear_system, linearize3d
from cubli_sysid.corner.params import NOMINAL3D, CornerParams, params3d_from_mapping
from cubli_sysid.corner.rotations import (
    dgravity_dphi,
    euler_from_gravity,
    kinematics_inverse,
    skew,
)
from cubli_sysid.edge.identifiability import Identifiability
from cubli_sysid.edge.params import ParamInfo
from cubli_sysid.errors import CubliError

#: Outputs of the corner FRF (rows), as ``estimate`` writes them.
CORNER_OUTPUTS: tuple[str, ...] = ("beta", "gamma", "omega_h1", "omega_h2", "omega_h3",
                                   "omega_w1", "omega_w2", "omega_w3")

#: Inputs of the corner FRF (columns): the wheel currents.
CORNER_INPUTS: tuple[str, ...] = ("u1", "u2", "u3")

#: Time constant of the simulator's complementary tilt filter [s] (``CornerSettings.tau_c``).
TAU_C_DEFAULT = 0.5

#: A fitted parameter whose relative std is this many times the median relative std of
#: the free parameters (and above 1 %) is reported as poorly determined.
POOR_FACTOR = 10.0

_N = 8  # states (beta, gamma, omega_h, omega_w)


def _units() -> dict[str, str]:
    return {**{o: "rad" for o in CORNER_OUTPUTS[:2]},
            **{o: "rad/s" for o in CORNER_OUTPUTS[2:]}}


@dataclass(frozen=True)
class CornerModel:
    """The sampled-data (ZOH) corner model ``(u1, u2, u3) -> (beta, gamma, omega_h, omega_w)``.

    Attributes
    ----------
    name : str
        ``"corner"``, recorded in fit files.
    description : str
        One line for reports.
    inputs, outputs : tuple of str
        Signal names of the columns and rows of the FRF.
    input_units, output_units : dict
        Their units.
    param_info : dict of str to ParamInfo
        Every fit parameter's unit and meaning.
    fit_parameters : tuple of str
        :data:`FIT_PARAMETERS3D`.
    default_free : tuple of str
        All but ``K_m_1..3`` (the datasheet values: with them free one rank is lost).
    nominal : CornerParams
    tau_c : float
        Time constant of the complementary tilt filter [s] whose estimates ``beta``,
        ``gamma`` are (0: exact tilt).
    """

    name: str = "corner"
    description: str = "Cubli on its corner, sampled-data (zero-order hold) model"
    inputs: tuple[str, ...] = CORNER_INPUTS
    outputs: tuple[str, ...] = CORNER_OUTPUTS
    input_units: Mapping[str, str] = field(default_factory=lambda: dict.fromkeys(
        CORNER_INPUTS, "A"))
    output_units: Mapping[str, str] = field(default_factory=_units)
    param_info: Mapping[str, ParamInfo] = field(default_factory=lambda: {
        n: ParamInfo(u, m, allow_zero=n.startswith("C_w"))
        for n, (u, m) in FIT_PARAM3D_INFO.items()})
    fit_parameters: tuple[str, ...] = FIT_PARAMETERS3D
    default_free: tuple[str, ...] = tuple(n for n in FIT_PARAMETERS3D
                                          if not n.startswith("K_m"))
    nominal: CornerParams = NOMINAL3D
    tau_c: float = TAU_C_DEFAULT

    # ------------------------------------------------------------------ parameters

    def value(self, params: CornerParams, name: str) -> float:
        """The value of fit parameter ``name`` [its unit]."""
        return value3d(params, name)

    def to_vector(self, params: CornerParams, names: Sequence[str]) -> np.ndarray:
        """The values of ``names`` as an array [SI units]."""
        return values3d(params, names)

    def from_vector(self, params: CornerParams, names: Sequence[str],
                    x: np.ndarray) -> CornerParams:
        """``params`` with ``names`` set to ``x`` (CubliError outside the physical domain)."""
        return with_values3d(params, dict(zip(names, (float(v) for v in x), strict=True)))

    def with_values(self, params: CornerParams, values: Mapping[str, float]) -> CornerParams:
        """``params`` with some fit parameters changed (validated)."""
        return with_values3d(params, values)

    def as_dict(self, params: CornerParams) -> dict[str, float]:
        """Every fit parameter as ``{name: value}``."""
        return as_dict3d(params)

    def from_mapping(self, doc: Mapping, origin: str = "parameters") -> CornerParams:
        """Parameters from a parsed 3D parameter file (``[parameters]`` table)."""
        return params3d_from_mapping(doc, origin)

    def from_values(self, values: Mapping[str, float]) -> CornerParams:
        """Parameters from ``{fit parameter: value}`` (the rest of the body nominal)."""
        return with_values3d(self.nominal, values)

    def format(self, params: CornerParams, description: str = "",
               sources: Mapping[str, str] | None = None) -> str:
        """The TOML text of a 3D parameter file (``simulate --mode corner --params`` reads
        it): the total inertia ``Theta`` about O and the rest of the body."""
        return format_params3d(params, description, sources)

    def coordinate(self, name: str) -> str:
        """How a fit searches ``name``: ``"log"`` of ``value / start`` for every parameter
        (an off-diagonal inertia keeps the sign of its start)."""
        return "log"

    def linear_scale(self, name: str, fs: float) -> float:
        """Unused: the corner model has no linear coordinate."""
        return 1.0

    def linear_bounds(self, name: str) -> tuple[float, float]:
        """Unused: the corner model has no linear coordinate."""
        return -np.inf, np.inf

    def fit_description(self, params: CornerParams, free: Sequence[str], fs: float) -> str:
        """One line on the model a fit used, for the fit file."""
        tilt = (f"tilt through the complementary filter (tau_c = {self.tau_c:g} s)"
                if self.tau_c > 0 else "exact tilt")
        return (f"sampled-data corner model (eq. 21 at the corner equilibrium of the "
                f"parameters, yaw dropped, zero-order hold at fs = {fs:g} Hz, {tilt})")

    # ------------------------------------------------------------------ responses

    def frf(self, params: CornerParams, f: np.ndarray, fs: float) -> np.ndarray:
        """Sampled-data FRF, shape (8, 3, F) [rad/A, rad/(s A)]."""
        lin = linearize3d(params)
        E = _zoh_blocks(lin.A_hat, lin.B_hat, 1.0 / float(fs))
        return _response(E, lin.F, _freqs(f), float(fs), self.tau_c)[0]

    def frf_sensitivity(self, params: CornerParams, f: np.ndarray, fs: float,
                        names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """FRF (8, 3, F) and its derivatives (n, 8, 3, F) per unit of each parameter.

        The derivatives of ``A_hat``, ``B_hat`` and ``F`` (which move with the equilibrium)
        are 4-point central differences of the closed-form linearisation; the ZOH and
        the response are differentiated exactly (Frechet derivative of the matrix
        exponential, derivative of the resolvent).
        """
        f = _freqs(f)
        T = 1.0 / float(fs)
        q = _physics(params)
        A, B, Fk = linear_blocks(q)
        M = _zoh_matrix(A, B, T)
        E = scipy.linalg.expm(M)
        G, parts = _response(E, Fk, f, float(fs), self.tau_c, keep=True)
        dG = np.empty((len(names),) + G.shape, dtype=complex)
        for i, name in enumerate(names):
            if name not in FIT_PARAMETERS3D:
                raise CubliError(f"unknown corner parameter {name!r}")
            dA, dB, dF = _linearisation_derivative(q, name)
            dE = scipy.linalg.expm_frechet(M, _van_loan(dA, dB, T), compute_expm=False)
            dG[i] = _response_derivative(E, dE, Fk, dF, parts, f, float(fs), self.tau_c)
        return G, dG

    def fit_warnings(self, params: CornerParams, std: Mapping[str, float]) -> list[str]:
        """Poorly determined parameters of a fit: relative std :data:`POOR_FACTOR` times
        the median of the free parameters' and above 1 % (the wheel dampings ``C_w``: the
        friction corner ``Theta_w / C_w``, near 0.014 Hz, lies below the band)."""
        rel = {n: s / abs(value3d(params, n)) for n, s in std.items()
               if np.isfinite(s) and value3d(params, n) != 0}
        if len(rel) < 3:
            return []
        med = float(np.median(list(rel.values())))
        poor = [n for n, r in rel.items() if r > POOR_FACTOR * med and r > 0.01]
        if not poor:
            return []
        worst = ", ".join(f"{n} {100 * rel[n]:.2g} %" for n in poor)
        return [f"poorly determined (relative std {worst}, against a median of "
                f"{100 * med:.2g} % for the free parameters)"
                + ("; the wheel friction corner Theta_w/C_w lies below the excited band"
                   if any(n.startswith("C_w") for n in poor) else "")]

    def identifiability(self, params: CornerParams, names: Sequence[str], f: np.ndarray,
                        fs: float, rows: Sequence[int], rtol: float = 1e-7
                        ) -> Identifiability:
        """Local identifiability of ``names`` from the vec(G) elements ``rows``."""
        return corner_identifiability(self, params, names, f, fs, rows, rtol)


# --------------------------------------------------------------------------- the response


def _freqs(f) -> np.ndarray:
    f = np.atleast_1d(np.asarray(f, dtype=float))
    if f.ndim != 1 or not np.all(np.isfinite(f)):
        raise CubliError("frequencies must be a finite 1-D array")
    return f


def _van_loan(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    """``T [[A, B, 0], [0, 0, 0], [I, 0, 0]]`` (19 x 19): its exponential holds the ZOH
    pair and the integrals of the state over one sample (for ``A, B`` or their
    derivatives, with the identity block only in the former)."""
    n, m = B.shape
    M = np.zeros((2 * n + m, 2 * n + m))
    M[:n, :n], M[:n, n:n + m] = A, B
    return M * T


def _zoh_matrix(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    """:func:`_van_loan` with the identity block that integrates the state."""
    M = _van_loan(A, B, T)
    M[_N + 3:, :_N] = np.eye(_N) * T
    return M


def _zoh_blocks(A: np.ndarray, B: np.ndarray, T: float) -> np.ndarray:
    return scipy.linalg.expm(_zoh_matrix(A, B, T))


def _split_blocks(E: np.ndarray):
    n = _N
    return E[:n, :n], E[:n, n:n + 3], E[n + 3:, :n], E[n + 3:, n:n + 3]


def _response(E: np.ndarray, Fkin: np.ndarray, f: np.ndarray, fs: float, tau_c: float,
              keep: bool = False):
    """The FRF (8, 3, F) from the exponential ``E`` of :func:`_van_loan` (with the
    integral block) and the kinematics ``F`` at the equilibrium; with ``keep`` also the
    intermediate arrays for the derivative."""
    Ad, Bd, Phi1, Gam1 = _split_blocks(E)
    T = 1.0 / fs
    z = np.exp(2j * np.pi * f / fs)
    X = np.linalg.solve(z[:, None, None] * np.eye(_N) - Ad, np.broadcast_to(Bd, (z.size,
                                                                             _N, 3)))
    Y = X.copy()
    kap = T / (tau_c + T)
    den = 1.0 - (1.0 - kap) / z  # (F,)
    diff = None
    if tau_c > 0:
        integral = (Phi1[2:5] @ X + Gam1[2:5]) / z[:, None, None]
        trapezoid = T * (1 + 1 / z)[:, None, None] / 2 * X[:, 2:5]
        diff = integral - trapezoid  # (F, 3, 3)
        Y[:, :2] += -(1 - kap) * (Fkin[1:3] @ diff) / den[:, None, None]
    G = np.moveaxis(Y, 0, -1)
    return (G, (X, diff, z, den)) if keep else (G, None)


def _response_derivative(E, dE, Fkin, dF, parts, f, fs, tau_c) -> np.ndarray:
    """Derivative (8, 3, F) of :func:`_response` along ``dE``, ``dF``."""
    X, diff, z, den = parts
    Ad = E[:_N, :_N]
    dAd, dBd, dPhi1, dGam1 = _split_blocks(dE)
    Phi1 = E[_N + 3:, :_N]
    T = 1.0 / fs
    rhs = dAd @ X + dBd
    dX = np.linalg.solve(z[:, None, None] * np.eye(_N) - Ad, rhs)
    dY = dX.copy()
    if tau_c > 0:
        kap = T / (tau_c + T)
        dint = (dPhi1[2:5] @ X + Phi1[2:5] @ dX + dGam1[2:5]) / z[:, None, None]
        dtrap = T * (1 + 1 / z)[:, None, None] / 2 * dX[:, 2:5]
        dY[:, :2] += -(1 - kap) * (dF[1:3] @ diff + Fkin[1:3] @ (dint - dtrap)) \
            / den[:, None, None]
    return np.moveaxis(dY, 0, -1)


def _physics(params: CornerParams) -> dict[str, np.ndarray]:
    """The quantities the linearisation depends on: ``Theta``, ``c``, ``Theta_w``, ``C_w``,
    ``K_m`` (copies) and ``g0``."""
    return {"Theta": np.array(params.Theta, dtype=float), "c": np.array(params.c, dtype=float),
            "Theta_w": np.array(params.Theta_w, dtype=float),
            "C_w": np.array(params.C_w, dtype=float), "K_m": np.array(params.K_m, dtype=float),
            "g0": float(params.g0)}


def linear_blocks(q: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A_hat, B_hat, F)`` of eq. (21) at the corner equilibrium from the raw physical
    quantities of :func:`_physics` (what :func:`cubli_sysid.corner.model.linearize3d`
    computes from a :class:`CornerParams`, without building one: the derivatives perturb
    these arrays directly)."""
    c = q["c"]
    phi0 = euler_from_gravity(-c / np.linalg.norm(c))
    Fk = kinematics_inverse(phi0)
    A, B = linear_system(Fk, q["Theta"] - np.diag(q["Theta_w"]), q["Theta_w"],
                         skew(c) @ dgravity_dphi(phi0, q["g0"]), q["C_w"], q["K_m"])
    return A[1:, 1:], B[1:], Fk


def _perturbed(q: Mapping, name: str, value: float) -> dict:
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in q.items()}
    if name in THETA_ENTRIES:
        i, j = THETA_ENTRIES[name]
        out["Theta"][i, j] = out["Theta"][j, i] = value
    else:
        base, _, idx = name.rpartition("_")
        out[base][int(idx) - 1] = value
    return out


def _linearisation_derivative(q: Mapping, name: str):
    """``d(A_hat, B_hat, F)/d name`` by 4-point central differences of
    :func:`linear_blocks` (step 1e-4 of the value's magnitude: truncation ~1e-16, round-off
    ~1e-12 relative)."""
    base = _perturbed(q, name, 0.0)  # a copy; the value is set below
    if name in THETA_ENTRIES:
        i, j = THETA_ENTRIES[name]
        v = float(q["Theta"][i, j])
    else:
        b, _, idx = name.rpartition("_")
        v = float(q[b][int(idx) - 1])
    h = 1e-4 * (abs(v) if v != 0 else 1e-4)
    w = {-2: 1.0, -1: -8.0, 1: 8.0, 2: -1.0}
    out = [np.zeros((_N, _N)), np.zeros((_N, 3)), np.zeros((3, 3))]
    for k, wk in w.items():
        for acc, blk in zip(out, linear_blocks(_perturbed(base, name, v + k * h)),
                            strict=True):
            acc += wk * blk
    return tuple(o / (12.0 * h) for o in out)


# --------------------------------------------------------------------------- identifiability


def corner_identifiability(model: CornerModel, params: CornerParams, names: Sequence[str],
                           f: np.ndarray, fs: float, rows: Sequence[int],
                           rtol: float = 1e-7) -> Identifiability:
    """Check that the vec(G) elements ``rows`` determine the free set ``names``.

    The relative sensitivities ``S[:, i] = eta_i dG/d eta_i`` of every element, scaled by
    its output's rms over the inputs and lines (so that units do not decide), real and imaginary
    parts stacked, are decomposed by SVD; a singular value below ``rtol`` times the
    largest marks an invariant direction. With every parameter free, multiplying all
    torques and inertias (``Theta``, ``c``, ``Theta_w``, ``C_w``, ``K_m``) by one factor
    leaves the FRF unchanged: that direction is named in the message.
    """
    names = tuple(names)
    unknown = [n for n in names if n not in FIT_PARAMETERS3D]
    if unknown:
        raise CubliError(f"unknown corner parameter(s) {', '.join(unknown)}")
    if not names:
        raise CubliError("no free parameters")
    f = _freqs(f)
    G, dG = model.frf_sensitivity(params, f, fs, names)
    dGv = np.swapaxes(dG, 1, 2).reshape(len(names), -1, f.size)[:, list(rows)]
    # each element scaled by its output's rms over the inputs and lines (an element can
    # vanish: beta/u1 of the symmetric nominal cube)
    out_rms = np.sqrt(np.mean(np.abs(G) ** 2, axis=(1, 2)))
    scale = out_rms[np.asarray(list(rows)) % G.shape[0]]
    dGv = dGv * values3d(params, names)[:, None, None] / scale[None, :, None]
    S = np.concatenate([dGv.real.reshape(len(names), -1),
                        dGv.imag.reshape(len(names), -1)], 1).T
    _, sv, Vt = np.linalg.svd(S, full_matrices=False)
    rank = int(np.sum(sv > rtol * sv[0]))
    null = Vt[rank:]
    if rank < len(names):
        return Identifiability(names, rank, sv, null, _invariance_message(names, null),
                               np.full(len(names), np.inf))
    rel = np.sqrt(np.diag(Vt.T @ np.diag(sv ** -2.0) @ Vt))
    msg = f"identifiable: {', '.join(names)} (condition number {sv[0] / sv[-1]:.3g})"
    return Identifiability(names, rank, sv, null, msg, rel)


def _invariance_message(names: tuple[str, ...], null: np.ndarray) -> str:
    """Why ``names`` are not identifiable: the common scale, or the null directions."""
    ones = np.ones(len(names)) / np.sqrt(len(names))
    if null.shape[0] >= 1 and np.linalg.norm(null @ ones) > 1 - 1e-6:
        km = [n for n in names if n.startswith("K_m")]
        return ("not identifiable: multiplying every torque and inertia (Theta, the first "
                "mass moment c, Theta_w, C_w and K_m) by one common factor leaves every "
                f"transfer function unchanged, so {', '.join(names)} cannot all be free; fix "
                "the scale from an independent source, e.g. the motor torque constants from "
                "the datasheet (" + ", ".join(f"--fix {n}=0.0251" for n in km[:1]) +
                (" and the other K_m" if len(km) > 1 else "") + ")")
    parts = []
    for v in null:
        big = np.abs(v) > 0.1 * np.abs(v).max()
        parts.append(" + ".join(f"{v[j]:+.2f} d{names[j]}/{names[j]}"
                                for j in np.flatnonzero(big)))
    return ("not identifiable: the FRF does not change along " + "; ".join(parts)
            + "; fix one of the parameters involved")


# --------------------------------------------------------------------------- the file


def _toml_value(v) -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", " ") + '"'


def format_params3d(p: CornerParams, description: str = "",
                    sources: Mapping[str, str] | None = None) -> str:
    """The TOML text of a 3D parameter file holding ``p``.

    The inertia is written as ``Theta``, the total about O with the wheels locked (what a
    fit estimates; :func:`cubli_sysid.corner.params.params3d_from_mapping` back-computes the
    housing part), the fit parameters' sources (``{fit name: text}``) as comments.
    """
    lines = ['schema = "cubli-sysid/corner-params"']
    if description:
        lines.append(f"description = {_toml_string(description)}")
    lines += ["", "[parameters]"]
    sources = dict(sources or {})
    notes = [f"# {k}: {v}" for k, v in sources.items()]
    if notes:
        lines += ["# fitted values:"] + notes
    lines.append("# [kg m^2] total inertia about the pivot O, wheels locked, in {B}")
    lines.append(f"Theta = {_toml_value(p.Theta)}")
    for name in ("m_h", "r_h", "m_w", "r_w", "Theta_w", "Theta_w_t", "K_m", "C_w", "g0",
                 "i_max"):
        lines.append(f"{name} = {_toml_value(getattr(p, name))}")
    return "\n".join(lines) + "\n"


#: The corner model (complementary tilt filter of the simulator, tau_c = 0.5 s).
CORNER_MODEL = CornerModel()

__all__ = ["CORNER_INPUTS", "CORNER_MODEL", "CORNER_OUTPUTS", "Identifiability",
           "CornerModel", "corner_identifiability", "format_params3d", "linear_blocks"]
