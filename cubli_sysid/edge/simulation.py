"""Closed-loop simulation of the Cubli balancing on an edge (arrays in, arrays out)."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.edge.control import lqr_edge
from cubli_sysid.edge.integrator import (  # noqa: F401 (integrate_...: public here too)
    _RK4,
    DEFAULT_FRICTION_EPS,
    _Plant,
    _rk4_substeps,
    integrate_piecewise_constant,
)
from cubli_sysid.edge.model import closed_loop_spectral_radius, split_delay
from cubli_sysid.edge.params import NOMINAL, EdgeParams
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.experiment import SIGNAL_UNITS, Experiment

#: Default wheel Coulomb friction torque [N m] (24 mA of motor current; with the default
#: noise the nonlinear variance of G2 shows about 5 dB above the noise at low lines, as in
#: paper Fig. 8; see docs/simulator.md).
DEFAULT_COULOMB = 6.0e-4


#: Default std of the process noise on the applied current [A].
DEFAULT_INPUT_NOISE = 0.02


#: Default std of the gyro (housing rate) noise [rad/s].
DEFAULT_GYRO_NOISE = 1.0e-3


#: Default std of the tilt estimate noise [rad].
DEFAULT_TILT_NOISE = 2.0e-4


#: Default std of the wheel speed estimate noise [rad/s].
DEFAULT_WHEEL_NOISE = 0.05


#: Default absolute start time of a simulated log [ns since the Unix epoch]
#: (2026-01-01T00:00:00Z; fixed, so that the same seed gives the same bytes).
DEFAULT_START_TIME_NS = 1_767_225_600 * 10**9


#: Signals of a simulated log, in the order they are stored.
SIGNALS: tuple[str, ...] = ("r", "u", "theta_h", "omega_h", "omega_w")


#: Topics of the ROS 2 log, in the order of :attr:`SimResult.receive_delay_ns`'s last axis.
TOPICS: tuple[str, ...] = ("/cubli/imu", "/cubli/wheel", "/cubli/tilt", "/cubli/excitation")


@dataclass(frozen=True)
class SimSettings:
    """Options of :func:`simulate_edge` (SI units).

    Attributes
    ----------
    coulomb : float or None
        Wheel Coulomb friction torque [N m] of the simulated plant; ``None`` takes
        ``params.C_c``.
    friction_eps : float
        Wheel speed [rad/s] over which ``sign(omega_w)`` is smoothed to
        ``tanh(omega_w / friction_eps)``.
    input_noise : float
        Std of the white process noise added to the applied motor current [A]
        (the logged ``u`` is the command, without it).
    gyro_noise : float
        Std of the white noise of the logged housing rate ``omega_h`` [rad/s].
    tilt_noise : float
        Std of the white noise of the logged tilt ``theta_h`` [rad].
    wheel_noise : float
        Std of the white noise of the logged wheel rate ``omega_w`` [rad/s].
    quantization : float
        Resolution of the wheel speed estimate [rad/s] (0: none); applied after the
        noise, before the controller sees it.
    delay : float or None
        Input (transport) delay of the plant [s], any value >= 0; ``None`` takes
        ``params.tau``.
    initial_tilt : float
        Std of the random initial tilt [rad] (rates start at zero).
    fall_limit : float
        ``|theta_h|`` beyond which the Cubli has fallen [rad] (default pi/4: a face of
        the cube touches the ground).
    substeps : int
        Runge-Kutta sub-steps per sample (at least; raised automatically when the
        smoothed Coulomb friction makes the equations stiff).
    idle_before, idle_after : float
        Idle balancing (``r = 0``) logged before and after each realization [s].
    start_time_ns : int
        Absolute time of the first logged sample [ns since the Unix epoch].
    receive_delay, receive_jitter : float
        Log time of a message = sample instant + ``receive_delay`` + uniform random
        ``[0, receive_jitter)`` [s]; the sum must stay below one sample period.
    """

    coulomb: float | None = DEFAULT_COULOMB
    friction_eps: float = DEFAULT_FRICTION_EPS
    input_noise: float = DEFAULT_INPUT_NOISE
    gyro_noise: float = DEFAULT_GYRO_NOISE
    tilt_noise: float = DEFAULT_TILT_NOISE
    wheel_noise: float = DEFAULT_WHEEL_NOISE
    quantization: float = 0.0
    delay: float | None = None
    initial_tilt: float = 1.0e-3
    fall_limit: float = math.pi / 4
    substeps: int = 2
    idle_before: float = 1.0
    idle_after: float = 1.0
    start_time_ns: int = DEFAULT_START_TIME_NS
    receive_delay: float = 1.0e-3
    receive_jitter: float = 1.0e-3

    def __post_init__(self) -> None:
        nonneg = ("friction_eps", "input_noise", "gyro_noise", "tilt_noise", "wheel_noise",
                  "quantization", "initial_tilt", "idle_before", "idle_after",
                  "receive_delay", "receive_jitter")
        optional = ("coulomb", "delay")  # None: take the plant parameters' value
        for name in nonneg + ("fall_limit",) + optional:
            v = getattr(self, name)
            if v is None and name in optional:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise CubliError(f"simulation setting {name} must be a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v) or v < 0:
                raise CubliError(f"simulation setting {name} must be finite and >= 0, got {v}")
            object.__setattr__(self, name, v)
        if self.friction_eps <= 0:
            raise CubliError(f"simulation setting friction_eps must be > 0 rad/s, got "
                             f"{self.friction_eps}")
        if self.fall_limit <= 0:
            raise CubliError(f"simulation setting fall_limit must be > 0 rad, got "
                             f"{self.fall_limit}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, (int, np.integer)) \
                or self.substeps < 1:
            raise CubliError(f"simulation setting substeps must be an integer >= 1, got "
                             f"{self.substeps!r}")
        object.__setattr__(self, "substeps", int(self.substeps))
        if isinstance(self.start_time_ns, bool) or not isinstance(
                self.start_time_ns, (int, np.integer)) or self.start_time_ns < 0:
            raise CubliError("simulation setting start_time_ns must be an integer >= 0")
        object.__setattr__(self, "start_time_ns", int(self.start_time_ns))

    def without_noise(self) -> SimSettings:
        """A copy with every random element (noises, initial tilt, log jitter) set to zero."""
        return dataclasses.replace(self, input_noise=0.0, gyro_noise=0.0, tilt_noise=0.0,
                                   wheel_noise=0.0, initial_tilt=0.0, receive_jitter=0.0)

    def as_dict(self) -> dict:
        """Settings as a plain dict (for metadata)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SimResult:
    """A simulated edge experiment, with everything a logger would record.

    Attributes
    ----------
    experiment : Experiment
        The experiment of the HDF5 layout: realization ``i`` holds the samples of
        ``blocks[i]`` from its first transient sample (``lead``) for
        ``design.samples_per_realization`` samples.
    blocks : tuple of dict
        Full log of each realization's block: idle lead-in, realization, idle tail;
        ``blocks[i][signal]`` 1-D arrays (signals :data:`SIGNALS`) of equal length.
    lead, tail : int
        Idle samples before the first transient sample / after the last period.
    block_offsets : ndarray of int, shape (R,)
        Index of each block's first sample counted from the first sample of the log
        (blocks are back to back).
    start_time_ns : int
        Absolute time of the log's first sample [ns since the Unix epoch].
    receive_delay_ns : ndarray of int64, shape (R, n_block, len(TOPICS))
        Log time minus sample instant of each message [ns].
    states : ndarray, shape (R, n_block, 3)
        True plant state at each sample instant (before measurement noise).
    applied : ndarray, shape (R, n_block)
        Applied motor current ``u_k + n_i[k]`` [A] (it acts ``tau`` later).
    plant : EdgeParams
        The true plant (with the friction and delay actually simulated).
    controller : EdgeParams
        Parameters the LQR was designed from.
    K : ndarray, shape (3,)
        Feedback gain (``u = r - K y``).
    substeps : int
        Runge-Kutta sub-steps per sample actually used.
    seed : int
    settings : SimSettings
    """

    experiment: Experiment
    blocks: tuple
    lead: int
    tail: int
    block_offsets: np.ndarray
    start_time_ns: int
    receive_delay_ns: np.ndarray
    states: np.ndarray
    applied: np.ndarray
    plant: EdgeParams
    controller: EdgeParams
    K: np.ndarray
    substeps: int
    seed: int
    settings: SimSettings = field(default_factory=SimSettings)

    @property
    def fs(self) -> float:
        """Sample rate [Hz]."""
        return self.experiment.fs

    @property
    def n_block(self) -> int:
        """Samples in one realization's block (idle lead-in, realization, idle tail)."""
        return int(self.states.shape[1])

    def stamps_ns(self, realization: int) -> np.ndarray:
        """Absolute sample instants of one block [ns since the Unix epoch], int64."""
        n = self.block_offsets[realization] + np.arange(self.n_block, dtype=np.int64)
        return _stamps_ns(self.start_time_ns, n, self.fs)

    @property
    def realization_start_ns(self) -> np.ndarray:
        """Absolute time of each realization's first transient sample [ns]."""
        return np.array([self.stamps_ns(i)[self.lead] for i in range(len(self.blocks))],
                        dtype=np.int64)

    def summary(self) -> dict:
        """Numbers the command prints: duration, peaks, saturation count."""
        u = np.concatenate([b["u"] for b in self.blocks])
        i_max = self.plant.i_max
        real = slice(self.lead, self.lead + self.experiment.design.samples_per_realization)
        return {
            "realizations": len(self.blocks),
            "samples_per_realization": self.experiment.design.samples_per_realization,
            "duration_s": len(self.blocks) * self.n_block / self.fs,
            "excitation_duration_s": self.experiment.design.duration,
            "max_abs_theta_h": float(np.max(np.abs(self.states[:, :, 0]))),
            "max_abs_theta_h_excited": float(np.max(np.abs(self.states[:, real, 0]))),
            "max_abs_u": float(np.max(np.abs(u))),
            "saturated_samples": int(np.sum(np.abs(u) >= i_max * (1 - 1e-12))),
            "max_abs_omega_w": float(np.max(np.abs(self.states[:, :, 2]))),
            "substeps": self.substeps,
        }


