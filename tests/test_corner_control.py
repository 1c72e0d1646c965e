"""The corner LQR's defaults: robust stability, refusal of a plant it cannot stabilise, and
how the balance point is regulated."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from cubli_sysid import corner as m3
from cubli_sysid.corner.control import check_stabilises, closed_loop_radius
from cubli_sysid.errors import CubliError

NOM = m3.NOMINAL3D


def tilted(p: m3.CornerParams, deg: float, azimuth: float) -> m3.CornerParams:
    """``p`` with its centre of mass turned ``deg`` off its direction (|c| kept), by moving
    the housing's centre of mass."""
    c = p.c
    u = c / np.linalg.norm(c)
    a = np.cross(u, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    th = np.radians(deg)
    new = np.linalg.norm(c) * (np.cos(th) * u + np.sin(th) * (np.cos(azimuth) * a
                                                               + np.sin(azimuth) * b))
    return p.replace(r_h=p.r_h + (new - c) / p.m_h)


def radius_by_eigenvalues(plant: m3.CornerParams, ctrl: m3.CornerLQR) -> float:
    """Independent of :func:`closed_loop_radius`: eigenvalues of the full sampled loop
    (ZOH by the matrix exponential of the augmented system), less the one at 1."""
    lin = m3.linearize3d(plant)
    fs = ctrl.fs
    M = np.zeros((11, 11))
    M[:8, :8], M[:8, 8:] = lin.A_hat, lin.B_hat
    E = scipy.linalg.expm(M / fs)
    Ad, Bd = E[:8, :8], E[:8, 8:]
    A = Ad - Bd @ ctrl.K
    if ctrl.integrator:
        S = np.zeros((3, 8))
        S[:, 5:] = np.eye(3)
        A = np.block([[A, -Bd @ ctrl.K_i], [S / fs, np.eye(3)]])
    ev = np.linalg.eigvals(A)
    one = int(np.argmin(np.abs(ev - 1)))
    assert abs(ev[one] - 1) < 1e-9  # the conserved momentum about the vertical
    return float(np.abs(np.delete(ev, one)).max())


def perturbed_plants(deg: float, n: int, seed: int) -> list[m3.CornerParams]:
    """Centre of mass ``deg`` off in random directions with every inertia +-10 %."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        f = 1 + 0.1 * rng.choice([-1.0, 1.0], size=9)
        p = NOM.replace(Theta_h=np.diag(np.diag(NOM.Theta_h) * f[:3]),
                        Theta_w=NOM.Theta_w * f[3:6], Theta_w_t=NOM.Theta_w_t * f[6:])
        out.append(tilted(p, deg, rng.uniform(0, 2 * np.pi)))
    return out


def test_radius_excludes_only_the_momentum_mode():
    for integ in (False, True):
        ctrl = m3.lqr_corner(NOM, 50.0, integrator=integ)
        for p in [NOM, *perturbed_plants(5.0, 3, 1)]:
            assert closed_loop_radius(p, ctrl) == pytest.approx(radius_by_eigenvalues(p, ctrl),
                                                                abs=1e-10)


def test_default_controller_is_robust_to_7_degrees_and_10_percent_inertias():
    ctrl = m3.lqr_corner(NOM, 50.0)
    assert ctrl.integrator
    rho0 = closed_loop_radius(NOM, ctrl)
    assert rho0 < 0.97
    worst = max(closed_loop_radius(p, ctrl) for p in perturbed_plants(7.0, 40, 2))
    assert worst < 0.99
    for az in np.linspace(0, 2 * np.pi, 12, endpoint=False):  # any direction, to 10 deg
        assert closed_loop_radius(tilted(NOM, 10.0, az), ctrl) < 0.99
    # the documented old weights (wheel rate 200 rad/s, no integrator) lose it at 3 deg
    old = m3.lqr_corner(NOM, 50.0, integrator=False, Q=np.diag(
        [1 / 0.02**2] * 2 + [1 / 0.5**2] * 3 + [1 / 200.0**2] * 3))
    r3 = max(radius_by_eigenvalues(tilted(NOM, 3.0, az), old)
             for az in np.linspace(0, 2 * np.pi, 12, endpoint=False))
    assert 1.0 < r3 < 1.002


def test_a_plant_the_controller_cannot_stabilise_is_refused():
    weak = NOM.replace(K_m=NOM.K_m * 0.2)  # motors of a fifth of the torque
    ctrl = m3.lqr_corner(NOM, 50.0)
    assert closed_loop_radius(weak, ctrl) > 1.0
    with pytest.raises(CubliError, match="does not stabilise this plant"):
        check_stabilises(weak, ctrl)
    with pytest.raises(CubliError, match="does not stabilise"):
        m3.simulate_corner(weak, controller_params=NOM,
                           settings=m3.CornerSettings(duration=1.0))


def test_cli_refuses_unstabilisable_plant(cli, tmp_path):
    from cubli_sysid.io.files import data_path

    text = data_path("params", "cubli-3d-nominal.toml").read_text()
    assert "K_m = " in text
    lines = [ln if not ln.startswith("K_m = ") else "K_m = [0.005, 0.005, 0.005]"
             for ln in text.splitlines()]
    bad = tmp_path / "weak.toml"
    bad.write_text("\n".join(lines) + "\n")
    r = cli("simulate", "--mode", "corner", "-o", tmp_path / "c.h5", "--params", bad,
            "--duration", "1")
    assert r.code == 2 and "does not stabilise" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.h5").exists()


def test_integrators_regulate_about_the_true_balance_point():
    """Plant: centre of mass 7 deg off the model's, inertias 10 % off; the controller knows
    only the nominal model. The wheel-angle integrators hold it at its own balance point
    with the wheels at rest; so does a plain LQR about a setpoint given at that point."""
    plant = tilted(NOM.replace(Theta_h=NOM.Theta_h * 1.1, Theta_w=NOM.Theta_w * 0.9), 7.0, 1.0)
    st = m3.CornerSettings(duration=12.0, initial_offset_deg=(2.0, -1.0))
    res = m3.simulate_corner(plant, settings=st, seed=4, controller_params=NOM)
    bp = res.metadata["balance_point"]
    assert bp["method"] == "wheel-angle integrators"
    assert np.hypot(*bp["plant_offset_deg"]) > 6.5
    tr = res.truth[0]
    eq = m3.corner_equilibrium(plant)
    err = np.degrees(np.hypot(tr["beta"][-100:] - eq[1], tr["gamma"][-100:] - eq[2]))
    assert err.max() < 0.3
    assert max(np.abs(tr[f"omega_w{i}"][-100:]).max() for i in (1, 2, 3)) < 5.0
    # the setpoint alternative: no integrators, the balance point given
    sp = tuple(np.degrees(eq[1:]))
    res2 = m3.simulate_corner(plant, seed=4, controller_params=NOM, settings=m3.CornerSettings(
        duration=12.0, integrator=False, setpoint_deg=sp))
    assert res2.metadata["balance_point"]["method"] == "setpoint given"
    assert max(np.abs(res2.truth[0][f"omega_w{i}"][-100:]).max() for i in (1, 2, 3)) < 5.0
    # the plain LQR about the model's equilibrium drives the Cubli towards a point 7 deg
    # off its balance point, where gravity outweighs the motors: it falls
    with pytest.raises(CubliError, match="fell"):
        m3.simulate_corner(plant, seed=4, controller_params=NOM, settings=m3.CornerSettings(
            duration=12.0, integrator=False))
