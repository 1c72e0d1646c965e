"""Monte Carlo check of where the default fit's bias under wheel Coulomb friction comes
from (benchmarks/mc_sml.py, issue 17): the best linear approximation (BLA) fitted with
the true covariance of G lands on the simulated plant, the viscous model does not
represent the BLA exactly, and the default fit's bias is the projection of that misfit
by the noise weighting.

Slow: 100 runs of the project's nonlinear closed-loop simulator on 2 worker processes
(about 4 minutes).
"""

from __future__ import annotations

import pytest
from test_mc_sml import _mc


@pytest.mark.slow
def test_friction_bias_is_the_noise_weighted_projection_of_the_bla():
    """Coulomb friction 6e-4 N m, 100 experiments (seed 470000): every parameter of the
    oracle BLA fit within 0.45 empirical std (about 3 standard errors) of the simulator's
    linearised truth (plant values, C_w plus the Bussgang damping); that fit's cost at
    least twice its exact-model value; the default fit's mean within 0.35 std of the
    noise-weighted BLA target for Theta, Theta_w and l_h; the rank-one distortion
    weighting's bias below 0.2 std plus two standard errors for Theta_w and l_h."""
    out = _mc().run_case(100, 6e-4, seed=470_000)
    fits = out["fits"]
    bla = fits["bla"]
    assert bla["oracle"]["cost"] > 2 * bla["oracle"]["exact_model_cost"], bla
    for name, p in fits["default/sml"]["parameters"].items():
        assert abs(p["bla_target_minus_truth_over_std"]) < 0.45, (name, p)
        if name != "C_w":
            assert abs(p["bias_over_std_bla"] - p["noise_weighted_bla_target_over_std"]) \
                < 0.35, (name, p)
    for name in ("Theta_w", "l_h"):
        p = fits["default/rank1"]["parameters"][name]
        assert abs(p["bias_over_std_bla"]) < 0.2 + 2 * 0.1, (name, p)
