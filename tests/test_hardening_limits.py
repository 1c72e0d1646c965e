"""Hardening (issue 15): the red-team cases as tests, run under resource limits.

Every hostile command runs in a child process with an address-space limit and a timeout
(:mod:`hostile`), so a memory bomb or a hang fails the test instead of the machine. Each
case checks the contract: exit code 2 with one line naming what is wrong, no traceback,
no hang, no partial output (neither the output nor a ``.part`` temporary is left), or a
clean success.

The files are small: a random-odd design (fs 50 Hz, N = 50, 9 lines, R = 2, 2 transient
+ P = 4 periods), one simulated experiment, its FRF and fit.
"""

from __future__ import annotations

import errno
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import run_cli
from hostile import (
    MEM_LIMIT,
    _limiter,
    assert_clean,
    assert_refused,
    limits_in_process,
    run_batch,
)

from cubli_sysid.edge.params import NOMINAL, PLAUSIBLE
from cubli_sysid.edge.simulation import simulate_edge
from cubli_sysid.errors import CubliWarning
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.io.hdf5 import write_design, write_experiment
from cubli_sysid.io.params import write_params

SIGNALS = ("r", "u", "theta_h", "omega_h", "omega_w")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """design.h5, exp.h5, frf.h5, fit.json (and the objects)."""
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.fit import run_fit

    d = tmp_path_factory.mktemp("limits")
    design = design_multisine(fs=50, f_min=1, f_max=10, df=1, realizations=2, periods=4,
                              transient_periods=2, lines="random-odd", seed=2)
    write_design(d / "design.h5", design)
    res = simulate_edge(design, seed=3)
    write_experiment(d / "exp.h5", res.experiment)
    with warnings.catch_warnings():  # the short design's residual transient
        warnings.simplefilter("ignore", CubliWarning)
        estimate_logs([d / "exp.h5"], output=d / "frf.h5")
    run_fit(d / "frf.h5", d / "fit.json", n_starts=1)
    return {"dir": d, "design": design, "sim": res}


@pytest.fixture
def cli():
    """The in-process command-line runner (for the cases that patch a library call),
    each call under an address-space limit and a timeout."""
    def limited(*args):
        with limits_in_process():
            return run_cli(*args)
    return limited


@pytest.fixture
def work(base, tmp_path):
    for name in ("design.h5", "exp.h5", "frf.h5", "fit.json"):
        shutil.copy(base["dir"] / name, tmp_path / name)
    return tmp_path


def leftovers(d: Path) -> list[str]:
    """Temporary files left in ``d``."""
    return sorted(p.name for p in d.iterdir() if p.name.endswith(".part"))


def check_batch(work: Path, jobs: list[dict], outputs: list[str | None], **limits):
    """Run the CLI jobs (``{"cli": [...]}``) in one limited child; every one must be
    clean, a refused one must leave its output absent; no temporary anywhere."""
    before = {p.name for p in work.iterdir()}
    res = run_batch(jobs, cwd=work, **limits)
    for job, r, out in zip(jobs, res, outputs, strict=True):
        assert r["status"] == "exit", (job, r)
        assert_clean(r)
        if r["code"] == 2 and out is not None:
            assert out in before or not os.path.lexists(work / out), (job, r)
    assert leftovers(work) == []
    return res


# --------------------------------------------------------------------------- 3: FRF bomb


def bomb_frf(src: Path, dst: Path, F: int, N: int | None = None, R: int = 1, P: int = 1,
             outputs: tuple[str, ...] = ("theta_h",)) -> Path:
    """An FRF file whose /frf datasets are F lines of chunked fill values (a few kB)."""
    with h5py.File(src, "r") as s, h5py.File(dst, "w") as fh:
        for k, v in s.attrs.items():
            fh.attrs[k] = v
        g = fh.create_group("frf")
        for k, v in s["frf"].attrs.items():
            g.attrs[k] = v
        g.attrs["outputs"] = np.array(outputs, dtype=h5py.string_dtype())
        g.attrs["realizations"], g.attrs["periods"] = R, P
        if N is not None:
            g.attrs["samples_per_period"] = N
        ny, nu = len(outputs), 1
        n = ny * nu
        shapes = {"f": ((F,), "f8"), "lines": ((F,), "i8"), "G": ((ny, nu, F), "c16"),
                  "Y_R": ((ny, nu, F), "c16"), "var_total": ((ny, nu, F), "f8"),
                  "var_noise": ((ny, nu, F), "f8"), "cov_total": ((F, n, n), "c16"),
                  "cov_noise": ((F, n, n), "c16"), "U_R": ((nu, nu, F), "c16")}
        for name, (shape, dt) in shapes.items():
            chunks = tuple(min(s, 2**18) for s in shape)
            g.create_dataset(name, shape=shape, dtype=dt, chunks=chunks, compression="gzip")
    return dst


