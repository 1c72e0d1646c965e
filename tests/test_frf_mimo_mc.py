"""Monte Carlo of the MIMO FRF's variances with the default local polynomial method, on the
nonlinear closed-loop corner simulator (slow: 50 experiments; benchmarks/mc_mimo_frf.py
runs the same with more)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import mc_mimo_frf as mc  # noqa: E402

RUNS = 50


@pytest.mark.slow
def test_var_noise_and_var_total_match_the_scatter_of_every_pair():
    """Measured (benchmark, 120 runs): scatter / var_noise 0.88-1.04 and scatter /
    var_total 0.93-1.08 over the 24 pairs with the LPM; the period scatter (``skip``,
    eq. 27) gives 0.19-0.22 for the wheel rates and 0.64-0.67 for the housing rates."""
    res = [mc.estimate_run(s) for s in range(RUNS)]
    G0 = mc.truth()
    out = {}
    for name in mc.METHODS:
        G, vt, vn, cn = (np.array([r[name][k] for r in res]) for k in range(4))
        out[name] = mc.pair_ratios(G, vt, vn, cn, G0)
    lpm = out["lpm"]
    noise, total = np.array(lpm["noise"]), np.array(lpm["total"])
    assert np.all(np.abs(noise - 1) < 0.15), noise
    assert np.all(np.abs(total - 1) < 0.15), total
    assert np.all(np.abs(np.array(lpm["mse_total"]) - 1) < 0.15)
    assert lpm["z_median"] == pytest.approx(lpm["law_median"], rel=0.1)  # F(2, 6): 0.78
    assert lpm["z_mean"] == pytest.approx(lpm["law_mean"], rel=0.1)  # 1.5
    # the noise covariance's correlations (line averages) against the errors'
    assert lpm["corr_all_max_diff"] < 0.15 and lpm["corr_all_mean_diff"] < 0.05
    # the period scatter overstates the wheel rates' noise (the slow wander)
    assert np.all(np.array(out["skip"]["noise"])[5:] < 0.5)