def _stamps_ns(start_ns: int, n: np.ndarray, fs: float) -> np.ndarray:
    """Absolute instants [ns] of samples ``n`` (int array) of a log starting at ``start_ns``."""
    return start_ns + np.round(np.asarray(n, dtype=np.int64) * (1e9 / fs)).astype(np.int64)


# --------------------------------------------------------------------------- simulator


#: Largest input delay the simulator takes [samples] (any stabilised loop has far less).
MAX_DELAY_SAMPLES = 100


def coulomb_equivalent_damping(omega_w: np.ndarray, C_c: float, eps: float) -> float:
    """Viscous damping equivalent to the wheel's Coulomb friction: its Bussgang gain.

    For a (near-)Gaussian wheel speed, the best linear approximation of the friction
    torque ``C_c tanh(omega_w / eps)`` is the gain ``E[T_c omega_w] / E[omega_w^2]``
    (Bussgang's theorem). A linear-model fit then sees ``C_w + C_eq`` as the wheel's
    viscous friction; the simulator records it as the linear model's "truth".

    Parameters
    ----------
    omega_w : ndarray
        True wheel speeds over the steady-state periods [rad/s].
    C_c : float
        Coulomb friction torque [N m].
    eps : float
        Smoothing speed of the friction [rad/s].

    Returns
    -------
    float
        ``C_eq`` [N m s/rad] (0 without friction).
    """
    w = np.asarray(omega_w, dtype=float).ravel()
    if C_c == 0.0 or w.size == 0 or not np.any(w):
        return 0.0
    return float(np.mean(C_c * np.tanh(w / eps) * w) / np.mean(w * w))


