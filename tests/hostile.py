"""Hostile cases in a subprocess under resource limits: a bomb or a hang fails the test
instead of taking the machine.

Every case runs in a child process with an address-space limit (``RLIMIT_AS``, default
:data:`MEM_LIMIT`) and a wall-clock timeout; an optional file-size limit
(``RLIMIT_FSIZE``, with ``SIGXFSZ`` ignored so that a write past it fails with ``EFBIG``)
stands in for a full disk. On timeout the child's whole process group is killed.

- :func:`run_cli`: one ``cubli-sysid`` command (``python -m cubli_sysid ...``).
- :func:`run_batch`: many jobs in one child (imports paid once), each under its own alarm
  timeout: ``{"cli": [args]}`` runs the command line in-process, ``{"call": "module:func",
  "args": [...]}`` calls a function and records whether it returned, raised a CubliError
  (with its message) or raised anything else (with the traceback).
- :func:`limits_in_process`: the same limits around code run in the test process itself
  (a soft ``RLIMIT_AS`` above its current size and an alarm), for in-process cases.
- :func:`assert_refused`, :func:`assert_clean`: the CLI contract (exit 2 with one line and
  no traceback; never a timeout, a crash or an internal error).

Run as a script (``python hostile.py JOBS.json``) it is the batch worker.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

#: Address-space limit of a hostile case [bytes]. A command on the test files needs under
#: 0.6 GB of address space (numpy, scipy, h5py and matplotlib loaded); a bomb needs more.
MEM_LIMIT = 1536 * 2**20

#: Wall-clock limit of one hostile command [s] (a normal one takes 1 to 5 s).
TIMEOUT = 90.0

#: Alarm limit of one job inside :func:`run_batch` [s].
JOB_TIMEOUT = 30.0

_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
        "MPLBACKEND": "Agg", "PYTHONDONTWRITEBYTECODE": "1"}


@dataclass
class Outcome:
    """What a limited child process did."""

    code: int | None
    stdout: str
    stderr: str
    timed_out: bool = False
    seconds: float = 0.0
    argv: list[str] = field(default_factory=list)

    @property
    def killed_by(self) -> int | None:
        """The signal that ended the child (a crash: SIGSEGV, SIGKILL...), else None."""
        return -self.code if self.code is not None and self.code < 0 else None

    def __str__(self) -> str:
        return (f"argv={self.argv} code={self.code} timed_out={self.timed_out} "
                f"t={self.seconds:.1f}s\nstdout: {self.stdout[-2000:]}\n"
                f"stderr: {self.stderr[-4000:]}")


def _limiter(mem: int | None, fsize: int | None):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        if mem is not None:
            resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
        if fsize is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # kept across exec
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    return apply


def run_limited(argv: list[str], cwd: str | os.PathLike | None = None,
                timeout: float = TIMEOUT, mem: int | None = MEM_LIMIT,
                fsize: int | None = None, env: dict | None = None) -> Outcome:
    """Run ``argv`` in a child under the limits; never raises for the child's failure."""
    full_env = {**os.environ, **_ENV, **(env or {})}
    full_env.pop("CUBLI_SYSID_DEBUG", None)
    t0 = time.monotonic()
    p = subprocess.Popen([str(a) for a in argv], cwd=cwd, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                         preexec_fn=_limiter(mem, fsize), start_new_session=True,
                         env=full_env)
    timed_out = False
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
    return Outcome(p.returncode, out.decode("utf-8", "replace"),
                   err.decode("utf-8", "replace"), timed_out, time.monotonic() - t0,
                   [str(a) for a in argv])


def run_cli(*args, cwd: str | os.PathLike | None = None, **limits) -> Outcome:
    """``cubli-sysid ARGS`` in a limited child (see :func:`run_limited` for ``limits``)."""
    return run_limited([sys.executable, "-m", "cubli_sysid", *map(str, args)], cwd=cwd,
                       **limits)


def run_batch(jobs: list[dict], cwd: str | os.PathLike | None = None,
              job_timeout: float = JOB_TIMEOUT, timeout: float | None = None,
              **limits) -> list[dict]:
    """Run ``jobs`` in one limited child; one result dict per job, in order.

    Each result has ``status`` ("exit" for a CLI job, "ok", "refused" (CubliError) or
    "error" for a call, "timeout" when the job's alarm fired), and ``code``, ``stdout``,
    ``stderr`` (CLI) or ``message`` (calls; the traceback for "error").

    Raises
    ------
    AssertionError
        If the child itself timed out, crashed or did not report every job.
    """
    with tempfile.TemporaryDirectory() as d:
        spec, result = Path(d) / "jobs.json", Path(d) / "results.json"
        spec.write_text(json.dumps({"jobs": jobs, "job_timeout": job_timeout,
                                    "results": str(result)}))
        total = timeout if timeout is not None else 60 + job_timeout * len(jobs)
        o = run_limited([sys.executable, __file__, spec], cwd=cwd, timeout=total, **limits)
        assert not o.timed_out and o.code == 0 and result.exists(), str(o)
        out = json.loads(result.read_text())
    assert len(out) == len(jobs), (len(out), len(jobs))
    return out


