"""Real MIMO data: the fine-steering-mirror benchmark (3 inputs, 3 outputs, orthogonal
multisines, CC BY 4.0) as already-segmented arrays, through a layout description."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SHARED

from cubli_sysid.frf.estimator import frf_from_spectra
from cubli_sysid.io.frf_file import read_frf
from cubli_sysid.workflows.estimate import estimate_logs

FSM = SHARED / "data" / "fsm"

pytestmark = pytest.mark.skipif(not (FSM / "u_100mV_train.npy").is_file(),
                                reason="the FSM benchmark data are not available")


def description(tmp_path, level: str) -> object:
    p = tmp_path / f"fsm-{level}.toml"
    p.write_text(f"""schema = "cubli-sysid/segmented"
fs = 6400.0
layout = ["sample", "channel", "record", "period"]
experiments = 3
lines = [1, 3839]
[inputs]
file = "{(FSM / f'u_{level}_train.npy').as_posix()}"
names = ["u1", "u2", "u3"]
[outputs]
file = "{(FSM / f'y_{level}_train.npy').as_posix()}"
names = ["y1", "y2", "y3"]
""")
    return p


def virtual_single_input(u: np.ndarray, y: np.ndarray, j: int, lines: np.ndarray):
    """The single-input estimate (eq. 26) of a virtual experiment exciting input j alone.

    Records 3b + e carry input i with the phases phi_bi + arg T[i, e], T = exp(-2 pi i i e / 3)
    (the data's README). The records are first shifted back by the whole samples that input
    1, the same waveform in every record of a block, is circularly shifted by; then
    ``V_j = sum_e conj(T[j, e]) Z_e / 3`` cancels every input but j.
    """
    N = u.shape[0]
    T = np.exp(-2j * np.pi * np.outer(np.arange(3), np.arange(3)) / 3)
    Z, leak = [], []
    for b in range(u.shape[2] // 3):
        ref = np.fft.rfft(u[:, 0, 3 * b, 0])
        X = []
        for e in range(3):
            x = np.concatenate([u[:, :, 3 * b + e], y[:, :, 3 * b + e]], axis=1)  # (N, 6, P)
            d = int(np.argmax(np.fft.irfft(np.fft.rfft(x[:, 0, 0]) * np.conj(ref), n=N)))
            X.append(np.fft.rfft(np.roll(x, -d, axis=0), axis=0)[lines] * (2 / N))
        V = np.einsum("e,efcp->pcf", np.conj(T[j]) / 3, np.array(X))  # (P, 6, F)
        Z.append(np.concatenate([V[:, [j]], V[:, 3:]], axis=1))
        others = [i for i in range(3) if i != j]
        leak.append(np.abs(V[:, others]).mean() / np.abs(V[:, j]).mean())
    Z = np.array(Z)  # (R, P, 1 + 3, F)
    Z = Z * np.exp(-1j * np.angle(Z[:, :, 0].mean(axis=1)))[:, None, None, :]
    return frf_from_spectra(Z, 6400.0, N, lines, ("y1", "y2", "y3"), input=f"u{j + 1}"), \
        max(leak)


def test_each_input_column_is_the_virtual_single_input_estimate(tmp_path):
    # the period means of eq. (26), as the virtual single-input estimate below
    frf = estimate_logs(description(tmp_path, "100mV"), output=tmp_path / "frf.h5",
                        transient="skip")
    assert frf.G.shape == (3, 3, 3839) and frf.inputs == ("u1", "u2", "u3")
    assert max(frf.quality["cond_U"]) < 1.1  # orthogonal and equal amplitudes
    u = np.load(FSM / "u_100mV_train.npy")
    y = np.load(FSM / "y_100mV_train.npy")
    for j in range(3):
        siso, leak = virtual_single_input(u, y, j, frf.lines)
        assert leak < 1e-3  # the other inputs cancel to the measurement noise
        rel = np.abs(siso.G[:, 0] - frf.G[:, j]) / np.abs(frf.G[:, j])
        assert np.median(rel) < 1e-3 and np.quantile(rel, 0.95) < 1e-2, (j, np.median(rel))
    back = read_frf(tmp_path / "frf.h5")
    np.testing.assert_array_equal(back.G, frf.G)
    # the default (local polynomial method) differs from the period means by its noise only
    lpm = estimate_logs(description(tmp_path, "100mV"))
    assert lpm.quality["transient_removal"]["removed"]
    assert np.median(np.abs(lpm.G - frf.G) ** 2 / lpm.var_noise) < 0.5  # measured 0.26


def test_the_independent_checks_figures_are_input_u1_per_output():
    """The independent check's 5.5, 3.9 and 6.8 dB at 100 mV are the median total over
    noise ratios of the virtual single-input experiment of input u1, per output y1..y3
    (measured 5.55, 3.92, 6.76); the estimator's per-input medians over all outputs group
    differently (docs/corner.md)."""
    u = np.load(FSM / "u_100mV_train.npy")
    y = np.load(FSM / "y_100mV_train.npy")
    siso, _ = virtual_single_input(u, y, 0, np.arange(1, 3840))
    r = np.median(10 * np.log10(siso.var_total / siso.var_noise), axis=-1)[:, 0]
    np.testing.assert_allclose(r, [5.5, 3.9, 6.8], atol=0.1)


def test_total_over_noise_ratios_are_reported_and_grow_with_the_level(tmp_path, cli):
    ratio = {}
    for level in ("100mV", "300mV"):
        f = estimate_logs(description(tmp_path, level), transient="skip")
        s = f.quality["summary"]["inputs"]
        ratio[level] = [s[i]["total_over_noise_db"] for i in ("u1", "u2", "u3")]
    # median over outputs and lines of 10 log10(var_total/var_noise); measured at 100 mV:
    # 4.9, 4.8, 5.1 dB (2 realizations x 2 periods: without distortion about -1.6 dB)
    assert all(2.0 < r < 9.0 for r in ratio["100mV"]), ratio
    assert all(r3 > r1 + 8.0 for r1, r3 in zip(ratio["100mV"], ratio["300mV"], strict=True))
    r = cli("estimate", description(tmp_path, "200mV"), "-o", tmp_path / "f200.h5")
    assert r.code == 0, r.stderr
    assert "y3/u2" in r.stdout
