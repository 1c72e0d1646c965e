"""The compiled simulator engine (``engine="numba"``) and the batch API.

The reference is the numpy loop of :mod:`cubli_sysid.edge.simulation` (the default engine,
itself checked against ``solve_ivp`` and a plain loop in ``tests/test_simulation.py``).
The compiled loop must give the same runs to 1e-9 -- the same noise draws, schedule,
saturation, quantisation, delay and falls -- and the batch the same experiments as
one-at-a-time runs.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cubli_sysid.edge import fastsim
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.simulation import (
    SIGNALS,
    SimResult,
    SimSettings,
    simulate_edge,
    simulate_edge_batch,
)
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design

#: Metadata computed from the simulated states (equal to rounding between engines).
STATE_METADATA = ("coulomb_equivalent_damping", "true_params_linear")


def make_design(N=100, R=2, P=2, Pt=1, amp=0.02, lines=None, seed=3, fs=50.0) -> Design:
    """A flat random-phase multisine built directly."""
    lines = np.arange(1, N // 2) if lines is None else np.asarray(lines)
    rng = np.random.default_rng(seed)
    return Design(fs=fs, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
                  amplitudes=np.full(lines.size, float(amp)),
                  phases=rng.uniform(0, 2 * np.pi, (R, lines.size)))


def assert_same_run(ref: SimResult, got: SimResult, rtol: float) -> None:
    """Every logged signal, state and applied current of ``got`` within ``rtol`` of each
    signal's largest value in ``ref``; everything not computed from the states equal."""
    assert len(got.blocks) == len(ref.blocks)
    for a, b in zip(ref.blocks, got.blocks, strict=True):
        assert np.array_equal(a["r"], b["r"])
        for s in SIGNALS[1:]:
            assert np.max(np.abs(b[s] - a[s])) <= rtol * np.max(np.abs(a[s])), s
    for name in ("states", "applied"):
        a, b = getattr(ref, name), getattr(got, name)
        assert a.shape == b.shape
        scale = np.max(np.abs(a), axis=tuple(range(a.ndim - 1)) if name == "states" else None)
        assert np.all(np.max(np.abs(b - a), axis=(0, 1) if name == "states" else None)
                      <= rtol * scale), name
    for i, real in enumerate(got.experiment.realizations):
        for s in SIGNALS:
            assert np.array_equal(real[s], got.blocks[i][s][got.lead:got.lead + real[s].size])
    assert np.array_equal(ref.receive_delay_ns, got.receive_delay_ns)
    assert np.array_equal(ref.K, got.K) and ref.substeps == got.substeps
    ma, mb = ref.experiment.metadata, dict(got.experiment.metadata)
    mb.pop("engine", None)
    assert {k: v for k, v in ma.items() if k not in STATE_METADATA} \
        == {k: v for k, v in mb.items() if k not in STATE_METADATA}
    assert mb["coulomb_equivalent_damping"] == pytest.approx(ma["coulomb_equivalent_damping"],
                                                             rel=rtol, abs=1e-18)


CASES = {
    # name: (design, true params, settings, check on the reference run)
    "friction and noise": (make_design(), NOMINAL, SimSettings(), None),
    "no friction, no noise": (make_design(), NOMINAL, SimSettings(coulomb=0.0).without_noise(),
                              None),
    "fractional delay and saturation": (
        make_design(amp=0.08), NOMINAL.replace(i_max=0.6), SimSettings(delay=0.027),
        lambda res: res.summary()["saturated_samples"] > 20),
    "whole-sample delay": (make_design(), NOMINAL, SimSettings(delay=0.02), None),
    "quantisation": (
        make_design(), NOMINAL, SimSettings(quantization=0.153),
        lambda res: np.allclose(res.blocks[0]["omega_w"] / 0.153,
                                np.round(res.blocks[0]["omega_w"] / 0.153), atol=1e-9)),
    "sharp friction (more sub-steps)": (
        make_design(), NOMINAL, SimSettings(coulomb=2e-3, friction_eps=0.01),
        lambda res: res.substeps > 4),
    "plant/controller mismatch, 100 Hz, 3 sub-steps": (
        make_design(N=200, fs=100.0), NOMINAL.replace(Theta=6.2e-3, C_w=1e-4),
        SimSettings(substeps=3), None),
}


