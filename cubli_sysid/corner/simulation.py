"""Closed-loop simulation of the 3D Cubli balancing on its corner."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from cubli_sysid.corner.control import CornerLQR, check_stabilises, lqr_corner
from cubli_sysid.corner.design import CornerDesign
from cubli_sysid.corner.model import (
    _Scalar,
    accelerations,
    corner_equilibrium,
    rk4_step_fast,
    state_from_euler,
)
from cubli_sysid.corner.params import NOMINAL3D, CornerParams
from cubli_sysid.corner.rotations import quat_to_euler, quat_to_rotation
from cubli_sysid.corner.tilt import (
    ComplementaryFilter,
    ImuLayout,
    TiltEstimator,
    simulate_accelerometers,
    simulate_gyros,
    tilt_from_gravity,
)
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import OrthogonalDesign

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
        Corner LQR with wheel-angle integrators (default): they regulate the Cubli about
        its true balance point, wherever the model puts it. The run starts with them at
        their steady state for the plant at rest there, as after a long balancing.
    setpoint_deg : (float, float), optional
        Pitch and roll of the balance point the controller regulates about [deg];
        default the controller model's corner equilibrium. Without integrators a setpoint
        off the plant's balance point leaves the wheels spinning at a constant speed.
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
    integrator: bool = True
    setpoint_deg: tuple[float, float] | None = None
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
                        ("gyro_bias", 3), ("setpoint_deg", 2)):
            if getattr(self, n) is None and n == "setpoint_deg":
                continue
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
    design: CornerDesign | OrthogonalDesign | Design | None = None,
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
    design : CornerDesign, OrthogonalDesign or Design, optional
        Excitation: a 3-input orthogonal design (``design --inputs 3``), or a
        single-input :class:`~cubli_sysid.excitation.Design`, turned into a
        :class:`CornerDesign` with :meth:`CornerDesign.from_design`. Without one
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
        If the controller does not stabilise the plant (linearised sampled loop,
        :func:`~cubli_sysid.corner.control.check_stabilises`; checked before simulating)
        or the Cubli falls (tilt beyond ``settings.fall_angle_deg``).
    """
    if isinstance(design, Design):
        design = CornerDesign.from_design(design)
    elif isinstance(design, OrthogonalDesign) and not isinstance(design, CornerDesign):
        design = CornerDesign.of(design)
    layout = ImuLayout() if layout is None else layout
    cparams = params if controller_params is None else controller_params
    fs = design.fs if design is not None else settings.fs
    sched = _Schedule.build(design, settings, fs)
    n = sched.r_all.shape[0]

    ctrl, balance = _balancing_controller(params, cparams, settings, fs)
    est = TiltEstimator.from_layout(layout)
    noise = _CornerNoise.draw(np.random.default_rng(seed), n, layout, settings)
    phi_eq = corner_equilibrium(params)
    phi_init = phi_eq + np.radians([0.0, *settings.initial_offset_deg])
    x0 = state_from_euler(phi_init, omega_w=settings.initial_omega_w)
    trace = _run_loop(params, ctrl, est, layout, settings, sched.r_all, noise, x0, fs,
                      np.asarray(balance["integrator_start"]))
    realizations, truth, imu, info = _split_segments(trace, sched, design is not None, fs)

    metadata = {
        "mode": "corner",
        "seed": int(seed),
        "settings": dataclasses.asdict(settings),
        "params": params.as_dict(),
        "controller_params": cparams.as_dict(),
        "controller": {"K": ctrl.K.tolist(), "K_i": ctrl.K_i.tolist(), "fs": fs,
                       "integrator": ctrl.integrator,
                       "closed_loop_poles_abs_max": float(np.abs(ctrl.closed_loop_poles).max()),
                       "plant_loop_radius": balance.pop("plant_loop_radius")},
        "balance_point": balance,
        "equilibrium_deg": np.degrees(phi_eq).tolist(),
        "controller_equilibrium_deg": np.degrees(ctrl.phi0).tolist(),
        "max_tilt_deg": trace.max_tilt,
        "saturated_fraction": trace.n_sat / n,
        "tilt_noise_gain": est.noise_gain,
        "samples_lead_in": sched.n_lead,
    }
    return CornerResult(fs, design, realizations, truth, imu, info, layout, metadata)