def plant_params(params: EdgeParams, settings: SimSettings) -> EdgeParams:
    """The true plant of a simulation: ``params`` with the settings' friction and delay."""
    changes = {}
    if settings.coulomb is not None:
        changes["C_c"] = settings.coulomb
    if settings.delay is not None:
        changes["tau"] = settings.delay
    return params.replace(**changes) if changes else params


def simulate_edge(
    design: Design,
    params: EdgeParams = NOMINAL,
    controller_params: EdgeParams | None = None,
    settings: SimSettings | None = None,
    seed: int = 0,
    engine: str = "numpy",
) -> SimResult:
    """Simulate the closed-loop edge experiment of a multisine design.

    Parameters
    ----------
    design : Design
        The excitation (its ``fs`` is the controller and logging rate).
    params : EdgeParams
        True plant parameters (default nominal). Its friction ``C_c`` and delay ``tau``
        are replaced by ``settings.coulomb`` / ``settings.delay`` unless those are None.
    controller_params : EdgeParams, optional
        Parameters the LQR gain is designed from (default nominal).
    settings : SimSettings, optional
        Noise, friction, integration and logging options (default :class:`SimSettings`).
    seed : int
        Seed of every random choice; the same seed gives the same data.
    engine : {"numpy", "numba"}
        ``"numpy"`` (default): the reference loop, vectorised over realizations.
        ``"numba"``: the same loop compiled (:mod:`cubli_sysid.edge.fastsim`, 10 to 30 x
        faster); equal to the reference to rounding (1e-9, not bit for bit), recorded
        as ``metadata["engine"]``.

    Returns
    -------
    SimResult

    Raises
    ------
    CubliError
        The Cubli falls (``|theta_h| > settings.fall_limit``): the message names the
        realization and the time.
    """
    return _simulate([design], [seed], params, controller_params, settings, engine)[0]