@pytest.mark.parametrize("seed", [0, 7])
@pytest.mark.parametrize("case", list(CASES))
def test_compiled_engine_equals_the_numpy_reference(case, seed):
    design, params, settings, check = CASES[case]
    ref = simulate_edge(design, params, settings=settings, seed=seed)
    got = simulate_edge(design, params, settings=settings, seed=seed, engine="numba")
    if check is not None:
        assert check(ref)
    assert_same_run(ref, got, rtol=1e-9)
    assert got.experiment.metadata["engine"] == "numba"
    assert "engine" not in ref.experiment.metadata


def test_compiled_engine_on_the_default_experiment():
    """The paper's design, R = 4, 1 + 7 periods of 500 samples, all default settings."""
    design = make_design(N=500, R=4, P=7, Pt=1, lines=np.arange(1, 51),
                         amp=np.sqrt(2 * 0.15**2 / 50), seed=1)
    ref = simulate_edge(design, seed=3)
    got = simulate_edge(design, seed=3, engine="numba")
    assert_same_run(ref, got, rtol=1e-9)
    assert got.summary() == pytest.approx(ref.summary(), rel=1e-9)


def test_a_fall_gives_the_same_error_in_both_engines():
    falls = {
        "idle lead-in": (make_design(), SimSettings(initial_tilt=0.5), r"before the start"),
        "excitation": (make_design(amp=3.0, lines=np.arange(1, 6), seed=4), SimSettings(),
                       r"after the start"),
    }
    for design, settings, where in falls.values():
        messages = []
        for engine in ("numpy", "numba"):
            with pytest.raises(CubliError, match=r"^realization \d: the Cubli fell.*" + where) \
                    as exc:
                simulate_edge(design, settings=settings, seed=8, engine=engine)
            messages.append(str(exc.value))
        assert messages[0] == messages[1]


# --------------------------------------------------------------------------- batch


def batch_designs() -> list[Design]:
    return [make_design(seed=11), make_design(R=3, seed=12), make_design(seed=13)]


@pytest.mark.parametrize("settings", [SimSettings(), SimSettings(delay=0.027, coulomb=0.0)])
def test_batch_equals_one_experiment_at_a_time(settings):
    designs, seeds = batch_designs(), [5, 6, 9]
    params = NOMINAL.replace(Theta=5.8e-3)
    fast = simulate_edge_batch(designs, seeds, params, settings=settings)
    ref = simulate_edge_batch(designs, seeds, params, settings=settings, engine="numpy")
    for design, seed, f, r in zip(designs, seeds, fast, ref, strict=True):
        one = simulate_edge(design, params, settings=settings, seed=seed, engine="numba")
        # the compiled columns are independent: bit for bit the single run
        for a, b in zip(one.blocks, f.blocks, strict=True):
            assert all(np.array_equal(a[s], b[s]) for s in SIGNALS)
        assert np.array_equal(one.states, f.states) and np.array_equal(one.applied, f.applied)
        assert one.experiment.metadata == f.experiment.metadata and f.seed == seed
        # the numpy batch runs the same loop on more columns: equal to rounding
        assert_same_run(simulate_edge(design, params, settings=settings, seed=seed), r,
                        rtol=1e-12)
        assert_same_run(r, f, rtol=1e-9)


def test_batch_with_one_design_and_the_threads_do_not_change_the_result(monkeypatch):
    design = make_design(seed=21)
    runs = []
    for threads in (1, 3):
        monkeypatch.setattr(fastsim, "default_threads", lambda t=threads: t)
        runs.append(simulate_edge_batch(design, [1, 2, 3]))
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a.states, b.states)
        assert all(np.array_equal(x[s], y[s]) for x, y in zip(a.blocks, b.blocks, strict=True)
                   for s in SIGNALS)
    assert not np.array_equal(runs[0][0].states, runs[0][1].states)  # seeds differ