def test_frf_memory_bomb_refused_before_reading(work):
    cases = {
        "b1.h5": dict(F=2**26),  # the red team's file: 2**26 lines, N = 50
        "b2.h5": dict(F=2**26, N=2**28),  # N made to fit: R P N over the bound
        "b3.h5": dict(F=2**23 - 1, N=2**24, outputs=("theta_h", "omega_h", "omega_w")),
    }
    for name, kw in cases.items():
        bomb_frf(work / "frf.h5", work / name, **kw)
        assert (work / name).stat().st_size < 200_000
    jobs, outs, words = [], [], []
    for name, w in (("b1.h5", "67108864 lines"), ("b2.h5", "R P N"), ("b3.h5", "MiB")):
        jobs += [{"cli": ["fit", name, "-o", f"{name}.json"]},
                 {"cli": ["report", name, "-o", f"{name}.html"]}]
        outs += [f"{name}.json", f"{name}.html"]
        words += [w, w]
    res = check_batch(work, jobs, outs)
    for r, w in zip(res, words, strict=True):
        assert_refused(r, w)


def fill_datasets(path: Path, group: str, n: int) -> None:
    """Add the five signals as ``n`` chunked fill values to ``group`` of ``path``."""
    with h5py.File(path, "r+") as fh:
        g = fh.require_group(group)
        for s in SIGNALS:
            if s in g:
                del g[s]
            g.create_dataset(s, shape=(n,), dtype="f8", chunks=(2**18,), compression="gzip")


def test_other_memory_bombs_refused_before_reading(work):
    """The same trick in an experiment file (extra realizations), in the time view of an
    FRF file and in a design's attributes."""
    shutil.copy(work / "exp.h5", work / "eb.h5")
    for k in range(2, 10):
        fill_datasets(work / "eb.h5", f"realizations/{k}", 2**26)
    shutil.copy(work / "frf.h5", work / "fb.h5")
    fill_datasets(work / "fb.h5", "realizations/0", 2**26)
    shutil.copy(work / "design.h5", work / "db.h5")
    with h5py.File(work / "db.h5", "r+") as fh:
        fh["design"].attrs["periods"] = 2**40
    for name in ("eb.h5", "fb.h5", "db.h5"):
        assert (work / name).stat().st_size < 200_000
    jobs = [{"cli": ["report", "frf.h5", "--experiment", "eb.h5", "-o", "r1.html"]},
            {"cli": ["estimate", "eb.h5", "-o", "e1.h5"]},
            {"cli": ["report", "fb.h5", "-o", "r2.html"]},
            {"cli": ["simulate", "db.h5", "-o", "s1.h5"]},
            {"cli": ["estimate", "exp.h5", "--design", "db.h5", "-o", "e2.h5"]}]
    res = check_batch(work, jobs, ["r1.html", "e1.h5", "r2.html", "s1.h5", "e2.h5"])
    for r in res[:2]:
        assert_refused(r, "eb.h5", "samples in all")
    assert_refused(res[2], "fb.h5", "more than this tool reads")
    for r in res[3:]:
        assert_refused(r, "db.h5", "R N (P_t + P)")


def test_memory_error_is_one_line(cli, work, monkeypatch):
    import cubli_sysid.io.frf_file as frf_file

    def no_memory(*a, **k):
        raise MemoryError

    monkeypatch.setattr(frf_file, "read_array", no_memory)
    r = cli("fit", work / "frf.h5", "-o", work / "m.json")
    assert_refused(r, "out of memory")
    assert not (work / "m.json").exists() and leftovers(work) == []