#: Loop engines of :func:`simulate_edge` and :func:`simulate_edge_batch`.
ENGINES: tuple[str, ...] = ("numpy", "numba")


def simulate_edge_batch(
    designs: Design | Sequence[Design],
    seeds: Sequence[int],
    params: EdgeParams = NOMINAL,
    controller_params: EdgeParams | None = None,
    settings: SimSettings | None = None,
    engine: str = "numba",
) -> list[SimResult]:
    """Simulate many independent edge experiments at once (for Monte Carlo studies).

    Experiment ``e`` is ``simulate_edge(designs[e], params, controller_params, settings,
    seeds[e], engine)``: the same noise draws, the same result (bit for bit with the
    ``"numba"`` engine, whose realizations are independent columns; to rounding with
    ``"numpy"``). All realizations of all experiments run in one loop over the samples.

    Parameters
    ----------
    designs : Design or sequence of Design
        One design for every experiment, or one per seed (e.g. new random phases per
        experiment). All must share ``fs`` and the realization length.
    seeds : sequence of int
        Seed of each experiment.
    params, controller_params, settings
        As :func:`simulate_edge`, common to all experiments.
    engine : {"numba", "numpy"}
        Default the compiled loop (its columns run on all cores).

    Returns
    -------
    list of SimResult
        In the order of ``seeds``.

    Raises
    ------
    CubliError
        Bad arguments, or an experiment falls (the message names the experiment, its
        seed, the realization and the time).
    """
    seeds = list(seeds)
    if not seeds:
        raise CubliError("simulate_edge_batch: no seeds given")
    designs = [designs] * len(seeds) if isinstance(designs, Design) else list(designs)
    if len(designs) != len(seeds):
        raise CubliError(f"simulate_edge_batch: {len(designs)} designs for {len(seeds)} seeds")
    return _simulate(designs, seeds, params, controller_params, settings, engine)