def _balancing_controller(params: CornerParams, cparams: CornerParams,
                          settings: CornerSettings, fs: float) -> tuple[CornerLQR, dict]:
    """The corner LQR of ``cparams``, refused unless it stabilises ``params``, and how it
    regulates the balance point (the ``balance_point`` metadata, JSON-friendly).

    With integrators, their start ``xi0`` is the steady state for the plant at rest at its
    balance point: ``K x_c + K_i xi0 = 0`` with ``x_c`` that point as the controller sees
    it (so the run begins as after a long balancing, not with a jump of current).
    """
    sp = None if settings.setpoint_deg is None else np.radians(settings.setpoint_deg)
    ctrl = lqr_corner(cparams, fs, integrator=settings.integrator, setpoint=sp)
    rho = check_stabilises(params, ctrl)
    offset = _wrap(corner_equilibrium(params)[1:] - ctrl.phi0[1:])
    xi0 = np.zeros(3)
    if ctrl.integrator:
        xi0 = -np.linalg.lstsq(ctrl.K_i, ctrl.K[:, :2] @ offset, rcond=None)[0]
        how = "wheel-angle integrators"
        if sp is not None:
            how += " about the given setpoint"
    else:
        how = "setpoint given" if sp is not None else "controller model's equilibrium"
    return ctrl, {
        "method": how,
        "integrator": bool(ctrl.integrator),
        "setpoint_deg": np.degrees(ctrl.phi0[1:]).tolist(),
        "setpoint_source": "given" if sp is not None else "controller model",
        "plant_offset_deg": np.degrees(offset).tolist(),
        "integrator_start": xi0.tolist(),
        "plant_loop_radius": rho,
    }


@dataclass(frozen=True)
class _Schedule:
    """The logged segments of a corner run and the reference of every simulated sample.

    ``seg_len`` and ``seg_id`` (realization, experiment) per segment; ``r_all``
    (n_lead + sum(seg_len), 3): the references [A], zero in the unlogged lead-in.
    """

    seg_len: list[int]
    seg_id: list[tuple[int, int]]
    r_all: np.ndarray
    n_lead: int

    @classmethod
    def build(cls, design: CornerDesign | None, settings: CornerSettings,
              fs: float) -> _Schedule:
        """One segment of ``settings.duration`` without a design, else one per experiment."""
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
        if n_log < 1:
            raise CubliError("corner simulation: nothing to log (duration * fs < 1)")
        r_all = np.vstack([np.zeros((n_lead, 3)), r_all])
        return cls(seg_len, seg_id, r_all, n_lead)


@dataclass(frozen=True)
class _CornerNoise:
    """Sensor and input noise of every sample, and the IMU biases in each sensor frame.

    ``acc``, ``gyro`` (n, n_imu, 3) [m/s^2, rad/s]; ``ww``, ``u`` (n, 3) [rad/s, A];
    ``acc_bias``, ``gyro_bias`` (n_imu, 3).
    """

    acc: np.ndarray
    gyro: np.ndarray
    ww: np.ndarray
    u: np.ndarray
    acc_bias: np.ndarray
    gyro_bias: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, n: int, layout: ImuLayout,
             settings: CornerSettings) -> _CornerNoise:
        """Draw the noise of ``n`` samples (in this order: acc, gyro, wheel, input)."""
        n_imu = layout.n
        noise_acc = rng.standard_normal((n, n_imu, 3)) * settings.acc_noise
        noise_gyro = rng.standard_normal((n, n_imu, 3)) * settings.gyro_noise
        noise_ww = rng.standard_normal((n, 3)) * settings.wheel_noise
        noise_u = rng.standard_normal((n, 3)) * settings.input_noise
        acc_bias_s = np.einsum("nji,j->ni", layout.rotations, np.asarray(settings.acc_bias))
        gyro_bias_s = np.einsum("nji,j->ni", layout.rotations, np.asarray(settings.gyro_bias))
        return cls(noise_acc, noise_gyro, noise_ww, noise_u, acc_bias_s, gyro_bias_s)