def test_batch_fall_names_the_experiment_and_its_seed():
    designs = [make_design(), make_design(amp=3.0, lines=np.arange(1, 6), seed=4),
               make_design(amp=3.0, lines=np.arange(1, 6), seed=3)]
    messages = []
    for engine in ("numpy", "numba"):
        with pytest.raises(CubliError, match=r"^experiment 1 \(seed 8\), realization \d: the "
                                             r"Cubli fell") as exc:
            simulate_edge_batch(designs, [7, 8, 9], engine=engine)
        messages.append(str(exc.value))
    assert messages[0] == messages[1]


@pytest.mark.parametrize("call, match", [
    (lambda: simulate_edge(make_design(), engine="fortran"), "engine must be one of"),
    (lambda: simulate_edge_batch(make_design(), []), "no seeds"),
    (lambda: simulate_edge_batch([make_design()] * 2, [1, 2, 3]), "2 designs for 3 seeds"),
    (lambda: simulate_edge_batch([make_design(), make_design(N=200, fs=100.0)], [1, 2]),
     "share fs"),
    (lambda: simulate_edge_batch(make_design(), [1, -2]), "seed must be"),
])
def test_batch_bad_arguments(call, match):
    with pytest.raises(CubliError, match=match):
        call()


# --------------------------------------------------------------------------- pieces


def _ulp_error(got: np.ndarray, exact: np.ndarray) -> float:
    """Largest error in units of the last place of the exact value."""
    err = np.abs(got.astype(np.longdouble) - exact)
    ulp = np.spacing(np.abs(exact.astype(float)))
    return float(np.max(err / ulp))


def test_compiled_sin_and_tanh_are_accurate_to_the_last_bits():
    """Against 80-bit long double evaluations (x86_64), where numpy is within ~1 ulp too."""
    if np.finfo(np.longdouble).nmant < 60:
        pytest.skip("long double is not extended precision here")
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-3, 0.2, 0.7, 2.0, 30.0):
        x = rng.normal(0.0, scale, 200_000)
        exact = np.tanh(x.astype(np.longdouble))
        assert _ulp_error(fastsim.elementwise("tanh", x), exact) < 2.0
    for scale in (1e-9, 1e-3, 0.3, 0.78, 3.0):  # the polynomial inside pi/4, libm beyond
        x = rng.normal(0.0, scale, 200_000)
        exact = np.sin(x.astype(np.longdouble))
        assert _ulp_error(fastsim.elementwise("sin", x), exact) < 1.0
    special = np.array([0.0, 44.5, -1e3, np.inf, -np.inf, 1e-310])
    assert np.array_equal(fastsim.elementwise("tanh", special), np.tanh(special))
    branch = np.array([np.nextafter(0.625, 0), 0.625, -0.625])  # both sides of the switch
    assert np.allclose(fastsim.elementwise("tanh", branch), np.tanh(branch), rtol=3e-16, atol=0)
    assert np.isnan(fastsim.elementwise("tanh", np.array([np.nan]))[0])
    edge = np.array([0.0, 1e-310, np.pi / 4, -np.pi / 4, np.nextafter(np.pi / 4, 1), 3.0])
    assert np.allclose(fastsim.elementwise("sin", edge), np.sin(edge), rtol=2.3e-16, atol=0)


def test_commands_that_do_not_simulate_do_not_import_numba():
    code = ("import sys, cubli_sysid.edge, cubli_sysid.workflows.simulate, cubli_sysid.cli.main\n"
            "from cubli_sysid.edge.simulation import simulate_edge\n"
            "from cubli_sysid.excitation.multisine import Design\n"
            "import numpy as np\n"
            "d = Design(fs=50.0, samples_per_period=20, periods=1, transient_periods=0,\n"
            "           lines=[1, 2], amplitudes=[0.01, 0.01], phases=[[0.0, 1.0]])\n"
            "simulate_edge(d, seed=0)\n"
            "print('numba' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "False"