def _simulate(designs: list[Design], seeds: list[int], params: EdgeParams,
              controller_params: EdgeParams | None, settings: SimSettings | None,
              engine: str) -> list[SimResult]:
    """Experiments ``(designs[e], seeds[e])`` with a common plant, in one loop."""
    settings = SimSettings() if settings is None else settings
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise CubliError(f"seed must be an integer >= 0, got {seed!r}")
    seeds = [int(s) for s in seeds]
    if engine not in ENGINES:
        raise CubliError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    d0 = designs[0]
    if any(d.fs != d0.fs or d.samples_per_realization != d0.samples_per_realization
           for d in designs):
        raise CubliError("simulate_edge_batch: all designs must share fs and the "
                         "realization length (samples_per_realization)")
    controller_params = NOMINAL if controller_params is None else controller_params
    plant_p = plant_params(params, settings)
    fs = d0.fs
    K = _stabilising_gain(plant_p, controller_params, settings, fs)
    lead = int(round(settings.idle_before * fs))
    tail = int(round(settings.idle_after * fs))
    n = lead + d0.samples_per_realization + tail
    refs = [_block_reference(d, lead, n) for d in designs]
    noises = [_SimNoise.draw(settings, s, n, d.realizations)
              for d, s in zip(designs, seeds, strict=True)]
    first = np.cumsum([0] + [d.realizations for d in designs])
    if len(designs) == 1:
        name = "realization {}".format
    else:
        def name(r: int) -> str:
            e = int(np.searchsorted(first, r, side="right")) - 1
            return f"experiment {e} (seed {seeds[e]}), realization {r - int(first[e])}"

    if engine == "numpy":
        ref, noise = (refs[0], noises[0]) if len(refs) == 1 else \
            (np.hstack(refs), _SimNoise.stack(noises))
        loop = _run_loop(plant_p, K, settings, fs, ref, noise, lead, name)
    else:
        loop = _run_loop_compiled(plant_p, K, settings, fs, refs, noises, lead, name)
    return [_sim_result(d, loop.columns(first[e], first[e + 1]), refs[e], noises[e], plant_p,
                        controller_params, K, settings, seeds[e], lead, tail, engine)
            for e, d in enumerate(designs)]


def _block_reference(design: Design, lead: int, n: int) -> np.ndarray:
    """Reference of each block (n, R) [A]: the realization after ``lead`` idle samples."""
    ref = np.zeros((n, design.realizations))
    ref[lead:lead + design.samples_per_realization] = np.tile(
        design.r(), (1, design.periods + design.transient_periods)).T
    return ref


def _sim_result(design: Design, loop: _LoopTrace, ref: np.ndarray, noise: _SimNoise,
                plant_p: EdgeParams, controller_params: EdgeParams, K: np.ndarray,
                settings: SimSettings, seed: int, lead: int, tail: int,
                engine: str) -> SimResult:
    """The :class:`SimResult` of one experiment from its part of the loop trace."""
    fs = design.fs
    R = design.realizations
    n = ref.shape[0]
    n_real = design.samples_per_realization
    blocks = []
    for i in range(R):
        blocks.append({
            "r": ref[:, i].copy(),
            "u": loop.ucmd[:, i].copy(),
            "theta_h": loop.meas[:, 0, i].copy(),
            "omega_h": loop.meas[:, 1, i].copy(),
            "omega_w": loop.meas[:, 2, i].copy(),
        })
    reals = [{s: b[s][lead:lead + n_real].copy() for s in SIGNALS} for b in blocks]
    block_offsets = np.arange(R, dtype=np.int64) * n
    metadata = _edge_metadata(design, loop, plant_p, controller_params, K, settings, seed,
                              lead, tail, block_offsets)
    if engine != "numpy":  # the reference engine's metadata stay as they always were
        metadata["engine"] = engine
    exp = Experiment(design=design, realizations=reals, fs=fs, units=dict(SIGNAL_UNITS),
                     metadata=metadata)
    return SimResult(
        experiment=exp,
        blocks=tuple(blocks),
        lead=lead,
        tail=tail,
        block_offsets=block_offsets,
        start_time_ns=settings.start_time_ns,
        receive_delay_ns=noise.delay_ns.astype(np.int64),
        states=np.ascontiguousarray(loop.states.transpose(2, 0, 1)),
        applied=np.ascontiguousarray(loop.applied.T),
        plant=plant_p,
        controller=controller_params,
        K=K.copy(),
        substeps=len(loop.sched),
        seed=seed,
        settings=settings,
    )