@dataclass(frozen=True)
class _CornerTrace:
    """What the corner loop logged and went through, sample by sample.

    ``log``: ``u``, ``omega_h``, ``omega_w`` (n, 3) as measured (``u`` saturated);
    ``tilt`` (n, 2) estimated pitch and roll [rad]; ``true_x`` (n, 10) the true state;
    ``imu_acc``, ``imu_gyro`` (n, n_imu, 3) or None; the largest tilt [deg] and the
    number of saturated samples.
    """

    log: dict[str, np.ndarray]
    tilt: np.ndarray
    true_x: np.ndarray
    imu_acc: np.ndarray | None
    imu_gyro: np.ndarray | None
    max_tilt: float
    n_sat: int


def _run_loop(params: CornerParams, ctrl: CornerLQR, est: TiltEstimator, layout: ImuLayout,
              settings: CornerSettings, r_all: np.ndarray, noise: _CornerNoise,
              x: np.ndarray, fs: float, xi0: np.ndarray) -> _CornerTrace:
    """Run the sampled corner LQR on the nonlinear plant from state ``x`` and integrator
    state ``xi0``; raise on a fall."""
    n = r_all.shape[0]
    T = 1.0 / fs
    filt = ComplementaryFilter(T, settings.tau_c, params.g0)
    n_imu = layout.n
    up = params.c / np.linalg.norm(params.c)  # centre-of-mass direction: "up" at rest
    cos_fall = math.cos(math.radians(settings.fall_angle_deg))
    noise_acc, noise_gyro, noise_ww, noise_u = noise.acc, noise.gyro, noise.ww, noise.u
    acc_bias_s, gyro_bias_s = noise.acc_bias, noise.gyro_bias

    log = {k: np.empty((n, 3)) for k in ("u", "omega_h", "omega_w")}
    log_tilt = np.empty((n, 2))
    true_x = np.empty((n, 10))
    imu_acc = np.empty((n, n_imu, 3)) if settings.log_imu else None
    imu_gyro = np.empty((n, n_imu, 3)) if settings.log_imu else None
    u_applied = np.zeros(3)
    xi = np.array(xi0, dtype=float)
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
    return _CornerTrace(log, log_tilt, true_x, imu_acc, imu_gyro, max_tilt, n_sat)


def _split_segments(
    trace: _CornerTrace, sched: _Schedule, with_reference: bool, fs: float,
) -> tuple[list[dict], list[dict], list[dict] | None, list[dict]]:
    """Cut the logged samples into segments: signals, truth, raw IMU (or None), info."""
    log, log_tilt, true_x, r_all = trace.log, trace.tilt, trace.true_x, sched.r_all
    T = 1.0 / fs
    n = r_all.shape[0]
    eul = quat_to_euler(true_x[:, :4])
    realizations, truth, imu, info = [], [], [] if trace.imu_acc is not None else None, []
    start = sched.n_lead
    t_all = np.arange(n) * T
    for (ri, ei), L in zip(sched.seg_id, sched.seg_len, strict=True):
        sl = slice(start, start + L)
        sig: dict[str, np.ndarray] = {"t": t_all[sl].copy()}
        if with_reference:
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
            imu.append({"acc": trace.imu_acc[sl].copy(), "gyro": trace.imu_gyro[sl].copy()})
        info.append({"realization": ri, "experiment": ei, "start_sample": start,
                     "start_time": start * T})
        start += L
    return realizations, truth, imu, info
