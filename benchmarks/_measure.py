"""Shared helpers of the benchmarks: run a job in a fresh subprocess and measure it.

Each job runs in its own ``python`` process so that its peak resident memory is its own
(``VmHWM`` of ``/proc/self/status``: unlike ``ru_maxrss`` it is not inherited from the
parent across fork/exec); the process reports its resident memory right after its imports
too, so the job's own peak is ``peak - after_imports``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

#: Single-threaded BLAS/FFT so that runs are comparable on a shared 2-core machine.
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
       "MKL_NUM_THREADS": "1"}

_WRAPPER = """
import json, sys, time
{imports}
def _status_mib(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
base = _status_mib("VmRSS")
peak0 = _status_mib("VmHWM")
w, c = time.perf_counter(), time.process_time()
{body}
wall, cpu = time.perf_counter() - w, time.process_time() - c
peak = _status_mib("VmHWM")
print(json.dumps({{"wall_s": wall, "cpu_s": cpu, "rss_after_imports_mib": base,
                  "peak_rss_mib": peak, "job_peak_mib": peak - max(base, 0),
                  "peak_before_job_mib": peak0, "result": globals().get("RESULT")}}))
"""


def run_job(imports: str, body: str, repeat: int = 3) -> dict:
    """Run ``body`` (after ``imports``) in fresh processes; best wall time of ``repeat``,
    with the peak memory of that run."""
    code = _WRAPPER.format(imports=textwrap.dedent(imports),
                           body=textwrap.dedent(body))
    best = None
    for _ in range(repeat):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=ENV, check=False)
        if out.returncode != 0:
            raise RuntimeError(out.stderr[-2000:])
        res = json.loads(out.stdout.strip().splitlines()[-1])
        if best is None or res["wall_s"] < best["wall_s"]:
            best = res
    best["repeats"] = repeat
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in best.items()}


def machine() -> dict:
    """What the numbers were measured on."""
    import platform

    return {"cpus": os.cpu_count(), "python": platform.python_version(),
            "machine": platform.machine(), "load_avg_1min": round(os.getloadavg()[0], 2)}


#: Spawns its arguments as a command (stdout to /dev/null, stderr inherited), waits for
#: it and prints ``exit-code wall-s cpu-s maxrss-KiB`` of that child alone (``wait4``).
#: Run as ``python -S`` so that its own peak memory, the floor of the child's ``ru_maxrss``,
#: stays small.
_LAUNCHER = """
import os, sys, time
t = time.perf_counter()
pid = os.posix_spawnp(sys.argv[1], sys.argv[1:], os.environ,
                      file_actions=[(os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0)])
_, status, ru = os.wait4(pid, 0)
wall = time.perf_counter() - t
print(os.waitstatus_to_exitcode(status), wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss)
"""


def run_processes(commands: dict[str, list[str]], repeat: int = 5, env: dict | None = None,
                  cwd: str | None = None) -> dict:
    """Whole processes, measured side by side: the commands of ``commands`` run in turn
    (``repeat`` rounds, so each sees the same machine load), each timed from its spawn to
    its exit, with its own peak resident memory.

    Each command is spawned by a small launcher process (:data:`_LAUNCHER`), not by this
    one: Linux carries the spawning process's peak resident memory over into the child's
    ``ru_maxrss`` (the high-water mark of the address space it was forked from survives
    ``exec``), so a child of a large benchmark process would report at least that
    process's peak. The launcher's own peak (about 8 MiB, less than any Python process)
    is the floor of the figure.

    Returns ``{name: {"wall_s": median, "wall_min_s", "wall_max_s", "cpu_s": median
    (user + system of the process, less sensitive to the machine's load than the wall
    time), "peak_rss_mib": median, "runs": repeat}}``; a command that fails raises
    RuntimeError with its stderr.
    """
    import statistics
    import tempfile

    runs: dict[str, list[tuple[float, float, float]]] = {k: [] for k in commands}
    for _ in range(repeat):
        for name, cmd in commands.items():
            with tempfile.TemporaryFile() as errf:
                proc = subprocess.run([sys.executable, "-S", "-c", _LAUNCHER, *cmd],
                                      stdout=subprocess.PIPE, stderr=errf, env=env or ENV,
                                      cwd=cwd, check=False)
                fields = proc.stdout.decode().split()
                if proc.returncode != 0 or len(fields) != 4 or fields[0] != "0":
                    errf.seek(0)
                    raise RuntimeError(f"{name}: exit {fields[0] if fields else '?'}: "
                                       f"{errf.read().decode(errors='replace')[-2000:]}")
            wall, cpu, maxrss_kib = float(fields[1]), float(fields[2]), int(fields[3])
            runs[name].append((wall, maxrss_kib / 1024, cpu))
    out = {}
    for name, rs in runs.items():
        walls = [w for w, _, _ in rs]
        out[name] = {"wall_s": round(statistics.median(walls), 4),
                     "wall_min_s": round(min(walls), 4), "wall_max_s": round(max(walls), 4),
                     "cpu_s": round(statistics.median(c for _, _, c in rs), 4),
                     "peak_rss_mib": round(statistics.median(m for _, m, _ in rs), 1),
                     "runs": repeat}
    return out
