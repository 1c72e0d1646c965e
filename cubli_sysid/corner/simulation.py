"""Closed-loop simulation of the 3D Cubli balancing on its corner."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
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
    controller: CornerLQR | None = None,
    engine: str = "numpy",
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
    controller : CornerLQR, optional
        A ready controller (e.g. read from a controller file) instead of the default LQR
        designed on ``controller_params`` (pass its design parameters there, for the
        metadata); its rate must be the run's, and ``settings.integrator`` and
        ``settings.setpoint_deg`` are then the controller's own.
    engine : {"numpy", "numba"}
        ``"numpy"`` (default): the reference loop. ``"numba"``: the same loop compiled
        (:mod:`cubli_sysid.corner.fastsim`), the same RK4 steps and noise draws, equal to
        the reference to rounding (1e-9, not bit for bit); recorded as
        ``metadata["engine"]``.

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
    return _simulate(params, [design], settings, [seed], controller_params, layout,
                     controller, engine, None)[0]


#: Loop engines of :func:`simulate_corner` and :func:`simulate_corner_batch`.
ENGINES: tuple[str, ...] = ("numpy", "numba")


def simulate_corner_batch(
    designs: CornerDesign | OrthogonalDesign | Design | None | Sequence,
    seeds: Sequence[int],
    params: CornerParams = NOMINAL3D,
    settings: CornerSettings = CornerSettings(),
    controller_params: CornerParams | None = None,
    layout: ImuLayout | None = None,
    controller: CornerLQR | None = None,
    engine: str = "numba",
    threads: int | None = None,
) -> list[CornerResult]:
    """Simulate many independent corner experiments (for Monte Carlo studies).

    Experiment ``e`` is ``simulate_corner(params, designs[e], settings, seeds[e],
    controller_params, layout, controller, engine)``: the same noise draws and the same
    result (bit for bit with either engine). The controller is designed once; with
    ``"numba"`` the experiments run side by side in ``threads`` threads.

    Parameters
    ----------
    designs : design, None, or sequence of them
        One design (or None: unexcited) for every experiment, or one per seed (e.g. new
        random phases per experiment). All designs must share ``fs``.
    seeds : sequence of int
        Seed of each experiment.
    params, settings, controller_params, layout, controller
        As :func:`simulate_corner`, common to all experiments.
    engine : {"numba", "numpy"}
        Default the compiled loop.
    threads : int, optional
        Threads of the compiled engine (default: the CPUs this process may use).

    Returns
    -------
    list of CornerResult
        In the order of ``seeds``.

    Raises
    ------
    CubliError
        Bad arguments, a controller that does not stabilise the plant, or a fall (the
        message names the experiment and its seed).
    """
    seeds = list(seeds)
    if not seeds:
        raise CubliError("simulate_corner_batch: no seeds given")
    if designs is None or isinstance(designs, (Design, OrthogonalDesign)):
        designs = [designs] * len(seeds)
    designs = list(designs)
    if len(designs) != len(seeds):
        raise CubliError(f"simulate_corner_batch: {len(designs)} designs for "
                         f"{len(seeds)} seeds")
    return _simulate(params, designs, settings, seeds, controller_params, layout,
                     controller, engine, threads, batch=True)


def _as_corner_design(design) -> CornerDesign | None:
    """A design as the :class:`CornerDesign` of a run (None stays None)."""
    if isinstance(design, Design):
        return CornerDesign.from_design(design)
    if isinstance(design, OrthogonalDesign) and not isinstance(design, CornerDesign):
        return CornerDesign.of(design)
    return design


def _simulate(params: CornerParams, designs: list, settings: CornerSettings, seeds: list,
              controller_params: CornerParams | None, layout: ImuLayout | None,
              controller: CornerLQR | None, engine: str, threads: int | None,
              batch: bool = False) -> list[CornerResult]:
    """Experiments ``(designs[e], seeds[e])`` with a common plant and controller."""
    if engine not in ENGINES:
        raise CubliError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    designs = [_as_corner_design(d) for d in designs]
    layout = ImuLayout() if layout is None else layout
    cparams = params if controller_params is None else controller_params
    rates = sorted({d.fs if d is not None else settings.fs for d in designs})
    if len(rates) > 1:
        raise CubliError(f"simulate_corner_batch: all designs must share fs, got {rates} Hz")
    fs = rates[0]
    scheds = [_Schedule.build(d, settings, fs) for d in designs]
    ctrl, balance = _balancing_controller(params, cparams, settings, fs, controller)
    est = TiltEstimator.from_layout(layout)
    phi_eq = corner_equilibrium(params)
    phi_init = phi_eq + np.radians([0.0, *settings.initial_offset_deg])
    x0 = state_from_euler(phi_init, omega_w=settings.initial_omega_w)
    xi0 = np.asarray(balance["integrator_start"])
    rho = balance.pop("plant_loop_radius")
    if engine == "numba":
        traces = _run_loops_compiled(params, ctrl, est, layout, settings,
                                     [s.r_all for s in scheds], seeds, x0, fs, xi0, threads,
                                     batch)
    else:
        traces = []
        for e, (s, seed) in enumerate(zip(scheds, seeds, strict=True)):
            noise = _CornerNoise.draw(np.random.default_rng(seed), s.r_all.shape[0], layout,
                                      settings)
            try:
                traces.append(_run_loop(params, ctrl, est, layout, settings, s.r_all, noise,
                                        x0, fs, xi0))
            except CubliError as exc:
                if not batch:
                    raise
                raise CubliError(f"experiment {e} (seed {seeds[e]}): {exc}") from None
    out = []
    for d, s, seed, trace in zip(designs, scheds, seeds, traces, strict=True):
        realizations, truth, imu, info = _split_segments(trace, s, d is not None, fs)
        md = _corner_metadata(params, cparams, settings, int(seed), ctrl, dict(balance), rho,
                              phi_eq, trace, est, s, fs)
        if engine != "numpy":  # the reference engine's metadata stay as they always were
            md["engine"] = engine
        out.append(CornerResult(fs, d, realizations, truth, imu, info, layout, md))
    return out


def _corner_metadata(params: CornerParams, cparams: CornerParams, settings: CornerSettings,
                     seed: int, ctrl: CornerLQR, balance: dict, rho: float,
                     phi_eq: np.ndarray, trace: _CornerTrace, est: TiltEstimator,
                     sched: _Schedule, fs: float) -> dict:
    """The JSON-friendly metadata of one corner run."""
    return {
        "mode": "corner",
        "seed": seed,
        "settings": dataclasses.asdict(settings),
        "params": params.as_dict(),
        "controller_params": cparams.as_dict(),
        "controller": {"K": ctrl.K.tolist(), "K_i": ctrl.K_i.tolist(), "fs": fs,
                       "integrator": ctrl.integrator,
                       "closed_loop_poles_abs_max": float(np.abs(ctrl.closed_loop_poles).max()),
                       "plant_loop_radius": rho},
        "balance_point": balance,
        "equilibrium_deg": np.degrees(phi_eq).tolist(),
        "controller_equilibrium_deg": np.degrees(ctrl.phi0).tolist(),
        "max_tilt_deg": trace.max_tilt,
        "saturated_fraction": trace.n_sat / sched.r_all.shape[0],
        "tilt_noise_gain": est.noise_gain,
        "samples_lead_in": sched.n_lead,
    }


def _balancing_controller(params: CornerParams, cparams: CornerParams,
                          settings: CornerSettings, fs: float,
                          controller: CornerLQR | None = None) -> tuple[CornerLQR, dict]:
    """The corner LQR of ``cparams``, refused unless it stabilises ``params``, and how it
    regulates the balance point (the ``balance_point`` metadata, JSON-friendly).

    With integrators, their start ``xi0`` is the steady state for the plant at rest at its
    balance point: ``K x_c + K_i xi0 = 0`` with ``x_c`` that point as the controller sees
    it (so the run begins as after a long balancing, not with a jump of current).
    """
    sp = None if settings.setpoint_deg is None else np.radians(settings.setpoint_deg)
    if controller is None:
        ctrl = lqr_corner(cparams, fs, integrator=settings.integrator, setpoint=sp)
    elif abs(controller.fs - fs) > 1e-9 * fs:
        raise CubliError(f"the controller runs at {controller.fs:g} Hz, the run at {fs:g} Hz "
                         "(the design's rate): design the controller at the run's rate")
    else:
        ctrl, sp = controller, None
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
        noise_acc = rng.standard_normal((n, n_imu, 3))
        noise_acc *= settings.acc_noise  # in place: the same values, no second array
        noise_gyro = rng.standard_normal((n, n_imu, 3))
        noise_gyro *= settings.gyro_noise
        noise_ww = rng.standard_normal((n, 3))
        noise_ww *= settings.wheel_noise
        noise_u = rng.standard_normal((n, 3))
        noise_u *= settings.input_noise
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
            raise _fall_error(tilt, k * T)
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


def _fall_error(tilt: float, t: float) -> CubliError:
    """The error of a fall at tilt ``tilt`` [deg], time ``t`` [s]."""
    return CubliError(f"corner simulation: the Cubli fell (tilt {tilt:.1f} deg at "
                      f"t = {t:.2f} s); reduce the excitation amplitude or the initial offset")


def _run_loops_compiled(params: CornerParams, ctrl: CornerLQR, est: TiltEstimator,
                        layout: ImuLayout, settings: CornerSettings, refs: list[np.ndarray],
                        seeds: list, x0: np.ndarray, fs: float, xi0: np.ndarray,
                        threads: int | None, batch: bool) -> list[_CornerTrace]:
    """:func:`_run_loop` of every experiment (references ``refs[e]``, the noise of
    ``seeds[e]``) by the compiled engine (:mod:`cubli_sysid.corner.fastsim`); a fall raises
    the same error (naming the experiment and its seed in a ``batch``).

    Each experiment's noise is drawn in the thread that runs its loop, just before it
    (numpy's generators release the GIL while they fill), and freed after it.
    """
    from cubli_sysid.corner import fastsim  # imports numba: only when asked for

    plant = np.concatenate([params.Theta.ravel(), params.Theta_hat_inv.ravel(), params.Theta_w,
                            params.K_m, params.C_w, params.c])
    const = fastsim.LoopConstants(
        plant, float(params.g0), float(params.i_max), layout.positions, layout.rotations,
        est.X_hat[:, 0], params.c / np.linalg.norm(params.c),
        math.cos(math.radians(settings.fall_angle_deg)), ctrl.K, ctrl.K_i,
        bool(ctrl.integrator), ctrl.phi0[1:], 1.0 / fs, settings.substeps, settings.tau_c)

    def run(e: int) -> fastsim.LoopOutput:
        z = _CornerNoise.draw(np.random.default_rng(seeds[e]), refs[e].shape[0], layout,
                              settings)
        job = fastsim.LoopInput(x0, xi0, refs[e], z.acc, z.gyro, z.ww, z.u, z.acc_bias,
                                z.gyro_bias)
        return fastsim.run_loop(const, job, settings.log_imu)

    outs = fastsim.map_threads(run, range(len(refs)), threads)
    traces = []
    for e, o in enumerate(outs):
        if o.fell_at >= 0:
            err = _fall_error(o.fell_tilt, o.fell_at * (1.0 / fs))
            if batch:
                err = CubliError(f"experiment {e} (seed {seeds[e]}): {err}")
            raise err
        log = {"u": o.u, "omega_h": o.omega_h, "omega_w": o.omega_w}
        traces.append(_CornerTrace(log, o.tilt, o.true_x, o.imu_acc, o.imu_gyro, o.max_tilt,
                                   o.n_sat))
    return traces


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
