"""The compiled corner engine (``engine="numba"``) and the corner batch API.

The reference is the numpy loop of :mod:`cubli_sysid.corner.simulation` (checked against
the plant, the estimator and the linear model in ``tests/test_simulation3d.py``). The
compiled loop must give the same runs to 1e-9 -- the same RK4 steps and noise draws, the
same estimator, controller, saturation and falls -- and the batch the same experiments
as one-at-a-time runs.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from cubli_sysid.corner import fastsim
from cubli_sysid.corner.params import NOMINAL3D
from cubli_sysid.corner.simulation import (
    CornerResult,
    CornerSettings,
    simulate_corner,
    simulate_corner_batch,
)
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import design_orthogonal
from cubli_sysid.io.corner_log import write_corner_hdf5

#: Metadata computed from the simulated states (equal to rounding between engines).
STATE_METADATA = ("max_tilt_deg",)


def small_design(R: int = 1, seed: int = 0, N: int = 100, P: int = 2, Pt: int = 1,
                 amp: float = 0.08) -> Design:
    lines = np.arange(1, N // 4)
    rng = np.random.default_rng(seed)
    return Design(50.0, N, P, Pt, lines, np.full(lines.size, amp),
                  rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=seed)


def assert_same_run(ref: CornerResult, got: CornerResult, rtol: float = 1e-9) -> float:
    """Every logged signal, truth signal and raw IMU reading of ``got`` within ``rtol`` of
    that signal's largest value in ``ref`` (over all segments); the reference, time,
    segment info and metadata not computed from the states equal. Returns the largest
    relative difference."""
    assert len(got.realizations) == len(ref.realizations)
    assert got.info == ref.info
    worst = 0.0
    groups = [(ref.realizations, got.realizations), (ref.truth, got.truth)]
    if ref.imu is not None:
        groups.append((ref.imu, got.imu))
    for a_segs, b_segs in groups:
        for name in a_segs[0]:
            a = np.concatenate([s[name].ravel() for s in a_segs])
            b = np.concatenate([s[name].ravel() for s in b_segs])
            assert a.shape == b.shape, name
            if name in ("t", "r1", "r2", "r3"):
                assert np.array_equal(a, b), name
                continue
            err = float(np.max(np.abs(b - a)) / np.max(np.abs(a)))
            assert err <= rtol, (name, err)
            worst = max(worst, err)
    ma, mb = dict(ref.metadata), dict(got.metadata)
    mb.pop("engine", None)
    for k in STATE_METADATA:
        assert mb.pop(k) == pytest.approx(ma.pop(k), rel=rtol)
    assert ma == mb
    return worst


def test_compiled_loop_equals_the_numpy_reference_with_every_sensor_term():
    """Biases, input noise, lead-in, raw IMUs, a different controller model, saturation
    (a lower current limit, reached while the initial offset is corrected) and 2 RK4
    sub-steps: every signal and the truth to 1e-9."""
    st = CornerSettings(lead_in=0.4, substeps=2, initial_offset_deg=(1.5, -1.0),
                        acc_bias=(0.02, -0.01, 0.03), gyro_bias=(1e-3, 0.0, -2e-3),
                        input_noise=0.01, log_imu=True)
    plant = NOMINAL3D.replace(i_max=3.0)
    ctrl = NOMINAL3D.replace(C_w=NOMINAL3D.C_w * 1.3)
    d = small_design(R=1, amp=0.1)
    ref = simulate_corner(plant, d, st, seed=4, controller_params=ctrl)
    got = simulate_corner(plant, d, st, seed=4, controller_params=ctrl, engine="numba")
    assert ref.metadata["saturated_fraction"] > 0.005  # the clipping path is exercised
    assert got.metadata["engine"] == "numba" and "engine" not in ref.metadata
    assert_same_run(ref, got)


def test_compiled_loop_without_integrators_about_a_setpoint():
    st = CornerSettings(duration=4.0, integrator=False, setpoint_deg=(-35.0, 45.3),
                        initial_offset_deg=(-1.0, 2.0), tau_c=0.0)
    ref = simulate_corner(settings=st, seed=9)
    got = simulate_corner(settings=st, seed=9, engine="numba")
    assert_same_run(ref, got)


def test_a_3_input_design_differs_by_rounding_only():
    """A short 3-input design (the command's 2 deg offset): the engines differ by rounding
    only, far below 1e-9 (the yaw, which nothing controls, drifts most)."""
    d = design_orthogonal(3, f_min=0.2, df=0.2, realizations=2, periods=2, transient_periods=0,
                          seed=1)
    st = CornerSettings(initial_offset_deg=(2.0, 0.0))
    ref = simulate_corner(design=d, settings=st, seed=0)
    got = simulate_corner(design=d, settings=st, seed=0, engine="numba")
    assert assert_same_run(ref, got) < 1e-10


@pytest.mark.slow
def test_the_default_corner_experiment_equals_the_reference():
    """The default experiment of ``design --inputs 3`` (48,000 samples, 960 s): 1e-9."""
    d = design_orthogonal(3)
    st = CornerSettings(initial_offset_deg=(2.0, 0.0))
    ref = simulate_corner(design=d, settings=st, seed=0)
    got = simulate_corner(design=d, settings=st, seed=0, engine="numba")
    assert assert_same_run(ref, got) < 1e-9


def test_a_fall_is_the_same_error_in_both_engines():
    st = CornerSettings(duration=3.0, initial_offset_deg=(6, 0), fall_angle_deg=5.0)
    msgs = []
    for engine in ("numpy", "numba"):
        with pytest.raises(CubliError, match="fell") as exc:
            simulate_corner(settings=st, engine=engine)
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1]
    with pytest.raises(CubliError, match="engine must be one of numpy, numba"):
        simulate_corner(settings=st, engine="fortran")


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    st = CornerSettings(duration=1.0, initial_offset_deg=(1.0, 0.0))
    a = simulate_corner(settings=st, seed=11, engine="numba")
    b = simulate_corner(settings=st, seed=11, engine="numba")
    c = simulate_corner(settings=st, seed=12, engine="numba")
    write_corner_hdf5(tmp_path / "a.h5", a)
    write_corner_hdf5(tmp_path / "b.h5", b)
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
    assert not np.array_equal(a.realizations[0]["u1"], c.realizations[0]["u1"])


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_batch_equals_one_run_per_experiment_bit_for_bit(engine):
    designs = [small_design(R=1, seed=s, N=40, P=2, Pt=0) for s in (1, 2, 3)]
    seeds = [5, 6, 7]
    st = CornerSettings(initial_offset_deg=(0.5, 0.5))
    batch = simulate_corner_batch(designs, seeds, settings=st, engine=engine, threads=2)
    for d, s, got in zip(designs, seeds, batch, strict=True):
        one = simulate_corner(design=d, settings=st, seed=s, engine=engine)
        assert got.metadata == one.metadata
        for a, b in zip(one.realizations + one.truth, got.realizations + got.truth,
                        strict=True):
            for name in a:
                assert np.array_equal(a[name], b[name]), name
    # one design for all, and the result does not depend on the number of threads
    one_design = simulate_corner_batch(designs[0], seeds, settings=st, engine=engine,
                                       threads=1)
    assert np.array_equal(one_design[0].realizations[0]["u2"], batch[0].realizations[0]["u2"])


def test_batch_errors_name_the_experiment():
    st = CornerSettings(duration=3.0, initial_offset_deg=(6, 0), fall_angle_deg=5.0)
    for engine in ("numba", "numpy"):
        with pytest.raises(CubliError, match=r"experiment 0 \(seed 3\): corner simulation: "
                                             "the Cubli fell"):
            simulate_corner_batch(None, [3, 4], settings=st, engine=engine)
    with pytest.raises(CubliError, match="2 designs for 3 seeds"):
        simulate_corner_batch([None, None], [1, 2, 3])
    with pytest.raises(CubliError, match="share fs"):
        simulate_corner_batch([small_design(), None], [1, 2],
                              settings=CornerSettings(fs=100.0))
    with pytest.raises(CubliError, match="no seeds"):
        simulate_corner_batch(None, [])


def test_the_engine_module_runs_on_its_own():
    """``run_loops`` with more threads than experiments, and a loop of zero samples."""
    c = fastsim.LoopConstants(
        np.concatenate([NOMINAL3D.Theta.ravel(), NOMINAL3D.Theta_hat_inv.ravel(),
                        NOMINAL3D.Theta_w, NOMINAL3D.K_m, NOMINAL3D.C_w, NOMINAL3D.c]),
        9.81, 1.0, np.eye(4, 3), np.tile(np.eye(3), (4, 1, 1)), np.zeros(4),
        np.array([0.0, 0.0, 1.0]), 0.5, np.zeros((3, 8)), np.zeros((3, 3)), False,
        np.zeros(2), 0.02, 1, 0.5)
    z3, zi = np.zeros((0, 3)), np.zeros((0, 4, 3))
    job = fastsim.LoopInput(np.array([1.0] + [0.0] * 9), np.zeros(3), z3, zi, zi, z3, z3,
                            np.zeros((4, 3)), np.zeros((4, 3)))
    outs = fastsim.run_loops(c, [job], threads=4)
    assert len(outs) == 1 and outs[0].u.shape == (0, 3) and outs[0].fell_at == -1
    short = fastsim.LoopInput(job.x0, job.xi0, np.zeros((5, 3)), np.zeros((4, 4, 3)), zi, z3,
                              z3, job.acc_bias, job.gyro_bias)
    with pytest.raises(CubliError, match=r"acc must have shape \(5, 4, 3\)"):
        fastsim.run_loop(c, short)


def test_cli_engine_option(cli, tmp_path):
    """``--engine`` of ``simulate``: corner logs of both engines agree to 1e-9, the engine
    is in the metadata (numba is the corner default), a bad name is a one-line error."""
    logs = {}
    for engine in ("numpy", "numba", None):
        out = tmp_path / f"c-{engine}.h5"
        args = ["simulate", "--mode", "corner", "-o", out, "--duration", "2", "--seed", "3"]
        r = cli(*args, *([] if engine is None else ["--engine", engine]))
        assert r.code == 0, r.stderr
        with h5py.File(out) as fh:
            md = json.loads(fh.attrs["metadata"])
            logs[engine] = (md.get("engine", "numpy"),
                            {k: fh[f"realizations/0/{k}"][()] for k in ("u1", "beta")})
    assert logs["numba"][0] == logs[None][0] == "numba" and logs["numpy"][0] == "numpy"
    for k, a in logs["numpy"][1].items():
        assert np.max(np.abs(logs["numba"][1][k] - a)) <= 1e-9 * np.max(np.abs(a)), k
        assert np.array_equal(logs["numba"][1][k], logs[None][1][k])
    r = cli("simulate", "--mode", "corner", "-o", tmp_path / "x.h5", "--engine", "gpu")
    assert r.code == 2 and "--engine must be numpy or numba" in r.stderr
    assert not (tmp_path / "x.h5").exists()


def test_cli_engine_option_edge(cli, tmp_path):
    d = tmp_path / "d.h5"
    assert cli("design", "-o", d, "--realizations", "2", "--periods", "2").code == 0
    for engine in ("numpy", "numba"):
        r = cli("simulate", d, "-o", tmp_path / f"e-{engine}.h5", "--engine", engine)
        assert r.code == 0, r.stderr
    with h5py.File(tmp_path / "e-numpy.h5") as a, h5py.File(tmp_path / "e-numba.h5") as b:
        for name in ("u", "omega_w"):
            x, y = a[f"realizations/0/{name}"][()], b[f"realizations/0/{name}"][()]
            assert np.max(np.abs(x - y)) <= 1e-9 * np.max(np.abs(x)), name
