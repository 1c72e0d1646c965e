"""`cubli-sysid simulate --mode corner`: the 3D simulator from the command line."""

from __future__ import annotations

import h5py
from mcap.reader import make_reader


def test_corner_mode_writes_hdf5_and_mcap_and_balances(cli, tmp_path):
    out, mc = tmp_path / "corner.h5", tmp_path / "corner.mcap"
    r = cli("simulate", "--mode", "corner", "-o", out, "--mcap", mc, "--duration", "4",
            "--offset-deg", "2,-1", "--seed", "3")
    assert r.code == 0, r.stderr
    assert "equilibrium" in r.stdout and "wrote" in r.stdout
    assert out.is_file() and mc.is_file()
    with h5py.File(out) as fh:
        names = set()
        fh.visit(names.add)
        assert any(n.endswith("u1") for n in names)
    with mc.open("rb") as fh:
        topics = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    assert topics  # a readable ROS 2 log with channels


def test_corner_mode_errors(cli, tmp_path):
    r = cli("simulate", "--mode", "corner", "-o", tmp_path / "c.mcap")
    assert r.code == 2 and "HDF5" in r.stderr and "Traceback" not in r.stderr
    r = cli("simulate", "--mode", "corner", "-o", tmp_path / "c.h5", "--offset-deg", "x")
    assert r.code == 2 and "--offset-deg" in r.stderr
    r = cli("simulate", "--mode", "sideways", "-o", tmp_path / "c.h5")
    assert r.code == 2 and "--mode" in r.stderr
    r = cli("simulate", "-o", tmp_path / "e.h5")
    assert r.code == 2 and "design" in r.stderr
    r = cli("simulate", "--mode", "corner", "-o", tmp_path / "c.h5", "--coulomb", "1e-3",
            "--delay", "0.01")
    assert r.code == 2 and "--coulomb, --delay only apply to --mode edge" in r.stderr
    r = cli("simulate", tmp_path / "d.h5", "-o", tmp_path / "e.h5", "--mcap", tmp_path / "e.mcap")
    assert r.code == 2 and "--mcap only applies to --mode corner" in r.stderr
    assert not list(tmp_path.iterdir())