@functools.lru_cache(maxsize=32)
def _lqr_gain(controller_params: EdgeParams, fs: float) -> tuple[float, ...]:
    """``lqr_edge(controller_params, fs).K``, kept for repeated simulations (it costs ~10 ms
    for its loop margins, more than a compiled simulation of the default design)."""
    return tuple(float(k) for k in lqr_edge(controller_params, fs).K)


def _stabilising_gain(plant_p: EdgeParams, controller_params: EdgeParams,
                      settings: SimSettings, fs: float) -> np.ndarray:
    """The LQR gain of ``controller_params``, refused unless it stabilises ``plant_p``."""
    T = 1.0 / fs
    if settings.receive_delay + settings.receive_jitter >= T:
        raise CubliError(
            f"receive delay + jitter ({settings.receive_delay + settings.receive_jitter} s) "
            f"must be below one sample period ({T} s)"
        )
    K = np.array(_lqr_gain(controller_params, fs))
    if plant_p.tau * fs > MAX_DELAY_SAMPLES:
        raise CubliError(
            f"input delay tau = {plant_p.tau:g} s is {plant_p.tau * fs:.0f} samples at "
            f"{fs:g} Hz; the simulator takes at most {MAX_DELAY_SAMPLES} samples")
    rho = closed_loop_spectral_radius(plant_p, K, fs)
    if rho >= 1.0:
        raise CubliError(
            f"the LQR designed from the controller parameters does not stabilise this plant "
            f"(closed-loop spectral radius {rho:.4f} >= 1 with input delay tau = "
            f"{plant_p.tau:g} s): the real Cubli would oscillate or fall; reduce the delay "
            "or the plant/controller mismatch"
        )
    return K


@dataclass(frozen=True)
class _SimNoise:
    """Every random draw of one simulation, from four independent streams of the seed.

    ``tilt0`` (R,) initial tilts [rad]; ``w_proc`` (n, R) input noise [A]; ``v_meas``
    (n, 3, R) measurement noise; ``delay_ns`` (R, n, len(TOPICS)) receive delays [ns].
    """

    tilt0: np.ndarray
    w_proc: np.ndarray
    v_meas: np.ndarray
    delay_ns: np.ndarray

    @classmethod
    def draw(cls, settings: SimSettings, seed: int, n: int, R: int) -> _SimNoise:
        """Draw the noises of ``R`` blocks of ``n`` samples."""
        # random streams: initial state, process noise, measurement noise, log jitter
        ss = np.random.SeedSequence(seed)
        g_init, g_proc, g_meas, g_log = (np.random.default_rng(s) for s in ss.spawn(4))
        w_proc = settings.input_noise * g_proc.standard_normal((n, R))
        sig = np.array([settings.tilt_noise, settings.gyro_noise, settings.wheel_noise])
        v_meas = sig[None, :, None] * g_meas.standard_normal((n, 3, R))
        jitter = g_log.random((R, n, len(TOPICS)))
        delay_ns = np.round((settings.receive_delay + settings.receive_jitter * jitter) * 1e9)
        tilt0 = settings.initial_tilt * g_init.standard_normal(R)
        return cls(tilt0, w_proc, v_meas, delay_ns)

    @classmethod
    def stack(cls, noises: Sequence[_SimNoise]) -> _SimNoise:
        """The loop's draws of several experiments side by side (realizations as columns;
        without the receive delays)."""
        return cls(np.concatenate([x.tilt0 for x in noises]),
                   np.concatenate([x.w_proc for x in noises], axis=1),
                   np.concatenate([x.v_meas for x in noises], axis=2),
                   np.zeros((0, 0, len(TOPICS))))  # the loop does not use them


