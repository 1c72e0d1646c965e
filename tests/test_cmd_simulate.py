"""Command-line tests of ``cubli-sysid simulate``."""

from __future__ import annotations

import numpy as np
import pytest

from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.io.hdf5 import read_experiment, write_design
from cubli_sysid.io.params import write_params


@pytest.fixture
def design_file(tmp_path):
    rng = np.random.default_rng(0)
    lines = np.arange(1, 50)
    d = Design(fs=50.0, samples_per_period=100, periods=2, transient_periods=1, lines=lines,
               amplitudes=np.full(lines.size, 0.01),
               phases=rng.uniform(0, 2 * np.pi, (2, lines.size)))
    return write_design(tmp_path / "design.h5", d)


def one_error_line(res):
    assert res.code == 2, (res.code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


def test_simulate_hdf5_and_mcap(cli, design_file, tmp_path):
    h5 = tmp_path / "exp.h5"
    res = cli("simulate", design_file, "-o", h5, "--seed", "4")
    assert res.code == 0, res.stderr
    assert "max |theta_h|" in res.stdout and "saturated samples: 0" in res.stdout
    assert "12.0 s of excitation" in res.stdout
    exp = read_experiment(h5)
    assert exp.metadata["seed"] == 4
    assert len(exp.realizations) == 2 and exp.realizations[0]["u"].size == 300
    mc = tmp_path / "exp.mcap"
    res = cli("simulate", design_file, "-o", mc, "--seed", "4")
    assert res.code == 0, res.stderr
    assert mc.read_bytes()[:8] == b"\x89MCAP0\r\n"
    # same seed: the MCAP holds the HDF5's samples
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(mc, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        w = [m.angular_velocity.x for _, _, _, m in reader.iter_decoded_messages(
            topics=["/cubli/imu"])]
    n_block = len(w) // 2
    lead = exp.metadata["idle_before_samples"]
    assert np.array_equal(np.array(w[n_block + lead:n_block + lead + 300]),
                          exp.realizations[1]["omega_h"])


def test_options_reach_the_simulation(cli, design_file, tmp_path):
    true = write_params(tmp_path / "true.toml", NOMINAL.replace(Theta=6.6e-3, C_c=4e-4))
    out = tmp_path / "e.h5"
    res = cli("simulate", design_file, "-o", out, "--params", true, "--delay", "0.01",
              "--gyro-noise", "0.002", "--quantization", "0.1", "--seed", "1")
    assert res.code == 0, res.stderr
    meta = read_experiment(out).metadata
    assert meta["true_params"]["Theta"] == 6.6e-3
    assert meta["true_params"]["C_c"] == 4e-4  # the file's friction, not the default
    assert meta["true_params"]["tau"] == 0.01
    assert meta["settings"]["gyro_noise"] == 0.002
    w = read_experiment(out).realizations[0]["omega_w"]
    assert np.allclose(w / 0.1, np.round(w / 0.1), atol=1e-9)
    out2 = tmp_path / "quiet.h5"
    res = cli("simulate", design_file, "-o", out2, "--no-noise", "--no-friction")
    assert res.code == 0, res.stderr
    meta = read_experiment(out2).metadata
    assert meta["true_params"]["C_c"] == 0.0
    assert meta["settings"]["input_noise"] == 0.0 and meta["settings"]["initial_tilt"] == 0.0
    ctrl = write_params(tmp_path / "ctrl.toml", NOMINAL.replace(K_m=0.03))
    out3 = tmp_path / "mismatch.h5"
    res = cli("simulate", design_file, "-o", out3, "--controller-params", ctrl)
    assert res.code == 0, res.stderr
    assert read_experiment(out3).metadata["controller_params"]["K_m"] == 0.03


def test_existing_output_needs_force(cli, design_file, tmp_path):
    out = tmp_path / "e.h5"
    assert cli("simulate", design_file, "-o", out).code == 0
    before = out.read_bytes()
    line = one_error_line(cli("simulate", design_file, "-o", out, "--seed", "3"))
    assert "exists" in line and "--force" in line
    assert out.read_bytes() == before
    assert cli("simulate", design_file, "-o", out, "--seed", "3", "--force").code == 0
    assert out.read_bytes() != before


@pytest.mark.parametrize("args, needle", [
    (["-o", "{tmp}/e.csv"], "unknown format"),
    (["-o", "{tmp}/e"], "unknown format"),
    (["-o", "{tmp}/e.h5", "--gyro-noise", "-1"], "--gyro-noise"),
    (["-o", "{tmp}/e.h5", "--no-noise", "--tilt-noise", "0.1"], "--no-noise"),
    (["-o", "{tmp}/e.h5", "--no-friction", "--coulomb", "0.001"], "--no-friction"),
    (["-o", "{tmp}/e.h5", "--delay", "-0.1"], "--delay"),
    (["-o", "{tmp}/e.h5", "--params", "{tmp}/missing.toml"], "missing.toml"),
    (["-o", "{tmp}/nodir/e.h5"], "does not exist"),
    (["-o", "{design}", "--force"], "input"),
])
def test_bad_inputs_exit_2(cli, design_file, tmp_path, args, needle):
    args = [a.format(tmp=tmp_path, design=design_file) for a in args]
    line = one_error_line(cli("simulate", design_file, *args))
    assert needle in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["design.h5"]


def test_bad_design_and_params_files_exit_2(cli, tmp_path, design_file):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file at all")
    line = one_error_line(cli("simulate", junk, "-o", tmp_path / "e.h5"))
    assert "junk.h5" in line
    line = one_error_line(cli("simulate", tmp_path / "none.h5", "-o", tmp_path / "e.h5"))
    assert "none.h5" in line
    bad = tmp_path / "bad.toml"
    bad.write_text("[parameters]\nK_m = -1\n")
    line = one_error_line(cli("simulate", design_file, "-o", tmp_path / "e.h5", "--params", bad))
    assert "K_m" in line
    assert not (tmp_path / "e.h5").exists()


def test_fall_exits_2_naming_realization_and_time(cli, design_file, tmp_path):
    # a current limit of 0.02 A cannot hold the tilt against the noise: the Cubli falls
    weak = write_params(tmp_path / "weak.toml", NOMINAL.replace(i_max=0.02))
    line = one_error_line(cli("simulate", design_file, "-o", tmp_path / "e.mcap",
                              "--params", weak))
    assert "realization 0" in line and "fell" in line and " s " in line
    assert not (tmp_path / "e.mcap").exists()
