"""`design --inputs 3`: the orthogonal multisine, its file, exports and the corner simulator."""

from __future__ import annotations

import contextlib
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation import design_multisine
from cubli_sysid.excitation.orthogonal import (
    OrthogonalDesign,
    design_orthogonal,
    minimize_crest_factor_shifted,
    summarize_orthogonal,
)
from cubli_sysid.io.design3d import read_any_design, read_design3d, write_design3d

FAST = ("--realizations", "2", "--periods", "2", "--df", "0.5", "--f-min", "0.5")


def plain(design: OrthogonalDesign) -> np.ndarray:
    """Every period (R, E, nu, N) as the direct sum of sines of the module docstring."""
    N, nu = design.samples_per_period, design.inputs
    t = np.arange(N)
    out = np.zeros((design.realizations, nu, nu, N))
    for r in range(design.realizations):
        for e in range(nu):
            for i in range(nu):
                ph = design.phases[r, i] + 2 * np.pi * i * e / nu
                arg = 2 * np.pi * np.outer(design.lines, t) / N + ph[:, None]
                out[r, e, i] = design.amplitudes[i] @ np.sin(arg)
    return out


@pytest.mark.parametrize("phases", ["random", "schroeder", "minimized"])
def test_orthogonal_at_every_line_and_signals_are_the_sum_of_sines(phases):
    with pytest.warns(CubliWarning) if phases == "schroeder" else contextlib.nullcontext():
        d = design_orthogonal(3, realizations=2, periods=2, f_min=0.5, df=0.5, phases=phases,
                              lines="random-odd", seed=5)
    N = d.samples_per_period
    r = d.r()
    np.testing.assert_allclose(r, plain(d), rtol=0, atol=1e-12)
    U = np.fft.rfft(r, axis=-1)[..., d.lines] * (2 / N)  # (R, E, nu, F)
    np.testing.assert_allclose(np.transpose(U, (0, 3, 2, 1)), d.reference_spectra(),
                               atol=1e-13)
    UUh = np.einsum("rfie,rfje->rfij", d.reference_spectra(), np.conj(d.reference_spectra()))
    want = 3 * d.amplitudes.T[None, :, :, None] ** 2 * np.eye(3)  # (1, F, nu, nu)
    np.testing.assert_allclose(UUh, np.broadcast_to(want, UUh.shape), atol=1e-13)
    assert summarize_orthogonal(d).condition == pytest.approx(1.0, abs=1e-9)
    # rms of every input in every experiment is the design's, exactly
    np.testing.assert_allclose(np.sqrt(np.mean(r**2, axis=-1)), 0.15, rtol=1e-12)
    # unexcited bins hold nothing
    X = np.fft.rfft(r, axis=-1)
    off = np.setdiff1d(np.arange(X.shape[-1]), d.lines)
    assert np.abs(X[..., off]).max() < 1e-10


def test_lines_and_first_input_are_the_single_input_design():
    for lines in ("full", "random-odd"):
        e = design_multisine(lines=lines, seed=7)
        d = design_orthogonal(3, lines=lines, seed=7)
        np.testing.assert_array_equal(d.lines, e.lines)
        np.testing.assert_array_equal(d.detection_lines, e.detection_lines)
        np.testing.assert_array_equal(d.phases[:, 0], e.phases)
        np.testing.assert_array_equal(d.amplitudes[0], e.amplitudes)
    one = design_orthogonal(1, seed=7)
    np.testing.assert_array_equal(one.r()[:, 0, 0], design_multisine(seed=7).r())


def test_minimized_lowers_the_largest_crest_over_the_experiments():
    rnd = summarize_orthogonal(design_orthogonal(3, seed=2))
    mini = design_orthogonal(3, seed=2, phases="minimized")
    s = summarize_orthogonal(mini)
    assert rnd.crest.max() > 2.4
    assert s.crest.max() < 1.85  # every input in every experiment
    assert s.crest[:, :, 0].max() < 1.5  # input 1 plays one waveform in every experiment
    # never worse than the start, per row, for any start
    lines = np.arange(1, 30)
    amps = np.ones(lines.size)
    start = np.random.default_rng(0).uniform(0, 2 * np.pi, (3, lines.size))
    shifts = 2 * np.pi * np.arange(3) / 3
    out = minimize_crest_factor_shifted(lines, amps, start, shifts, 200, clip_iterations=0,
                                        p_schedule=(), max_iterations=0)
    np.testing.assert_allclose(out, np.mod(start, 2 * np.pi))


def test_per_input_options_and_errors():
    d = design_orthogonal(3, rms=[0.1, 0.2, 0.3], seed=1)
    np.testing.assert_allclose(np.sqrt(np.mean(d.r() ** 2, axis=-1)).max(axis=(0, 1)),
                               [0.1, 0.2, 0.3], rtol=1e-12)
    assert 2.9 < summarize_orthogonal(d).condition < 3.1  # amplitude ratio 3
    with pytest.raises(CubliError, match=r"input 2, realization \d, experiment \d\) exceeds "
                                         r"--max-current 0.3 A"):
        design_orthogonal(3, rms=[0.05, 0.2, 0.05], max_current=0.3)
    with pytest.raises(CubliError, match="--rms: 2 values for 3 inputs"):
        design_orthogonal(3, rms=[0.1, 0.2])
    with pytest.raises(CubliError, match="--inputs"):
        design_orthogonal(0)
    with pytest.raises(CubliError, match="--lines"):
        design_orthogonal(3, lines="even")