@contextlib.contextmanager
def limits_in_process(extra_mem: int = 2 * 2**30, timeout: float = TIMEOUT):
    """The limits for code run in this process (the in-process CLI runner of the tests):
    address space at most ``extra_mem`` above what the process uses now (soft
    ``RLIMIT_AS``, restored afterwards), and :class:`JobTimeout` after ``timeout`` s (in
    the main thread; elsewhere only the memory limit applies)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/status") as fh:
        vm = next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("VmSize:"))
    limit = vm + extra_mem if hard == resource.RLIM_INFINITY else min(vm + extra_mem, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    main = threading.current_thread() is threading.main_thread()
    if main:
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        yield
    finally:
        if main:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def stderr_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def assert_refused(o: Outcome | dict, *words: str) -> str:
    """Exit 2 with exactly one line ``cubli-sysid: error: ...`` holding every word, and no
    traceback; returns the line."""
    code, err = (o["code"], o["stderr"]) if isinstance(o, dict) else (o.code, o.stderr)
    assert not (isinstance(o, Outcome) and o.timed_out), str(o)
    assert code == 2, str(o)
    assert "Traceback" not in err, str(o)
    lines = stderr_lines(err)
    errors = [ln for ln in lines if not ln.startswith("warning: ")]
    assert len(errors) == 1, str(o)
    line = errors[0]
    assert line.startswith("cubli-sysid: error: "), str(o)
    for w in words:
        assert w in line, (w, line)
    return line


def assert_clean(o: Outcome | dict) -> None:
    """Success or a clean refusal: no timeout, no crash, no traceback, no internal error,
    every stderr line an error line or a one-line warning."""
    if isinstance(o, Outcome):
        assert not o.timed_out and o.killed_by is None, str(o)
        code, err = o.code, o.stderr
    else:
        assert o["status"] == "exit", o
        code, err = o["code"], o["stderr"]
    assert code in (0, 2), str(o)
    assert "Traceback" not in err and "internal error" not in err, str(o)
    for ln in stderr_lines(err):
        assert ln.startswith(("cubli-sysid: error: ", "warning: ")), (ln, str(o))
    if code == 2:
        assert_refused(o)


# --------------------------------------------------------------------------- the worker


class JobTimeout(BaseException):
    """The alarm of one job (a BaseException: the CLI's handlers do not swallow it)."""


def _alarm(signum, frame):  # noqa: ANN001
    raise JobTimeout


def _run_cli_job(args: list[str]) -> dict:
    import io
    from contextlib import redirect_stderr, redirect_stdout

    from cubli_sysid.cli._common import err, out, state
    from cubli_sysid.cli.main import main

    so, se = io.StringIO(), io.StringIO()
    old = out.file, err.file
    out.file, err.file = so, se
    state["debug"] = False
    code = 0
    try:
        with redirect_stdout(so), redirect_stderr(se):
            main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        out.file, err.file = old
    return {"status": "exit", "code": code, "stdout": so.getvalue(), "stderr": se.getvalue()}


def _run_call_job(target: str, args: list) -> dict:
    import importlib
    import traceback
    import warnings

    from cubli_sysid.errors import CubliError

    module, name = target.split(":")
    func = getattr(importlib.import_module(module), name)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            func(*args)
    except CubliError as exc:
        return {"status": "refused", "message": str(exc)}
    except JobTimeout:
        raise
    except BaseException as exc:  # noqa: BLE001 - the point is to record it
        return {"status": "error", "message": "".join(
            traceback.format_exception(type(exc), exc, exc.__traceback__))}
    return {"status": "ok", "message": ""}


def _worker(spec_path: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    signal.signal(signal.SIGALRM, _alarm)
    results = []
    for job in spec["jobs"]:
        t0 = time.monotonic()
        signal.setitimer(signal.ITIMER_REAL, spec["job_timeout"])
        try:
            res = (_run_cli_job(job["cli"]) if "cli" in job
                   else _run_call_job(job["call"], job.get("args", [])))
        except JobTimeout:
            res = {"status": "timeout", "code": None, "stdout": "", "stderr": "",
                   "message": f"no result after {spec['job_timeout']} s"}
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        res["seconds"] = time.monotonic() - t0
        results.append(res)
    Path(spec["results"]).write_text(json.dumps(results))


if __name__ == "__main__":
    _worker(sys.argv[1])
