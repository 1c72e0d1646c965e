"""How well a corner run balanced: tilt from the plant's true balance point, wheel speeds.

The tilt of a run is measured on the simulator's true attitude against the **plant's own**
corner equilibrium (its centre of mass straight above the pivot), not against the
controller's setpoint: a controller designed on a model with the centre of mass elsewhere
regulates about the wrong point, and measuring against its own setpoint would hide exactly
that. The tilt angle is the angle between the vertical and the direction of the first mass
moment ``c`` (zero at the balance point, whatever the yaw); pitch and roll deviations are
the zyx Euler angles ``beta, gamma`` minus the plant's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from cubli_sysid.corner.model import corner_equilibrium
from cubli_sysid.corner.params import CornerParams
from cubli_sysid.corner.rotations import euler_to_rotation


@dataclass(frozen=True)
class BalanceMetrics:
    """Root-mean-square figures of a corner run (true states).

    Attributes
    ----------
    tilt_rms_deg : float
        RMS angle between the vertical and the centre-of-mass direction [deg].
    tilt_max_deg : float
        Its largest value [deg].
    pitch_rms_deg, roll_rms_deg : float
        RMS of ``beta - beta0``, ``gamma - gamma0`` about the plant's equilibrium [deg].
    tilt_mean_deg : (float, float)
        Mean pitch and roll deviation from the plant's equilibrium [deg] (a steady offset).
    omega_w_rms : float
        RMS wheel rate over the three wheels [rad/s].
    omega_w_rms_each : (float, float, float)
    omega_h_rms : float
        RMS housing rate over the three axes [rad/s].
    u_rms : float
        RMS current command over the three wheels [A] (None without the log).
    samples : int
    """

    tilt_rms_deg: float
    tilt_max_deg: float
    pitch_rms_deg: float
    roll_rms_deg: float
    tilt_mean_deg: tuple[float, float]
    omega_w_rms: float
    omega_w_rms_each: tuple[float, float, float]
    omega_h_rms: float
    u_rms: float | None
    samples: int

    def as_dict(self) -> dict:
        """JSON-friendly fields."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def tilt_from_balance_deg(plant: CornerParams, beta: np.ndarray,
                          gamma: np.ndarray) -> np.ndarray:
    """Angle between the vertical and the centre-of-mass direction [deg], per sample."""
    beta, gamma = np.asarray(beta, dtype=float), np.asarray(gamma, dtype=float)
    phi = np.stack([np.zeros_like(beta), beta, gamma], axis=-1)
    up = euler_to_rotation(phi)[..., 2, :]  # R' e3: the vertical in {B}
    c = plant.c / np.linalg.norm(plant.c)
    return np.degrees(np.arccos(np.clip(up @ c, -1.0, 1.0)))


def balance_metrics(plant: CornerParams, truth: Sequence[Mapping[str, np.ndarray]],
                    logged: Sequence[Mapping[str, np.ndarray]] | None = None,
                    skip: int = 0) -> BalanceMetrics:
    """The :class:`BalanceMetrics` of a run's true states.

    Parameters
    ----------
    plant : CornerParams
        The true plant (its balance point is the reference).
    truth : sequence of mapping
        The run's true-state segments (``CornerResult.truth``: ``beta``, ``gamma``
        [rad], ``omega_h1..3``, ``omega_w1..3`` [rad/s]).
    logged : sequence of mapping, optional
        The logged segments (``CornerResult.realizations``), for the current ``u1..3``.
    skip : int
        Samples left out at the start of every segment (e.g. a transient).
    """
    def cat(segs, name: str) -> np.ndarray:
        return np.concatenate([np.asarray(s[name], dtype=float)[skip:] for s in segs])

    beta, gamma = cat(truth, "beta"), cat(truth, "gamma")
    tilt = tilt_from_balance_deg(plant, beta, gamma)
    phi0 = corner_equilibrium(plant)
    d_beta = np.degrees(beta - phi0[1])
    d_gamma = np.degrees((gamma - phi0[2] + np.pi) % (2 * np.pi) - np.pi)
    ww = np.stack([cat(truth, f"omega_w{i}") for i in (1, 2, 3)])
    wh = np.stack([cat(truth, f"omega_h{i}") for i in (1, 2, 3)])
    u_rms = None
    if logged is not None:
        u = np.stack([cat(logged, f"u{i}") for i in (1, 2, 3)])
        u_rms = float(np.sqrt(np.mean(u ** 2)))

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.square(x))))

    return BalanceMetrics(
        tilt_rms_deg=rms(tilt), tilt_max_deg=float(tilt.max()),
        pitch_rms_deg=rms(d_beta), roll_rms_deg=rms(d_gamma),
        tilt_mean_deg=(float(d_beta.mean()), float(d_gamma.mean())),
        omega_w_rms=rms(ww), omega_w_rms_each=tuple(float(rms(w)) for w in ww),
        omega_h_rms=rms(wh), u_rms=u_rms, samples=int(beta.size))