def test_file_round_trip_and_any_design(tmp_path):
    d = design_orthogonal(3, seed=4, lines="odd", realizations=2, periods=2, rms=[0.1, 0.1, 0.2])
    p = tmp_path / "d3.h5"
    write_design3d(p, d)
    back = read_design3d(p)
    for k in ("lines", "amplitudes", "phases", "detection_lines"):
        np.testing.assert_array_equal(getattr(back, k), getattr(d, k))
    assert back.extra["line_type"] == "odd" and back.extra["rms"] == [0.1, 0.1, 0.2]
    assert isinstance(read_any_design(p), OrthogonalDesign)
    with h5py.File(p, "r+") as fh:
        fh["design3d/r"][0, 0, 0, 0] += 1e-3
    with pytest.raises(CubliError, match="does not match"):
        read_design3d(p)


def test_cli_design_inputs_3_csv_exports(cli, tmp_path):
    out = tmp_path / "d3.h5"
    r = cli("design", "--inputs", "3", "-o", out, *FAST, "--export", "csv", "--lines",
            "random-odd")
    assert r.code == 0, r.stderr
    assert "orthogonal" in r.stdout and "cond(U) = 1" in r.stdout.replace("\n", " ")
    d = read_design3d(out)
    assert d.inputs == 3 and d.detection_lines.size > 0
    for a in range(2):
        for e in range(3):
            t = np.loadtxt(tmp_path / f"d3_r{a}_e{e}.csv", delimiter=",", skiprows=1)
            assert t.shape == (3 * d.samples_per_period, 4)
            np.testing.assert_array_equal(t[:, 1:].T, d.r_full(a, e))
    assert (tmp_path / "d3_r0_e0.csv").read_text().splitlines()[0] == "t,r1,r2,r3"
    r = cli("design", "--inputs", "3", "-o", out, *FAST)
    assert r.code == 2 and "exists" in r.stderr


C_MAIN3 = r"""
#include <stdio.h>
#include "d3.h"
#include "d3.h"
int main(void) {
    int a, e, i, n;
    printf("%d %d %d %d\n", CUBLI_MULTISINE_N, CUBLI_MULTISINE_R, CUBLI_MULTISINE_E,
           CUBLI_MULTISINE_NU);
    for (a = 0; a < CUBLI_MULTISINE_R; ++a)
        for (e = 0; e < CUBLI_MULTISINE_E; ++e)
            for (i = 0; i < CUBLI_MULTISINE_NU; ++i)
                for (n = 0; n < CUBLI_MULTISINE_N; ++n)
                    printf("%a\n", (double)cubli_multisine_table[a][e][i][n]);
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_c_header_one_table_per_realization_experiment_wheel_compiles(cli, tmp_path):
    out = tmp_path / "d3.h5"
    r = cli("design", "--inputs", "3", "-o", out, *FAST, "--export", "c", "--phases",
            "minimized")
    assert r.code == 0, r.stderr
    text = (tmp_path / "d3.h").read_text()
    assert "static const float cubli_multisine_r1_e2_w3[CUBLI_MULTISINE_N]" in text
    assert str(tmp_path) not in text
    (tmp_path / "main.c").write_text(C_MAIN3)
    (tmp_path / "unused.c").write_text('#include "d3.h"\nint main(void) { return 0; }\n')
    for src, std in (("main.c", []), ("main.c", ["-std=c99", "-pedantic"]),
                     ("unused.c", ["-std=c99"])):
        cc = subprocess.run(["gcc", "-Wall", "-Wextra", "-Werror", *std, "-o", "prog", src],
                            capture_output=True, text=True, cwd=tmp_path)
        assert cc.returncode == 0, cc.stderr
    run = subprocess.run([str(tmp_path / "prog")], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0
    # the last build is unused.c; rebuild main and read its tables
    subprocess.run(["gcc", "-o", "prog", "main.c"], check=True, cwd=tmp_path)
    first, *vals = subprocess.run([str(tmp_path / "prog")], capture_output=True, text=True,
                                  timeout=30).stdout.split("\n")
    d = read_design3d(out)
    assert tuple(int(v) for v in first.split()) == (d.samples_per_period, 2, 3, 3)
    table = np.array([float.fromhex(v) for v in vals if v]).reshape(d.r().shape)
    np.testing.assert_array_equal(table, d.r().astype(np.float32).astype(float))


def test_simulate_corner_plays_design3d(cli, tmp_path):
    dpath = tmp_path / "d3.h5"
    assert cli("design", "--inputs", "3", "-o", dpath, "--realizations", "2", "--periods",
               "2", "--df", "1", "--f-min", "1", "--f-max", "5", "--transient-periods",
               "0").code == 0
    out = tmp_path / "c.h5"
    r = cli("simulate", "--mode", "corner", dpath, "-o", out, "--seed", "2")
    assert r.code == 0, r.stderr
    assert "wheel-angle integrators" in r.stdout
    from cubli_sysid.io.corner_log import read_corner_hdf5

    res = read_corner_hdf5(out)
    d = read_design3d(dpath)
    assert len(res.realizations) == 6
    for j, sig in enumerate(res.realizations):
        a, e = divmod(j, 3)
        np.testing.assert_array_equal(np.stack([sig[f"r{i}"] for i in (1, 2, 3)]),
                                      d.r_full(a, e))
    np.testing.assert_array_equal(res.design.phases, d.phases)
    assert res.metadata["balance_point"]["method"] == "wheel-angle integrators"