@dataclass(frozen=True)
class _LoopTrace:
    """What the closed loop of :func:`_run_loop` went through, sample by sample.

    ``states`` and ``meas`` (n, 3, R): true and measured states; ``ucmd`` (n, R): the
    saturated command [A]; ``app`` (n + d + 1, R): ``app[j + d + 1]`` is the current
    applied from sample ``j`` on (``d`` whole samples of delay); ``sched``: the RK4
    sub-steps of a sample.
    """

    states: np.ndarray
    meas: np.ndarray
    ucmd: np.ndarray
    app: np.ndarray
    d: int
    sched: list[tuple[float, int]]

    @property
    def applied(self) -> np.ndarray:
        """Applied current of each sample (n, R) [A] (it acts ``tau`` later)."""
        return self.app[self.d + 1:]

    def columns(self, start: int, stop: int) -> _LoopTrace:
        """The trace of realizations ``start:stop`` (one experiment of a batch)."""
        return _LoopTrace(self.states[:, :, start:stop], self.meas[:, :, start:stop],
                          self.ucmd[:, start:stop], self.app[:, start:stop], self.d,
                          self.sched)


def _run_loop(plant_p: EdgeParams, K: np.ndarray, settings: SimSettings, fs: float,
              ref: np.ndarray, noise: _SimNoise, lead: int,
              name: Callable[[int], str] = "realization {}".format) -> _LoopTrace:
    """Run the sampled LQR loop on the nonlinear plant for the references ``ref`` (n, R).

    The numpy reference engine; ``name(r)`` words realization ``r`` in a fall's message.
    """
    n, R = ref.shape
    T = 1.0 / fs
    plant = _Plant.from_params(plant_p, settings.friction_eps)
    d, tau_f = split_delay(plant_p.tau, T)
    sched = _rk4_substeps(plant, T, tau_f, settings.substeps)
    early = any(which == 0 for _, which in sched)
    rk = _RK4(plant, R)
    rk.X[0] = noise.tilt0
    X, Bcol, step = rk.X, rk.B, rk.step
    w_proc, v_meas = noise.w_proc, noise.v_meas
    i_max = plant_p.i_max
    q = settings.quantization
    limit = settings.fall_limit

    states = np.empty((n, 3, R))
    meas = np.empty((n, 3, R))
    ucmd = np.empty((n, R))
    app = np.zeros((n + d + 1, R))  # app[j + d + 1] = applied current of sample j
    Bi = [np.zeros((3, R)), np.zeros((3, R))]
    check_every = 50
    for k in range(n):
        states[k] = X
        Y = meas[k]
        np.add(X, v_meas[k], out=Y)
        if q > 0.0:
            Y[2] = np.round(Y[2] / q) * q
        u = ucmd[k]
        np.subtract(ref[k], K @ Y, out=u)
        np.maximum(u, -i_max, out=u)
        np.minimum(u, i_max, out=u)
        np.add(u, w_proc[k], out=app[k + d + 1])
        np.multiply(Bcol, app[k + 1], out=Bi[1])
        if early:
            np.multiply(Bcol, app[k], out=Bi[0])
        for h, which in sched:
            step(Bi[which], h)
        if (k + 1) % check_every == 0 or k == n - 1:
            lo = max(0, k + 1 - check_every)
            _check_fall(states[lo:k + 1, 0], X, lo, lead, fs, limit, name)
    return _LoopTrace(states, meas, ucmd, app, d, sched)


def _run_loop_compiled(plant_p: EdgeParams, K: np.ndarray, settings: SimSettings, fs: float,
                       refs: list[np.ndarray], noises: list[_SimNoise], lead: int,
                       name: Callable[[int], str] = "realization {}".format) -> _LoopTrace:
    """:func:`_run_loop` by the compiled engine (:mod:`cubli_sysid.edge.fastsim`) for the
    realizations of all ``refs`` (each (n, R_e)) and ``noises`` side by side.

    The same schedule, inputs and noise; a fall raises the same error (the first sample
    beyond the limit, the lowest realization at that sample).
    """
    from cubli_sysid.edge import fastsim  # imports numba: only when asked for

    T = 1.0 / fs
    plant = _Plant.from_params(plant_p, settings.friction_eps)
    d, tau_f = split_delay(plant_p.tau, T)
    sched = _rk4_substeps(plant, T, tau_f, settings.substeps)
    states, meas, ucmd, app, first_bad, bad_value = fastsim.run_columns(
        _RK4.stacked_matrix(plant), plant.B, K, np.concatenate([r.T for r in refs]),
        np.concatenate([x.tilt0 for x in noises]),
        np.concatenate([x.w_proc.T for x in noises]),
        np.concatenate([x.v_meas.transpose(2, 0, 1) for x in noises]),
        plant_p.i_max, settings.quantization, settings.fall_limit, plant.inv_eps,
        plant.friction, sched, d)
    fell = first_bad >= 0
    if fell.any():
        k = int(first_bad[fell].min())
        r = int(np.flatnonzero(first_bad == k)[0])
        raise _fall_error(k, name(r), float(bad_value[r]), lead, fs, settings.fall_limit)
    return _LoopTrace(states.transpose(1, 2, 0), meas.transpose(1, 2, 0), ucmd.T, app.T, d,
                      sched)