# --------------------------------------------------------------------------- 4: disk full


def test_file_size_limit_makes_every_writer_fail_cleanly(work):
    """RLIMIT_FSIZE (SIGXFSZ ignored): every write past 4 kB fails with EFBIG, as on a
    full disk. Every command says so in one line and leaves nothing."""
    jobs = [
        {"cli": ["design", "-o", "d2.h5"]},
        {"cli": ["simulate", "design.h5", "-o", "s.h5"]},
        {"cli": ["simulate", "design.h5", "-o", "s.mcap"]},
        {"cli": ["estimate", "exp.h5", "-o", "f2.h5"]},
        {"cli": ["fit", "frf.h5", "-o", "f2.json", "--starts", "1"]},
        {"cli": ["report", "frf.h5", "-o", "r.html"]},
        {"cli": ["simulate", "--mode", "corner", "-o", "c.h5", "--mcap", "c.mcap",
                 "--duration", "1"]},
    ]
    outs = ["d2.h5", "s.h5", "s.mcap", "f2.h5", "f2.json", "r.html", "c.h5"]
    res = check_batch(work, jobs, outs, fsize=4096)
    for r in res:
        assert_refused(r, "cannot write", "File too large", "nothing was written")
    assert not (work / "c.mcap").exists()


def test_no_space_left_while_writing_hdf5(cli, work, monkeypatch):
    """ENOSPC from the write of an HDF5 file's bytes: one line, exit 2, nothing left."""
    real = os.write

    def full(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".part"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(os, "write", full)
    for args, out in ((("simulate", work / "design.h5", "-o", work / "s.h5"), "s.h5"),
                      (("estimate", work / "exp.h5", "-o", work / "f2.h5"), "f2.h5"),
                      (("design", "-o", work / "d2.h5"), "d2.h5"),
                      (("export", work / "frf.h5", "-o", work / "g.mat", "--to", "mat73"),
                       "g.mat")):
        assert_refused(cli(*args), "cannot write output", out, "No space left on device")
        assert not (work / out).exists()
    assert leftovers(work) == []


# --------------------------------------------------------------------------- 5: signals

SLOW_RENAME = """
import os, sys, time
real = os.replace
def slow(a, b):
    print("READY", flush=True)
    time.sleep(60)
    real(a, b)
os.replace = slow
from cubli_sysid.cli.main import main
main(sys.argv[1:])
"""


def _wait_ready(p: subprocess.Popen, deadline: float) -> bool:
    while time.monotonic() < deadline:
        r, _, _ = select.select([p.stdout], [], [], 0.5)
        if r:
            line = p.stdout.readline()
            if not line:
                return False
            if b"READY" in line:
                return True
        elif p.poll() is not None:
            return False
    return False


def test_sigterm_and_sighup_leave_no_partial_output(work):
    """Stopped while a file is complete but not yet renamed into place (the last moment
    a partial output could be left): exit 128 + signal, one line, nothing left."""
    script = work / "slow_rename.py"
    script.write_text(SLOW_RENAME)
    cases = [
        (signal.SIGTERM, ["simulate", "design.h5", "-o", "s.h5"], ["s.h5"]),
        (signal.SIGHUP, ["fit", "frf.h5", "-o", "f2.json", "--params-out", "p.toml",
                         "--starts", "1"], ["f2.json", "p.toml"]),
        (signal.SIGTERM, ["design", "-o", "d2.h5", "--export", "csv"], ["d2.h5"]),
        (signal.SIGHUP, ["simulate", "design.h5", "-o", "s.mcap"], ["s.mcap"]),
    ]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    procs = [subprocess.Popen([sys.executable, str(script), *args], cwd=work,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                              preexec_fn=_limiter(MEM_LIMIT, None), start_new_session=True)
             for _, args, _ in cases]
    try:
        deadline = time.monotonic() + 90
        for (sig, args, _), p in zip(cases, procs, strict=True):
            assert _wait_ready(p, deadline), (args, p.stderr.read().decode())
            assert leftovers(work), "the temporary file exists while writing"
            p.send_signal(sig)
        for (sig, args, outs), p in zip(cases, procs, strict=True):
            _, err = p.communicate(timeout=30)
            err = err.decode()
            assert p.returncode == 128 + sig, (args, p.returncode, err)
            assert err.strip() == (f"cubli-sysid: terminated by {signal.Signals(sig).name}; "
                                   "no partial output was left"), err
            for o in outs:
                assert not (work / o).exists(), (args, o)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    assert leftovers(work) == []
    assert not list(work.glob("d2_r*.csv"))


# --------------------------------------------------------------------------- 6: two outputs


def test_fit_writes_both_outputs_or_neither(cli, work, monkeypatch):
    real = Path.write_text

    def failing(self, *a, **k):
        if ".toml" in self.name:  # the second output fails (disk full)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", failing)
    r = cli("fit", work / "frf.h5", "-o", work / "f2.json", "--params-out", work / "p.toml",
            "--starts", "1")
    assert_refused(r, "No space left on device", "nothing was written")
    assert not (work / "f2.json").exists() and not (work / "p.toml").exists()
    assert leftovers(work) == []
    monkeypatch.undo()
    r = cli("fit", work / "frf.h5", "-o", work / "f2.json", "--params-out", work / "p.toml",
            "--starts", "1")
    assert r.code == 0 and (work / "f2.json").exists() and (work / "p.toml").exists()


def test_corner_simulate_writes_both_logs_or_neither(cli, work, monkeypatch):
    import cubli_sysid.workflows.simulate as wsim

    def half_then_full(path, res, force=False):
        Path(path).write_bytes(b"\x89MCAP0\r\n partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(wsim, "write_corner_mcap", half_then_full)
    r = cli("simulate", "--mode", "corner", "-o", work / "c.h5", "--mcap", work / "c.mcap",
            "--duration", "1")
    assert_refused(r, "No space left on device", "nothing was written")
    assert not (work / "c.h5").exists() and not (work / "c.mcap").exists()
    assert leftovers(work) == []


# --------------------------------------------------------------------------- 7: FIFO


def test_fifo_or_device_as_an_input_is_refused_without_blocking(work):
    os.mkfifo(work / "pipe.mcap")
    os.mkfifo(work / "pipe.h5")
    jobs = [
        {"cli": ["inspect", "pipe.mcap"]},
        {"cli": ["estimate", "pipe.mcap", "--design", "design.h5", "-o", "o1.h5"]},
        {"cli": ["estimate", "pipe.h5", "-o", "o2.h5"]},
        {"cli": ["estimate", "exp.h5", "--design", "pipe.h5", "-o", "o3.h5"]},
        {"cli": ["estimate", "exp.h5", "--channels", "pipe.mcap", "-o", "o4.h5"]},
        {"cli": ["fit", "pipe.h5", "-o", "o5.json"]},
        {"cli": ["fit", "frf.h5", "-o", "o6.json", "--params", "pipe.mcap"]},
        {"cli": ["report", "pipe.h5", "-o", "o7.html"]},
        {"cli": ["report", "frf.h5", "pipe.mcap", "-o", "o8.html"]},
        {"cli": ["simulate", "pipe.h5", "-o", "o9.h5"]},
        {"cli": ["inspect", "/dev/zero"]},
        {"cli": ["estimate", "/dev/zero", "--design", "design.h5", "-o", "o10.h5"]},
    ]
    outs = [None, "o1.h5", "o2.h5", "o3.h5", "o4.h5", "o5.json", "o6.json", "o7.html",
            "o8.html", "o9.h5", None, "o10.h5"]
    # a FIFO as an output is not replaced, even with --force
    jobs.append({"cli": ["estimate", "exp.h5", "-o", "pipe.h5", "--force"]})
    outs.append(None)
    res = check_batch(work, jobs, outs, job_timeout=20)
    for r in res[:-3]:
        assert_refused(r, "pipe.", "FIFO", "not a regular file")
    for r in res[-3:-1]:
        assert_refused(r, "/dev/zero", "character device")
    assert_refused(res[-1], "pipe.h5", "not a regular file")
    assert (work / "pipe.h5").is_fifo()


# --------------------------------------------------------------------------- 8: seeds


def test_seeds_are_bounded_and_exact(work):
    big = str(2**64)
    exact = 2**53 + 1  # not a float: 9007199254740993.0 is 9007199254740992
    # design files whose seed attribute is not an exact 64-bit integer
    bad = {"f.h5": 1.5, "u.h5": np.uint64(2**64 - 1), "t.h5": "12", "n.h5": -3}
    for name, v in bad.items():
        shutil.copy(work / "design.h5", work / name)
        with h5py.File(work / name, "r+") as fh:
            fh["design"].attrs["seed"] = v
    jobs = [
        {"cli": ["design", "-o", "s1.h5", "--seed", big]},
        {"cli": ["design", "-o", "s2.h5", "--seed", str(2**63)]},
        {"cli": ["design", "-o", "s3.h5", "--seed", "-1"]},
        {"cli": ["simulate", "design.h5", "-o", "s4.h5", "--seed", big]},
        {"cli": ["simulate", "--mode", "corner", "-o", "s5.h5", "--seed", big]},
        {"cli": ["demo", "-o", "demo", "--fast", "--seed", str(2**63 - 1)]},
        {"cli": ["design", "-o", "ok.h5", "--seed", str(exact), "--df", "1", "--f-min", "1",
                 "--realizations", "2", "--periods", "2"]},
        {"cli": ["simulate", "ok.h5", "-o", "ok-sim.h5", "--seed", str(2**63 - 1)]},
    ] + [{"cli": ["simulate", n, "-o", f"x{n}"]} for n in bad]
    res = check_batch(work, jobs, ["s1.h5", "s2.h5", "s3.h5", "s4.h5", "s5.h5", None,
                                   "ok.h5", "ok-sim.h5"] + [f"x{n}" for n in bad])
    for r in res[8:]:
        assert_refused(r, "/design", "'seed'")
    for r in res[:6]:
        assert_refused(r, "--seed")
    assert "9223372036854775807" in res[0]["stderr"]
    assert not (work / "demo").exists() or not any((work / "demo").iterdir())
    assert res[6]["code"] == 0 and res[7]["code"] == 0, res[6:]
    with h5py.File(work / "ok-sim.h5", "r") as fh:
        seed = fh["design"].attrs["seed"]
        assert seed.dtype == np.int64 and int(seed) == exact
        assert json.loads(fh.attrs["metadata"])["seed"] == 2**63 - 1
    from cubli_sysid.io.hdf5 import read_design

    assert read_design(work / "ok-sim.h5").seed == exact


# --------------------------------------------------------------------------- 9: JSON types


def test_json_of_the_wrong_type_inside_files(work):
    def set_attr(src, dst, group, name, value):
        shutil.copy(work / src, work / dst)
        with h5py.File(work / dst, "r+") as fh:
            fh[group].attrs[name] = value

    set_attr("frf.h5", "q-list.h5", "frf", "quality", "[]")
    set_attr("frf.h5", "q-bad.h5", "frf", "quality", "{not json")
    set_attr("exp.h5", "m-list.h5", "/", "metadata", "[1]")
    set_attr("exp.h5", "m-deep.h5", "/", "metadata", '{"a":' * 100 + "1" + "}" * 100)
    fit = json.loads((work / "fit.json").read_text())
    fields = {"outputs": 5, "lines": ["a"], "validation": [1], "warnings": 5,
              "uncertainty": {"dof": "x", "t95": 1.96}, "correlation": {"names": [1]}}
    for key, value in fields.items():
        (work / f"fit-{key}.json").write_text(json.dumps({**fit, key: value}))
    (work / "fit-nan.json").write_text(json.dumps(fit).replace('"cost": ', '"cost": NaN, "x":'))
    jobs = [{"cli": ["report", "q-list.h5", "-o", "r1.html"]},
            {"cli": ["report", "q-bad.h5", "-o", "r2.html"]},
            {"cli": ["fit", "q-list.h5", "-o", "r3.json"]},
            {"cli": ["estimate", "m-list.h5", "-o", "r4.h5"]},
            {"cli": ["report", "frf.h5", "--experiment", "m-list.h5", "-o", "r5.html"]},
            {"cli": ["estimate", "m-deep.h5", "-o", "r6.h5"]}]
    words = [("q-list.h5", "'quality'", "JSON object"), ("q-bad.h5", "'quality'", "not valid"),
             ("q-list.h5", "'quality'"), ("m-list.h5", "'metadata'", "JSON object"),
             ("m-list.h5", "'metadata'"), ("m-deep.h5", "'metadata'", "deeper")]
    outs = ["r1.html", "r2.html", "r3.json", "r4.h5", "r5.html", "r6.h5"]
    for key in [*fields, "nan"]:
        jobs.append({"cli": ["report", "frf.h5", f"fit-{key}.json", "-o", f"r-{key}.html"]})
        outs.append(f"r-{key}.html")
        words.append((f"fit-{key}.json", key if key != "nan" else "NaN"))
    res = check_batch(work, jobs, outs)
    for r, w in zip(res, words, strict=True):
        assert_refused(r, *w)


# --------------------------------------------------------------------------- 10: parameters


def params_file(d: Path, name: str, **values) -> str:
    text = "[parameters]\n" + "".join(f"{k} = {v!r}\n" for k, v in values.items())
    (d / name).write_text(text)
    return name


def test_implausible_parameters_are_refused_by_name(work):
    cases = [
        (("simulate", "design.h5", "-o", "s1.h5", "--params",
          params_file(work, "tw.toml", Theta_w=1e-300)), ("tw.toml", "Theta_w", "plausible")),
        (("simulate", "design.h5", "-o", "s2.h5", "--params",
          params_file(work, "th.toml", Theta=1e300)), ("th.toml", "Theta", "plausible")),
        (("simulate", "design.h5", "-o", "s3.h5", "--controller-params", "tw.toml"),
         ("tw.toml", "Theta_w")),
        (("simulate", "design.h5", "-o", "s4.h5", "--params",
          params_file(work, "stiff.toml", C_w=1.0, Theta_w=1e-8)), ("Theta_w / C_w",)),
        (("fit", "frf.h5", "-o", "f1.json", "--fix", "l_h=1e6"), ("--fix", "l_h")),
        (("fit", "frf.h5", "-o", "f2.json", "--params", "tw.toml"), ("tw.toml", "Theta_w")),
        (("fit", "frf.h5", "-o", "f3.json", "--fix", "K_m=-1"), ("--fix", "K_m")),
    ]
    (work / "c3d.toml").write_text("[parameters]\nK_m = 1e300\n")
    cases.append((("simulate", "--mode", "corner", "-o", "c.h5", "--params", "c3d.toml"),
                  ("c3d.toml", "K_m", "plausible")))
    res = check_batch(work, [{"cli": list(a)} for a, _ in cases],
                      [a[a.index("-o") + 1] for a, _ in cases], job_timeout=60)
    for r, (_, words) in zip(res, cases, strict=True):
        assert_refused(r, *words)


def test_parameters_at_the_plausible_limits_simulate_or_refuse_cleanly(work):
    """Each parameter at each end of its plausible range, plant and controller alike:
    the simulation runs or says why not, within the time limit (no hang, no traceback)."""
    jobs, outs = [], []
    for name, (lo, hi) in PLAUSIBLE.items():
        for i, v in enumerate((lo, hi)):
            try:
                p = NOMINAL.replace(**{name: v})
            except Exception:  # noqa: BLE001 - e.g. Theta below Theta_w: not a parameter set
                continue
            f = f"{name}-{i}.toml"
            write_params(work / f, p)
            jobs.append({"cli": ["simulate", "design.h5", "-o", f"{f}.h5", "--params", f,
                                 "--controller-params", f]})
            outs.append(f"{f}.h5")
    assert len(jobs) >= 20
    check_batch(work, jobs, outs, job_timeout=40)


def test_numerical_failures_are_one_line(cli, work, monkeypatch):
    import cubli_sysid.workflows.fit as wfit
    import cubli_sysid.workflows.simulate as wsim

    def singular(*a, **k):
        raise np.linalg.LinAlgError("SVD did not converge")

    def overflow(*a, **k):
        raise ValueError("array must not contain infs or NaNs")

    monkeypatch.setattr(wsim, "simulate_edge", singular)
    monkeypatch.setattr(wfit, "fit_frf", overflow)
    assert_refused(cli("simulate", work / "design.h5", "-o", work / "s.h5"),
                   "simulation failed numerically", "LinAlgError")
    assert_refused(cli("fit", work / "frf.h5", "-o", work / "f.json"),
                   "fit of frf.h5 failed numerically", "infs or NaNs")
    assert not (work / "s.h5").exists() and not (work / "f.json").exists()

    def bug(*a, **k):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(wfit, "fit_frf", bug)  # a programming error stays one
    r = cli("fit", work / "frf.h5", "-o", work / "f.json")
    assert r.code == 1 and "internal error" in r.stderr


# --------------------------------------------------------------------------- 11: OSErrors


def test_long_names_and_other_os_errors(work):
    name255 = "n" * 252 + ".h5"  # the longest legal name: its temporary must still fit
    name256 = "n" * 253 + ".h5"
    long_dir = "d" * 300
    jobs = [{"cli": ["design", "-o", name255, "--df", "1", "--f-min", "1",
                     "--realizations", "2", "--periods", "2"]},
            {"cli": ["design", "-o", name256]},
            {"cli": ["design", "-o", f"{long_dir}/x.h5"]},
            {"cli": ["estimate", "exp.h5", "-o", name256]},
            {"cli": ["fit", f"{long_dir}.h5", "-o", "f.json"]},
            {"cli": ["simulate", f"{long_dir}/d.h5", "-o", "s.h5"]},
            {"cli": ["demo", "-o", long_dir, "--fast"]}]
    res = check_batch(work, jobs, [name255, name256, None, name256, "f.json", "s.h5", None])
    assert res[0]["code"] == 0 and (work / name255).exists(), res[0]
    for r in res[1:]:
        assert_refused(r, "too long")


def test_read_only_file_system_and_io_errors(cli, work, monkeypatch):
    import tempfile

    import cubli_sysid.io.frf_file as frf_file

    def ro(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(os, "replace", ro)
    assert_refused(cli("fit", work / "frf.h5", "-o", work / "f.json", "--starts", "1"),
                   "Read-only file system", "nothing was written")
    monkeypatch.undo()
    monkeypatch.setattr(tempfile, "mkstemp", ro)
    assert_refused(cli("design", "-o", work / "d2.h5"), "not writable", "Read-only")
    monkeypatch.undo()

    def eio(*a, **k):
        raise OSError(errno.EIO, "Input/output error", str(work / "frf.h5"))

    monkeypatch.setattr(frf_file, "read_frf", eio)
    monkeypatch.setattr("cubli_sysid.workflows.report.collect_report", eio)
    assert_refused(cli("report", work / "frf.h5", "-o", work / "r.html"),
                   "Input/output error", "frf.h5")
    assert leftovers(work) == [] and not (work / "f.json").exists()


# --------------------------------------------------------------------------- 12: signals


def test_dead_or_overflowing_signal_refused_at_estimate(work, base):
    from test_hardening import json_log, series

    cases = {"dead": lambda x: 0 * x, "const": lambda x: 0 * x + 1.0,
             "huge": lambda x: x * 1e300, "big": lambda x: x * 1e160,
             "tiny": lambda x: x * 1e-300}
    for name, f in cases.items():
        shutil.copy(work / "exp.h5", work / f"{name}.h5")
        with h5py.File(work / f"{name}.h5", "r+") as fh:
            for k in fh["realizations"]:
                ds = fh[f"realizations/{k}/omega_w"]
                ds[...] = f(ds[()])
    sig = series(base["sim"].experiment)
    sig["omega_h"] = np.zeros_like(sig["omega_h"])
    json_log(work / "dead.mcap", sig)
    jobs = [{"cli": ["estimate", f"{n}.h5", "-o", f"frf-{n}.h5"]} for n in cases]
    jobs.append({"cli": ["estimate", "dead.mcap", "--design", "design.h5", "-o", "frf-m.h5"]})
    res = check_batch(work, jobs, [f"frf-{n}.h5" for n in cases] + ["frf-m.h5"])
    words = {"dead": "no response", "const": "no response", "huge": "too large",
             "big": "too large", "tiny": "zero total variance"}
    for r, n in zip(res[:-1], cases, strict=True):
        assert_refused(r, "signal omega_w", words[n])
    assert_refused(res[-1], "signal omega_h", "no response")
