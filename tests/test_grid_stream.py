"""The time grid signal by signal: pauses, the grid and its memory, the reference matching
with one FFT of the log, and the estimate's plain summary."""

from __future__ import annotations

import tracemalloc

import numpy as np

from cubli_sysid.io.grid import _pause_edges, _SortedLog, place_on_grid
from cubli_sysid.io.mcap_common import RawSignal

T_NS = 1_000_000  # 1 kHz


def _raw(rng: np.random.Generator, n: int, names=("r", "u", "y"), shuffle: bool = False,
         pauses: int = 0, dups: float = 0.3) -> dict[str, RawSignal]:
    out = {}
    for s in names:
        k = np.arange(n, dtype=np.int64)
        for _ in range(pauses):  # each signal's own silences
            at = int(rng.integers(1, n))
            k[at:] += int(rng.integers(2, 60))
        t = 1_700_000_000 * 10**9 + k * T_NS + rng.integers(-100_000, 100_000, n)
        if rng.random() < dups:
            t = np.concatenate([t, t[:3]])  # duplicates
        o = rng.permutation(t.size) if shuffle else np.arange(t.size)
        out[s] = RawSignal(s, "/" + s, "f", t[o], rng.standard_normal(t.size)[o], False)
    return out


def _pooled_pauses(raw: dict[str, RawSignal], gap: float) -> list[tuple[float, float]]:
    """The pauses by the definition: every time of every signal pooled and sorted, a
    break where two neighbours are more than ``gap`` apart."""
    t_ref = min(int(r.t_ns.min()) for r in raw.values())
    pooled = np.sort(np.concatenate([(r.t_ns - t_ref) * 1e-9 for r in raw.values()]))
    cuts = [pooled[0] - 1.0] + [pooled[i] + gap / 2 for i in range(pooled.size - 1)
                                if pooled[i + 1] - pooled[i] > gap] + [pooled[-1] + 1.0]
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def test_pauses_are_those_of_the_pooled_times():
    """The pauses found signal by signal (intersection of each signal's silences) are
    exactly those of all times pooled, with silences of one signal alone ignored."""
    rng = np.random.default_rng(3)
    seen = 0
    for trial in range(80):
        raw = _raw(rng, int(rng.integers(20, 400)), shuffle=trial % 3 == 0,
                   pauses=int(rng.integers(0, 4)))
        gap = float(rng.choice([0.005, 0.025, 0.1]))
        got = _pause_edges(_SortedLog.of(raw), gap)
        want = _pooled_pauses(raw, gap)
        assert got == want, trial
        seen += len(want) > 1
    assert seen >= 8  # the cases include real pauses


def test_grid_of_a_clean_and_of_a_damaged_log():
    """A clean log is put on the grid as it is; drops are interpolated and duplicates
    reported, exactly as a loop over the samples places them."""
    rng = np.random.default_rng(4)
    n = 500
    raw = _raw(rng, n, names=("r", "u"))
    for s in raw:
        raw[s] = RawSignal(s, "/" + s, "f", raw[s].t_ns[:n], raw[s].values[:n], False)
    segs, facts = place_on_grid(raw, 1000.0)
    assert len(segs) == 1 and segs[0].length == n
    for s in raw:
        assert np.array_equal(segs[0].signals[s], raw[s].values)
    assert facts["dropped"] == {} and facts["duplicates"] == {}
    # drop sample 100 of u, repeat sample 200 with another value
    t, v = raw["u"].t_ns, raw["u"].values.copy()
    t2 = np.concatenate([np.delete(t, 100), t[200:201]])
    v2 = np.concatenate([np.delete(v, 100), [v[200] + 1.0]])
    raw["u"] = RawSignal("u", "/u", "f", t2, v2, False)
    segs, facts = place_on_grid(raw, 1000.0, max_dropped=2)
    x = segs[0].signals["u"]
    assert np.isclose(x[100], (v[99] + v[101]) / 2, rtol=1e-13, atol=0)  # interpolated
    assert x[200] == v[200] + 1.0  # the last of duplicates wins
    assert facts["dropped"]["u"]["count"] == 1
    assert facts["duplicates"]["u"] == {"count": 1, "conflicting": 1,
                                        "times": facts["duplicates"]["u"]["times"]}
    assert np.array_equal(np.delete(x, [100, 200]), np.delete(v, [100, 200]))


def test_signal_absent_from_the_common_stretch_is_refused():
    """A signal with no sample where the others were logged is refused by name, even when
    the drop tolerance would allow interpolating every instant (nothing to interpolate
    from), instead of failing inside the interpolation."""
    import pytest

    from cubli_sysid.errors import CubliError

    t = 10**18 + np.arange(200, dtype=np.int64) * T_NS
    raw = {"r": RawSignal("r", "/r", "f", t[50:151], np.ones(101), False),
           "u": RawSignal("u", "/u", "f", t[[0, 199]], np.ones(2), False)}
    with pytest.raises(CubliError, match="signal u .*no sample in the 101 instants"):
        place_on_grid({"r": raw["r"], "u": raw["u"]}, 1000.0, max_dropped=10_000,
                      gap=1.0)


def test_grid_allocates_one_signal_at_a_time():
    """Placing 5 signals of 200 000 samples (in time order, a few dropped) on the grid
    allocates the gridded signals and one signal's temporaries, not float copies of every
    signal's times (the former implementation peaked at 2.1 x the raw signals' bytes
    above them; here 0.8 x)."""
    rng = np.random.default_rng(5)
    n = 200_000
    raw = _raw(rng, n, names=("r", "u", "a", "b", "c"), dups=0.0)
    for s in ("u", "b"):
        keep = np.ones(n, bool)
        keep[rng.integers(1, n - 1, 5)] = False
        raw[s] = RawSignal(s, "/" + s, "f", raw[s].t_ns[keep], raw[s].values[keep], False)
    raw_bytes = sum(r.t_ns.nbytes + r.values.nbytes for r in raw.values())
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        segs, _facts = place_on_grid(raw, 1000.0, max_dropped=10)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    out_bytes = sum(x.nbytes for x in segs[0].signals.values())
    assert out_bytes >= 5 * 8 * (n - 2)
    assert peak < 1.0 * raw_bytes, (peak / raw_bytes, out_bytes / raw_bytes)


def test_realizations_matched_with_one_fft_of_the_log():
    """The FFT of the log kept for the next template gives the correlation of a direct
    sum for each template, bit for bit the same as without the memo."""
    from cubli_sysid.io.segmentation import _ncc, correlate_valid

    rng = np.random.default_rng(6)
    x = rng.standard_normal(3000)
    memo: dict = {}
    for nt in (500, 999, 500):
        t = rng.standard_normal(nt)
        direct = np.array([x[k:k + nt] @ t for k in range(x.size - nt + 1)])
        got = correlate_valid(x, t, memo)
        assert np.abs(got - direct).max() <= 1e-12 * np.abs(direct).max()
        assert np.array_equal(got, correlate_valid(x, t))
        for a, b in zip(_ncc(x, t, memo), _ncc(x, t), strict=True):
            assert np.array_equal(a, b)


def test_estimate_summary_table_is_plain_text():
    """The summary table keeps its column titles (with their units) and aligns them."""
    from cli.cmd_estimate import _table

    lines = _table(("output", "median SNR [dB]", "median total/noise [dB]"),
                   [("theta_h", "69.0", "-2.6"), ("omega_w", "170.9", "-11.1")])
    assert lines[0] == "output   median SNR [dB]  median total/noise [dB]"
    assert lines[1] == "theta_h             69.0                     -2.6"
    assert lines[2] == "omega_w            170.9                    -11.1"