def _edge_metadata(design: Design, loop: _LoopTrace, plant_p: EdgeParams,
                   controller_params: EdgeParams, K: np.ndarray, settings: SimSettings,
                   seed: int, lead: int, tail: int, block_offsets: np.ndarray) -> dict:
    """The experiment metadata of a simulation (truth, settings, integrator, timing)."""
    from cubli_sysid import __version__

    n_real = design.samples_per_realization
    real_start_ns = _stamps_ns(settings.start_time_ns, block_offsets + lead, design.fs).tolist()
    steady = slice(lead + design.transient_periods * design.samples_per_period, lead + n_real)
    c_eq = coulomb_equivalent_damping(loop.states[steady, 2, :], plant_p.C_c,
                                      settings.friction_eps)
    return {
        "coulomb_equivalent_damping": c_eq,
        "true_params_linear": plant_p.replace(C_w=plant_p.C_w + c_eq, C_c=0.0).as_dict(),
        "source": "cubli-sysid simulate",
        "tool_version": __version__,
        "seed": seed,
        "settings": settings.as_dict(),
        "true_params": plant_p.as_dict(),
        "controller_params": controller_params.as_dict(),
        "K": K.tolist(),
        "integrator": (f"classical RK4, {len(loop.sched)} sub-steps per sample, input held "
                       "(zero-order hold) and delayed by tau"),
        "idle_before_samples": lead,
        "idle_after_samples": tail,
        "realization_start_ns": real_start_ns,
    }


def _check_fall(theta: np.ndarray, X_next: np.ndarray, first: int, lead: int, fs: float,
                limit: float, name: Callable[[int], str] = "realization {}".format) -> None:
    """Raise if ``|theta|`` (samples ``first...``, shape (m, R)) exceeds the fall limit."""
    bad = ~(np.abs(theta) <= limit)  # catches NaN too
    if not bad.any() and np.all(np.isfinite(X_next)) and np.all(np.abs(X_next[0]) <= limit):
        return
    if bad.any():
        k_rel, r = np.unravel_index(np.argmax(bad.reshape(-1)), bad.shape)
        k = first + int(k_rel)
        value = float(theta[k_rel, r])
    else:
        k = first + theta.shape[0]
        r = int(np.argmax(~(np.abs(X_next[0]) <= limit)))
        value = float(X_next[0, r])
    raise _fall_error(k, name(int(r)), value, lead, fs, limit)


def _fall_error(k: int, who: str, value: float, lead: int, fs: float,
                limit: float) -> CubliError:
    """The error of a fall of realization ``who`` at block sample ``k`` (tilt ``value``)."""
    t = (k - lead) / fs
    where = (f"{t:.2f} s after the start of its excitation" if t >= 0
             else f"{-t:.2f} s before the start of its excitation (idle lead-in)")
    return CubliError(
        f"{who}: the Cubli fell, |theta_h| = {abs(value):.3g} rad exceeds "
        f"the limit {limit:.3g} rad at {where} (sample {k - lead}); "
        + ("lower the excitation or check the plant and controller parameters" if t >= 0 else
           "it fell before any excitation: check the plant and controller parameters, the "
           "current limit and the initial tilt")
    )
