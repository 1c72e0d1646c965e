"""The simulator refuses a plant the nominal LQR cannot stabilise (e.g. too much delay)."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid import edge as models
from cubli_sysid.edge.simulation import SimSettings, simulate_edge
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import design_multisine


def _growth_rate(params, K, fs, n=4000):
    """Per-sample growth of a sample-by-sample simulated delayed loop (independent check)."""
    dm = models.discretize(params, fs)
    x = np.array([1e-3, 0.0, 0.0])
    hist = [0.0] * (dm.d + 2)  # u_{k}, u_{k-1}, ... (newest first)
    norms = []
    for _ in range(n):
        u = -float(K @ x)
        hist = [u] + hist[:-1]
        x = dm.A_d @ x + dm.B_0 * hist[dm.d] + dm.B_1 * hist[dm.d + 1]
        norms.append(np.linalg.norm(np.r_[x, hist]))
    return (norms[-1] / norms[n // 2]) ** (1.0 / (n - n // 2))


@pytest.mark.parametrize("tau", [0.0, 0.013, 0.03, 0.04])
def test_spectral_radius_matches_a_simulated_loop(tau):
    p = models.NOMINAL.replace(tau=tau)
    K = models.lqr_edge(models.NOMINAL).K
    rho = models.closed_loop_spectral_radius(p, K, 50.0)
    assert rho == pytest.approx(_growth_rate(p, K, 50.0), rel=2e-3)
    if tau == 0.0:
        lqr = models.lqr_edge(models.NOMINAL)
        assert rho == pytest.approx(np.max(np.abs(lqr.closed_loop_poles)), rel=1e-12)


def test_simulator_refuses_an_unstabilisable_delay():
    d = design_multisine(fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, periods=2)
    with pytest.raises(CubliError, match="does not stabilise"):
        simulate_edge(d, settings=SimSettings(delay=0.04), seed=0)
    simulate_edge(d, settings=SimSettings(delay=0.02), seed=0)  # still stable: runs
