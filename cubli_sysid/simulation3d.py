"""Closed-loop simulation of the 3D Cubli balancing on its corner.

What is simulated, per controller sample ``k`` (rate ``fs``, sample time ``T``):

1. Sensors at ``t_k``: six IMUs (:mod:`cubli_sysid.tilt`) on the nonlinear plant. Each
   accelerometer reads the specific force with the rigid-body terms of eq. (31)
   (``d omega x p_i + omega x (omega x p_i)`` from the plant's angular acceleration just
   before ``t_k``, i.e. with the current held over the last interval) plus white noise and
   an optional common bias; each gyro reads ``omega_h`` plus white noise and an optional
   bias; the motor controllers report the wheel rates plus white noise.
2. Estimation: ``g_hat = -M X_hat[:, 0]`` (eq. 36), gyro average, complementary filter
   (:class:`cubli_sysid.tilt.ComplementaryFilter`), pitch and roll from the filtered
   gravity.
3. Control: the corner LQR of :func:`cubli_sysid.model3d.lqr_corner` (designed on
   ``controller_params``), ``u_k = r_k - K x_hat_k - K_i xi_k``, clipped to
   ``+-i_max`` per wheel (this clipped command is what is logged as ``u``).
4. Plant: ``u_k`` plus optional white current noise is held over ``[t_k, t_k + T)``
   (zero-order hold) and the nonlinear model (:func:`cubli_sysid.model3d.rhs3d`,
   quaternion attitude) is integrated with RK4 substeps.

Excitation: :class:`CornerDesign` is a 3-input random-phase multisine with orthogonal
(DFT-matrix) phase shifts across the wheels: each random realization is played in three
experiments ``e = 0, 1, 2``, wheel ``i`` getting phases ``phi_ri + 2 pi i e / 3``, so that
at every excited line the 3 x 3 matrix of input spectra (wheels x experiments) is
``diag(a e^{j phi}) W`` with ``W`` the 3-point DFT matrix (``W W^H = 3 I``): perfectly
conditioned for a MIMO FRF ``G = Y U^-1``.

HDF5 layout of :func:`write_corner_hdf5` (documented in ``docs/corner.md``)::

    /                         attrs schema = "cubli-sysid/corner-experiment",
                              schema_version = 1, fs [Hz], tool_version,
                              metadata (JSON: settings, params, seed, controller, ...)
    /design3d                 (only with a design) attrs fs, samples_per_period,
                              periods, transient_periods, realizations,
                              experiments (3), seed; datasets lines (F,),
                              amplitudes (F,) [A], phases (R, 3, F) [rad],
                              r (R, 3, 3, N) one period per realization/experiment/wheel
    /imu                      datasets positions (n, 3) [m], rotations (n, 3, 3)
    /realizations/<j>         j = 3 r + e (or 0 without design); attrs realization,
                              experiment, start_sample, start_time [s];
                              1-D float64 datasets with attr unit:
                              t [s], r1 r2 r3 [A] (with a design), u1 u2 u3 [A],
                              beta gamma [rad] (estimated), omega_h1..3 [rad/s]
                              (averaged gyros), omega_w1..3 [rad/s] (measured)
    /realizations/<j>/truth   alpha beta gamma [rad], omega_h1..3, omega_w1..3 [rad/s]
    /realizations/<j>/imu     (optional) acc (n_k, 6, 3) [m/s^2], gyro (n_k, 6, 3)
                              [rad/s], raw readings in the sensor frames
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CubliError
from .excitation import Design, multisine
from .model3d import (
    NOMINAL3D,
    CornerParams,
    _Scalar,
    accelerations,
    corner_equilibrium,
    lqr_corner,
    quat_to_euler,
    quat_to_rotation,
    rk4_step_fast,
    state_from_euler,
)
from .tilt import (
    ComplementaryFilter,
    ImuLayout,
    TiltEstimator,
    simulate_accelerometers,
    simulate_gyros,
    tilt_from_gravity,
)

CORNER_SCHEMA = "cubli-sysid/corner-experiment"
SCHEMA_VERSION = 1

#: Logged signals of a corner experiment and their units.
CORNER_SIGNAL_UNITS: dict[str, str] = {
    "t": "s",
    **{f"r{i}": "A" for i in (1, 2, 3)},
    **{f"u{i}": "A" for i in (1, 2, 3)},
    "beta": "rad",
    "gamma": "rad",
    **{f"omega_h{i}": "rad/s" for i in (1, 2, 3)},
    **{f"omega_w{i}": "rad/s" for i in (1, 2, 3)},
}
#: True-state signals (group ``truth``) and their units.
TRUTH_UNITS: dict[str, str] = {
    "alpha": "rad",
    "beta": "rad",
    "gamma": "rad",
    **{f"omega_h{i}": "rad/s" for i in (1, 2, 3)},
    **{f"omega_w{i}": "rad/s" for i in (1, 2, 3)},
}


# --------------------------------------------------------------------------- design


@dataclass(frozen=True, eq=False)
class CornerDesign:
    """Three-input orthogonal random-phase multisine (see the module docstring).

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    periods, transient_periods : int
        Recorded and transient periods per experiment.
    lines : ndarray of int (F,)
        Excited DFT bins (``f_k = k fs / N``).
    amplitudes : ndarray (F,)
        Sine amplitude of each line on each wheel [A].
    phases : ndarray (R, 3, F)
        Random phase of line k on wheel i in realization r [rad].
    seed : int or None
    """

    fs: float
    samples_per_period: int
    periods: int
    transient_periods: int
    lines: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    seed: int | None = None
    experiments: int = field(default=3, init=False)

    def __post_init__(self) -> None:
        ph = np.asarray(self.phases, dtype=float)
        if ph.ndim != 3 or ph.shape[1] != 3:
            raise CubliError(f"corner design: phases must have shape (R, 3, F), got {ph.shape}")
        # reuse the single-input design's validation of everything else
        Design(self.fs, self.samples_per_period, self.periods, self.transient_periods,
               self.lines, self.amplitudes, ph[:, 0, :])
        object.__setattr__(self, "fs", float(self.fs))
        for k in ("samples_per_period", "periods", "transient_periods"):
            object.__setattr__(self, k, int(getattr(self, k)))
        object.__setattr__(self, "lines", np.asarray(self.lines, dtype=np.int64))
        object.__setattr__(self, "amplitudes", np.asarray(self.amplitudes, dtype=float))
        object.__setattr__(self, "phases", ph)

    @classmethod
    def from_design(cls, design: Design, seed: int | None = None) -> CornerDesign:
        """Corner design with the lines, amplitudes and timing of a single-input design.

        Wheel 1 keeps the design's phases; wheels 2 and 3 get independent uniform random
        phases from ``numpy.random.default_rng(seed)`` (default: the design's seed).
        """
        seed = design.seed if seed is None else seed
        rng = np.random.default_rng(seed)
        R, F = design.phases.shape
        ph = rng.uniform(0.0, 2 * np.pi, size=(R, 3, F))
        ph[:, 0, :] = design.phases
        return cls(design.fs, design.samples_per_period, design.periods,
                   design.transient_periods, design.lines, design.amplitudes, ph, seed)

    @property
    def realizations(self) -> int:
        """R, the number of random-phase realizations (each played in 3 experiments)."""
        return int(self.phases.shape[0])

    @property
    def f(self) -> np.ndarray:
        """Excited frequencies [Hz]."""
        return self.lines * (self.fs / self.samples_per_period)

    @property
    def samples_per_experiment(self) -> int:
        """Samples of one experiment, transient periods included."""
        return self.samples_per_period * (self.periods + self.transient_periods)

    def experiment_phases(self) -> np.ndarray:
        """Phases (R, 3 experiments, 3 wheels, F): ``phi_ri + 2 pi i e / 3``."""
        e = np.arange(3)[:, None]
        i = np.arange(3)[None, :]
        shift = 2 * np.pi * (e * i) / 3  # (e, i)
        return self.phases[:, None, :, :] + shift[None, :, :, None]

    def r(self) -> np.ndarray:
        """One period of every realization, experiment and wheel, (R, 3, 3, N) [A]."""
        return multisine(self.lines, self.amplitudes, self.experiment_phases(),
                         self.samples_per_period)

    def r_full(self, realization: int, experiment: int) -> np.ndarray:
        """Whole signal (3, samples_per_experiment) of one experiment [A]."""
        per = self.r()[realization, experiment]
        return np.tile(per, (1, self.periods + self.transient_periods))


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class CornerSettings:
    """Settings of :func:`simulate_corner` (SI units).

    Attributes
    ----------
    fs : float
        Controller / logging rate [Hz] (a design's fs overrides it).
    duration : float
        Logged time without a design [s].
    lead_in : float
        Simulated but unlogged time before the first logged sample [s].
    substeps : int
        RK4 steps per sample.
    initial_offset_deg : (float, float)
        Initial pitch and roll offsets from the plant's corner equilibrium [deg].
    initial_omega_w : (float, float, float)
        Initial wheel rates [rad/s].
    acc_noise : float
        Accelerometer white noise, each axis [m/s^2].
    acc_bias : (float, float, float)
        Bias common to all accelerometers, in {B} [m/s^2] (a tilt-measurement bias).
    gyro_noise : float
        Gyro white noise, each axis [rad/s].
    gyro_bias : (float, float, float)
        Gyro bias common to all gyros, in {B} [rad/s].
    wheel_noise : float
        Wheel-rate measurement noise [rad/s].
    input_noise : float
        White noise on the current the motors deliver [A] (process noise).
    tau_c : float
        Complementary-filter time constant [s].
    integrator : bool
        Corner LQR with wheel-angle integrators.
    fall_angle_deg : float
        Tilt from upright at which the Cubli is considered fallen [deg] (the simulation
        stops with a CubliError).
    log_imu : bool
        Also keep the raw IMU readings.
    """

    fs: float = 50.0
    duration: float = 10.0
    lead_in: float = 0.0
    substeps: int = 4
    initial_offset_deg: tuple[float, float] = (0.0, 0.0)
    initial_omega_w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_noise: float = 0.03
    acc_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_noise: float = 1e-3
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_noise: float = 5e-3
    input_noise: float = 0.0
    tau_c: float = 0.5
    integrator: bool = False
    fall_angle_deg: float = 30.0
    log_imu: bool = False

    def __post_init__(self) -> None:
        def pos(name: str, allow_zero: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (
                v >= 0 if allow_zero else v > 0)
            if not ok:
                raise CubliError(f"corner settings: {name} must be {'>=' if allow_zero else '>'}"
                                 f" 0, got {v!r}")

        for n in ("fs", "duration", "tau_c", "fall_angle_deg"):
            pos(n, allow_zero=(n == "tau_c"))
        for n in ("lead_in", "acc_noise", "gyro_noise", "wheel_noise", "input_noise"):
            pos(n, allow_zero=True)
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise CubliError(f"corner settings: substeps must be an integer >= 1, "
                             f"got {self.substeps!r}")
        for n, size in (("initial_offset_deg", 2), ("initial_omega_w", 3), ("acc_bias", 3),
                        ("gyro_bias", 3)):
            v = np.asarray(getattr(self, n), dtype=float)
            if v.shape != (size,) or not np.all(np.isfinite(v)):
                raise CubliError(f"corner settings: {n} must be {size} finite numbers")
            object.__setattr__(self, n, tuple(float(a) for a in v))


# --------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class CornerResult:
    """Output of :func:`simulate_corner`.

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    design : CornerDesign or None
    realizations : list of dict
        Logged signals of each segment (names of :data:`CORNER_SIGNAL_UNITS`), 1-D arrays.
    truth : list of dict
        True plant states of each segment (names of :data:`TRUTH_UNITS`).
    imu : list of dict or None
        ``{"acc": (n, 6, 3), "gyro": (n, 6, 3)}`` raw readings per segment.
    info : list of dict
        Per segment: realization, experiment, start_sample, start_time [s].
    layout : ImuLayout
    metadata : dict
        JSON-serialisable: settings, plant and controller parameters, seed, gains,
        equilibrium, maximum tilt, saturation fraction.
    """

    fs: float
    design: CornerDesign | None
    realizations: list[dict[str, np.ndarray]]
    truth: list[dict[str, np.ndarray]]
    imu: list[dict[str, np.ndarray]] | None
    info: list[dict]
    layout: ImuLayout
    metadata: dict


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def simulate_corner(
    params: CornerParams = NOMINAL3D,
    design: CornerDesign | Design | None = None,
    settings: CornerSettings = CornerSettings(),
    seed: int = 0,
    controller_params: CornerParams | None = None,
    layout: ImuLayout | None = None,
) -> CornerResult:
    """Simulate corner balancing (see the module docstring for what is modelled).

    Parameters
    ----------
    params : CornerParams
        The plant.
    design : CornerDesign or Design, optional
        Excitation; a single-input :class:`~cubli_sysid.excitation.Design` is turned
        into a :class:`CornerDesign` with :meth:`CornerDesign.from_design`. Without one
        the Cubli balances unexcited for ``settings.duration``.
    settings : CornerSettings
    seed : int
        Seed of all sensor and input noise (``numpy.random.default_rng(seed)``).
    controller_params : CornerParams, optional
        Model the LQR is designed on (default: the plant's).
    layout : ImuLayout, optional
        IMU positions and mounting (default: face centres).

    Returns
    -------
    CornerResult

    Raises
    ------
    CubliError
        If the Cubli falls (tilt beyond ``settings.fall_angle_deg``).
    """
    if isinstance(design, Design):
        design = CornerDesign.from_design(design)
    layout = ImuLayout() if layout is None else layout
    cparams = params if controller_params is None else controller_params
    fs = design.fs if design is not None else settings.fs
    T = 1.0 / fs
    n_lead = int(round(settings.lead_in * fs))
    if design is None:
        seg_len = [int(round(settings.duration * fs))]
        seg_id = [(0, 0)]
        r_all = np.zeros((seg_len[0], 3))
    else:
        seg_len = [design.samples_per_experiment] * (3 * design.realizations)
        seg_id = [(r, e) for r in range(design.realizations) for e in range(3)]
        per = design.r()  # (R, 3, 3, N)
        reps = design.periods + design.transient_periods
        r_all = np.concatenate(
            [np.tile(per[r, e], (1, reps)).T for r, e in seg_id], axis=0)
    n_log = int(sum(seg_len))
    n = n_lead + n_log
    if n_log < 1:
        raise CubliError("corner simulation: nothing to log (duration * fs < 1)")
    r_all = np.vstack([np.zeros((n_lead, 3)), r_all])

    ctrl = lqr_corner(cparams, fs, integrator=settings.integrator)
    est = TiltEstimator.from_layout(layout)
    filt = ComplementaryFilter(T, settings.tau_c, params.g0)
    rng = np.random.default_rng(seed)
    n_imu = layout.n
    noise_acc = rng.standard_normal((n, n_imu, 3)) * settings.acc_noise
    noise_gyro = rng.standard_normal((n, n_imu, 3)) * settings.gyro_noise
    noise_ww = rng.standard_normal((n, 3)) * settings.wheel_noise
    noise_u = rng.standard_normal((n, 3)) * settings.input_noise
    acc_bias_s = np.einsum("nji,j->ni", layout.rotations, np.asarray(settings.acc_bias))
    gyro_bias_s = np.einsum("nji,j->ni", layout.rotations, np.asarray(settings.gyro_bias))

    phi_eq = corner_equilibrium(params)
    phi_init = phi_eq + np.radians([0.0, *settings.initial_offset_deg])
    x = state_from_euler(phi_init, omega_w=settings.initial_omega_w)
    up = params.c / np.linalg.norm(params.c)  # centre-of-mass direction: "up" at rest
    cos_fall = math.cos(math.radians(settings.fall_angle_deg))

    log = {k: np.empty((n, 3)) for k in ("u", "omega_h", "omega_w")}
    log_tilt = np.empty((n, 2))
    true_x = np.empty((n, 10))
    imu_acc = np.empty((n, n_imu, 3)) if settings.log_imu else None
    imu_gyro = np.empty((n, n_imu, 3)) if settings.log_imu else None
    u_applied = np.zeros(3)
    xi = np.zeros(3)
    w_prev = None
    max_tilt = 0.0
    n_sat = 0
    phi0_c = ctrl.phi0
    fast = _Scalar(params)
    for k in range(n):  # closed loop: sequential by nature
        R = quat_to_rotation(x[:4])
        wh, ww = x[4:7], x[7:10]
        g_b = -params.g0 * R[2, :]
        cos_tilt = float(R[2, :] @ up)  # vertical . centre-of-mass direction
        tilt = math.degrees(math.acos(min(1.0, max(-1.0, cos_tilt))))
        max_tilt = max(max_tilt, tilt)
        if cos_tilt < cos_fall:
            raise CubliError(
                f"corner simulation: the Cubli fell (tilt {tilt:.1f} deg at t = {k * T:.2f} s); "
                "reduce the excitation amplitude or the initial offset"
            )
        dwh, _ = accelerations(g_b, wh, ww, u_applied, params)
        acc = simulate_accelerometers(R, wh, dwh, layout, params.g0) + acc_bias_s + noise_acc[k]
        gyro = simulate_gyros(wh, layout) + gyro_bias_s + noise_gyro[k]
        ww_m = ww + noise_ww[k]
        w_m = est.average_gyros(gyro)
        g_acc = est.gravity(acc)
        w_prop = w_m if w_prev is None else 0.5 * (w_m + w_prev)
        g_f = filt.update(g_acc, w_prop)
        w_prev = w_m
        bg = tilt_from_gravity(g_f)
        xh = np.concatenate([_wrap(bg - phi0_c[1:]), w_m, ww_m])
        u = ctrl.control(xh, xi, r_all[k])
        u_sat = np.clip(u, -params.i_max, params.i_max)
        n_sat += int(np.any(u_sat != u))
        xi = xi + T * ww_m
        log["u"][k], log["omega_h"][k], log["omega_w"][k] = u_sat, w_m, ww_m
        log_tilt[k] = bg
        true_x[k] = x
        if imu_acc is not None:
            imu_acc[k], imu_gyro[k] = acc, gyro
        u_applied = u_sat + noise_u[k]
        x = rk4_step_fast(x, u_applied, params, T, settings.substeps, fast)

    eul = quat_to_euler(true_x[:, :4])
    realizations, truth, imu, info = [], [], [] if settings.log_imu else None, []
    start = n_lead
    t_all = np.arange(n) * T
    for (ri, ei), L in zip(seg_id, seg_len, strict=True):
        sl = slice(start, start + L)
        sig: dict[str, np.ndarray] = {"t": t_all[sl].copy()}
        if design is not None:
            for i in range(3):
                sig[f"r{i + 1}"] = r_all[sl, i].copy()
        for i in range(3):
            sig[f"u{i + 1}"] = log["u"][sl, i].copy()
        sig["beta"], sig["gamma"] = log_tilt[sl, 0].copy(), log_tilt[sl, 1].copy()
        for i in range(3):
            sig[f"omega_h{i + 1}"] = log["omega_h"][sl, i].copy()
        for i in range(3):
            sig[f"omega_w{i + 1}"] = log["omega_w"][sl, i].copy()
        tr = {"alpha": eul[sl, 0].copy(), "beta": eul[sl, 1].copy(), "gamma": eul[sl, 2].copy()}
        for i in range(3):
            tr[f"omega_h{i + 1}"] = true_x[sl, 4 + i].copy()
        for i in range(3):
            tr[f"omega_w{i + 1}"] = true_x[sl, 7 + i].copy()
        realizations.append(sig)
        truth.append(tr)
        if imu is not None:
            imu.append({"acc": imu_acc[sl].copy(), "gyro": imu_gyro[sl].copy()})
        info.append({"realization": ri, "experiment": ei, "start_sample": start,
                     "start_time": start * T})
        start += L

    metadata = {
        "mode": "corner",
        "seed": int(seed),
        "settings": dataclasses.asdict(settings),
        "params": params.as_dict(),
        "controller_params": cparams.as_dict(),
        "controller": {"K": ctrl.K.tolist(), "K_i": ctrl.K_i.tolist(), "fs": fs,
                       "integrator": ctrl.integrator,
                       "closed_loop_poles_abs_max": float(np.abs(ctrl.closed_loop_poles).max())},
        "equilibrium_deg": np.degrees(phi_eq).tolist(),
        "controller_equilibrium_deg": np.degrees(phi0_c).tolist(),
        "max_tilt_deg": max_tilt,
        "saturated_fraction": n_sat / n,
        "tilt_noise_gain": est.noise_gain,
        "samples_lead_in": n_lead,
    }
    return CornerResult(fs, design, realizations, truth, imu, info, layout, metadata)


# --------------------------------------------------------------------------- HDF5


def write_corner_hdf5(path: str | Path, result: CornerResult, force: bool = False) -> Path:
    """Write a corner experiment in the layout of the module docstring (atomically).

    Raises
    ------
    CubliError
        If the output exists and ``force`` is False, or its directory is unusable.
    """
    import h5py

    from . import __version__
    from .io.files import atomic_output

    with atomic_output(path, force=force) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = CORNER_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = result.fs
            fh.attrs["tool_version"] = __version__
            fh.attrs["metadata"] = json.dumps(result.metadata, sort_keys=True)
            d = result.design
            if d is not None:
                g = fh.create_group("design3d")
                for k in ("fs", "samples_per_period", "periods", "transient_periods",
                          "realizations", "experiments"):
                    g.attrs[k] = getattr(d, k)
                if d.seed is not None:
                    g.attrs["seed"] = d.seed
                g.attrs["orthogonal"] = "dft: phases + 2 pi i e / 3 (wheel i, experiment e)"
                g.create_dataset("lines", data=d.lines).attrs["unit"] = "DFT bin"
                g.create_dataset("amplitudes", data=d.amplitudes).attrs["unit"] = "A"
                g.create_dataset("phases", data=d.phases).attrs["unit"] = "rad"
                g.create_dataset("r", data=d.r()).attrs["unit"] = "A"
            gi = fh.create_group("imu")
            gi.create_dataset("positions", data=result.layout.positions).attrs["unit"] = "m"
            gi.create_dataset("rotations", data=result.layout.rotations)
            rg = fh.create_group("realizations", track_order=True)
            for j, sig in enumerate(result.realizations):
                g = rg.create_group(str(j), track_order=True)
                for k, v in result.info[j].items():
                    g.attrs[k] = v
                for name, data in sig.items():
                    g.create_dataset(name, data=np.asarray(data, dtype=np.float64)).attrs[
                        "unit"] = CORNER_SIGNAL_UNITS[name]
                gt = g.create_group("truth", track_order=True)
                for name, data in result.truth[j].items():
                    gt.create_dataset(name, data=np.asarray(data, dtype=np.float64)).attrs[
                        "unit"] = TRUTH_UNITS[name]
                if result.imu is not None:
                    gm = g.create_group("imu")
                    gm.create_dataset("acc", data=result.imu[j]["acc"]).attrs["unit"] = "m/s^2"
                    gm.create_dataset("gyro", data=result.imu[j]["gyro"]).attrs["unit"] = "rad/s"
    return Path(path)


def read_corner_hdf5(path: str | Path) -> CornerResult:
    """Read a file of :func:`write_corner_hdf5` (untrusted-file checks of :mod:`io.hdf5`)."""
    import h5py

    from .io.hdf5 import _attr, open_h5, read_array, safe_child

    with open_h5(path, "corner experiment") as fh:
        schema = _attr(fh, "schema", str, required=False, default="")
        if schema != CORNER_SCHEMA:
            raise CubliError(f"{path}: not a corner experiment file (schema {schema!r})")
        version = _attr(fh, "schema_version", int, required=False, default=1)
        if version > SCHEMA_VERSION:
            raise CubliError(f"{path}: schema_version {version} is newer than this tool reads")
        fs = _attr(fh, "fs", float)
        try:
            metadata = json.loads(_attr(fh, "metadata", str, required=False, default="{}"))
        except json.JSONDecodeError:
            metadata = {}
        design = None
        g = safe_child(fh, "design3d", h5py.Group, required=False)
        if g is not None:
            R = _attr(g, "realizations", int)
            lines = read_array(g, "lines", ndim=1, kind="i")
            amps = read_array(g, "amplitudes", ndim=1, shape=(lines.size,))
            ph = read_array(g, "phases", ndim=3, shape=(R, 3, lines.size))
            try:
                design = CornerDesign(
                    _attr(g, "fs", float), _attr(g, "samples_per_period", int),
                    _attr(g, "periods", int), _attr(g, "transient_periods", int),
                    lines, amps, ph, _attr(g, "seed", int, required=False))
            except CubliError as exc:
                raise CubliError(f"{path}:/design3d: {exc}") from None
        gi = safe_child(fh, "imu", h5py.Group)
        pos = read_array(gi, "positions", ndim=2)
        rot = read_array(gi, "rotations", ndim=3)
        try:
            layout = ImuLayout(pos, rot)
        except CubliError as exc:
            raise CubliError(f"{path}:/imu: {exc}") from None
        rg = safe_child(fh, "realizations", h5py.Group)
        keys = sorted(rg.keys(), key=lambda k: int(k) if k.isdigit() else -1)
        if not keys or not all(k.isdigit() for k in keys):
            raise CubliError(f"{path}: /realizations must hold groups 0, 1, 2, ...")
        reals, truth, imu, info = [], [], [], []
        for k in keys:
            gk = safe_child(rg, k, h5py.Group)
            sig = {}
            for name in CORNER_SIGNAL_UNITS:
                if name in gk:
                    sig[name] = read_array(gk, name, ndim=1)
            lengths = {v.size for v in sig.values()}
            if len(lengths) != 1:
                raise CubliError(f"{path}: /realizations/{k}: signals of unequal length")
            gt = safe_child(gk, "truth", h5py.Group)
            truth.append({name: read_array(gt, name, ndim=1) for name in TRUTH_UNITS})
            gm = safe_child(gk, "imu", h5py.Group, required=False)
            if gm is not None:
                imu.append({"acc": read_array(gm, "acc", ndim=3),
                            "gyro": read_array(gm, "gyro", ndim=3)})
            info.append({a: (int(gk.attrs[a]) if a != "start_time" else float(gk.attrs[a]))
                         for a in ("realization", "experiment", "start_sample", "start_time")
                         if a in gk.attrs})
            reals.append(sig)
    return CornerResult(fs, design, reals, truth, imu if imu else None, info, layout, metadata)


# --------------------------------------------------------------------------- ROS 2 MCAP

#: Topics of :func:`write_corner_mcap`: (message type, content).
CORNER_TOPICS: dict[str, tuple[str, str]] = {
    "/cubli/imu": ("sensor_msgs/msg/Imu", "angular_velocity.x/y/z = omega_h1..3 (gyro mean)"),
    "/cubli/wheels": ("sensor_msgs/msg/JointState",
                      "name = [wheel1, wheel2, wheel3], velocity = omega_w1..3, effort = u1..3"),
    "/cubli/tilt": ("geometry_msgs/msg/Vector3Stamped", "vector.x = beta, vector.y = gamma"),
    "/cubli/excitation": ("sensor_msgs/msg/JointState",
                          "name = [excitation1..3], effort = r1..3 (with a design only)"),
    "/cubli/imu_raw/<i>": ("sensor_msgs/msg/Imu",
                           "raw IMU i in its own frame (with log_imu only)"),
}

#: Delay between a sample instant (header stamp) and its log time [ns].
RECEIVE_DELAY_NS = 1_000_000


def write_corner_mcap(path: str | Path, result: CornerResult, force: bool = False) -> Path:
    """Write a corner simulation as a ROS 2 MCAP log (topics of :data:`CORNER_TOPICS`).

    Messages are CDR with ``ros2msg`` schemas (the definitions of
    :mod:`cubli_sysid.io.mcap_ros2`). Header stamps are the sample instants (time 0 is
    the start of the simulation, lead-in included), log and publish times are the stamp
    plus :data:`RECEIVE_DELAY_NS`. SI units. MCAP metadata ``cubli-sysid`` holds the
    schema name, fs, the segment table and the simulation metadata as JSON.
    """
    from mcap_ros2.writer import Writer

    from . import __version__
    from .io.files import atomic_output
    from .io.mcap_ros2 import MSGDEFS

    res = result
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as fh:
            writer = Writer(fh)
            sch = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}
            seq: dict[str, int] = {}

            def put(topic: str, kind: str, msg: dict, t_ns: int) -> None:
                n = seq.get(topic, 0)
                lt = t_ns + RECEIVE_DELAY_NS
                writer.write_message(topic, sch[kind], msg, log_time=lt, publish_time=lt,
                                     sequence=n)
                seq[topic] = n + 1

            zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
            none9 = [-1.0] + [0.0] * 8
            for j, sig in enumerate(res.realizations):
                cols = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in sig.items()}
                stamps = np.round(np.asarray(sig["t"]) * 1e9).astype(np.int64).tolist()
                raw = res.imu[j] if res.imu is not None else None
                for k, st in enumerate(stamps):
                    hdr = {"stamp": {"sec": st // 10**9, "nanosec": st % 10**9},
                           "frame_id": "cubli_body"}
                    put("/cubli/imu", "sensor_msgs/msg/Imu", {
                        "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": none9,
                        "angular_velocity": {"x": cols["omega_h1"][k], "y": cols["omega_h2"][k],
                                             "z": cols["omega_h3"][k]},
                        "angular_velocity_covariance": none9,
                        "linear_acceleration": zero3, "linear_acceleration_covariance": none9,
                    }, st)
                    put("/cubli/wheels", "sensor_msgs/msg/JointState", {
                        "header": hdr, "name": ["wheel1", "wheel2", "wheel3"], "position": [],
                        "velocity": [cols[f"omega_w{i}"][k] for i in (1, 2, 3)],
                        "effort": [cols[f"u{i}"][k] for i in (1, 2, 3)],
                    }, st)
                    put("/cubli/tilt", "geometry_msgs/msg/Vector3Stamped", {
                        "header": hdr,
                        "vector": {"x": cols["beta"][k], "y": cols["gamma"][k], "z": 0.0},
                    }, st)
                    if "r1" in cols:
                        put("/cubli/excitation", "sensor_msgs/msg/JointState", {
                            "header": hdr, "name": ["excitation1", "excitation2", "excitation3"],
                            "position": [], "velocity": [],
                            "effort": [cols[f"r{i}"][k] for i in (1, 2, 3)],
                        }, st)
                    if raw is not None:
                        for i in range(raw["acc"].shape[1]):
                            a, g = raw["acc"][k, i], raw["gyro"][k, i]
                            put(f"/cubli/imu_raw/{i}", "sensor_msgs/msg/Imu", {
                                "header": {**hdr, "frame_id": f"imu{i}"},
                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                                "orientation_covariance": none9,
                                "angular_velocity": {"x": float(g[0]), "y": float(g[1]),
                                                     "z": float(g[2])},
                                "angular_velocity_covariance": none9,
                                "linear_acceleration": {"x": float(a[0]), "y": float(a[1]),
                                                        "z": float(a[2])},
                                "linear_acceleration_covariance": none9,
                            }, st)
            writer.add_metadata("cubli-sysid", {
                "schema": "cubli-sysid/corner-log",
                "tool_version": __version__,
                "fs": repr(float(res.fs)),
                "segments": json.dumps(res.info),
                "metadata": json.dumps(res.metadata, sort_keys=True),
                "imu_positions": json.dumps(res.layout.positions.tolist()),
                "imu_rotations": json.dumps(res.layout.rotations.tolist()),
            })
            writer.finish()
    return Path(path)


# --------------------------------------------------------------------------- one call for the CLI


def run_corner_simulation(
    output: str | Path,
    *,
    params_path: str | Path | None = None,
    design_path: str | Path | None = None,
    settings: CornerSettings = CornerSettings(),
    seed: int = 0,
    force: bool = False,
    mcap_output: str | Path | None = None,
) -> CornerResult:
    """Read inputs, simulate corner balancing, write the HDF5 log (and optionally MCAP).

    The one library call behind ``cubli-sysid simulate --mode corner``. Output paths are
    checked before the (long) simulation starts; inputs are never overwritten.

    Parameters
    ----------
    output : path-like
        HDF5 file (layout of :func:`write_corner_hdf5`).
    params_path : path-like, optional
        3D parameter TOML (``[parameters]`` and ``[imu]`` tables); default the shipped
        ``cubli-3d-nominal.toml``.
    design_path : path-like, optional
        Design HDF5 (single-input, from ``cubli-sysid design``); spread over the three
        wheels with :meth:`CornerDesign.from_design`. Without it the Cubli balances
        unexcited for ``settings.duration``.
    settings : CornerSettings
    seed : int
    force : bool
        Replace existing outputs.
    mcap_output : path-like, optional
        Also write a ROS 2 MCAP log (:func:`write_corner_mcap`).

    Returns
    -------
    CornerResult
    """
    from .io.files import check_output_path
    from .io.hdf5 import read_design
    from .model3d import load_nominal3d, read_params3d
    from .tilt import load_nominal_layout, read_imu_layout

    inputs = [p for p in (params_path, design_path) if p is not None]
    check_output_path(output, force=force, inputs=inputs)
    if mcap_output is not None:
        check_output_path(mcap_output, force=force, inputs=inputs)
        if Path(mcap_output).resolve() == Path(output).resolve():
            raise CubliError(f"the MCAP output and the HDF5 output are the same file: {output}")
    if params_path is None:
        params, layout = load_nominal3d(), load_nominal_layout()
    else:
        params, layout = read_params3d(params_path), read_imu_layout(params_path)
    design = read_design(design_path) if design_path is not None else None
    res = simulate_corner(params, design, settings, seed, layout=layout)
    write_corner_hdf5(output, res, force=force)
    if mcap_output is not None:
        write_corner_mcap(mcap_output, res, force=force)
    return res


def summary(result: CornerResult) -> dict[str, float | int | str]:
    """A few numbers worth printing after a run (for the CLI)."""
    md = result.metadata
    n = sum(int(s["t"].size) for s in result.realizations)
    u = np.concatenate([np.stack([s[f"u{i}"] for i in (1, 2, 3)]) for s in result.realizations],
                       axis=1)
    return {
        "samples": n,
        "duration_s": n / result.fs,
        "segments": len(result.realizations),
        "max_tilt_deg": float(md["max_tilt_deg"]),
        "saturated_fraction": float(md["saturated_fraction"]),
        "u_rms_A": float(np.sqrt(np.mean(u**2))),
        "equilibrium_deg": ", ".join(f"{v:.2f}" for v in md["equilibrium_deg"]),
    }
