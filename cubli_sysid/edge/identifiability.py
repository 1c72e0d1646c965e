"""Which edge parameters an FRF can determine (rank of the sensitivities)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.edge.model import _as_freqs, frf_sampled, frf_sampled_sensitivity
from cubli_sysid.edge.params import PARAM_INFO, EdgeParams
from cubli_sysid.errors import CubliError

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
    relative_std : ndarray or None
        Where a model gives it (the corner model): ``sqrt(diag((S' S)^-1))`` of the
        relative sensitivities ``S`` (each element scaled by its rms), the relative std of
        each parameter for equal relative errors on every element (inf when not
        identifiable); only the ratios mean something.
    """

    names: tuple[str, ...]
    rank: int
    singular_values: np.ndarray
    null_directions: np.ndarray
    message: str
    relative_std: np.ndarray | None = None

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
        message = _invariance_message(params, names, null)
    return Identifiability(names, rank, sv, null, message)


def _invariance_message(params: EdgeParams, names: tuple[str, ...], null: np.ndarray) -> str:
    """Why ``names`` are not identifiable: the common scaling, or the null directions."""
    scale = scaling_direction(params, names)
    involved = [n for n in names if n in SCALE_GROUP]
    in_span = False
    if np.linalg.norm(scale) > 0:
        u = scale / np.linalg.norm(scale)
        in_span = np.linalg.norm(null @ u) > 1 - 1e-6
    if in_span:
        return (
            "not identifiable: multiplying K_m, C_w, Theta, Theta_w and the gravity "
            f"moment mgl (through l_h) by one common factor leaves every transfer "
            f"function unchanged, so {', '.join(involved)} cannot all be free; fix one "
            "of them from an independent source (K_m from the motor datasheet, or "
            "Theta, or l_h from a scale and a ruler), e.g. --fix K_m=0.0251"
        )
    parts = []
    for v in null:
        big = np.abs(v) > 0.1 * np.abs(v).max()
        parts.append(
            " + ".join(f"{v[j]:+.2f} d{names[j]}/{names[j]}" for j in np.flatnonzero(big))
        )
    return (
        "not identifiable: the FRF does not change along "
        + "; ".join(parts)
        + "; fix one of the parameters involved"
    )
