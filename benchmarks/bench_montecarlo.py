"""Benchmark: ``cubli-sysid montecarlo`` as a whole process (simulate, estimate, fit).

Run by hand: ``python benchmarks/bench_montecarlo.py [--runs 100] [--workers 2]
[--repeat 3]``; prints one JSON object.

Each repeat runs ``cubli-sysid montecarlo design.h5 -o study.h5 --runs N --workers W``
in a fresh process on the default design (``cubli-sysid design``, seed 0) and the true
plant of the validation page (``C_w = 0.07e-3``, ``Theta = 5.8e-3``, ``Theta_w =
0.52e-3``, ``l_h = 0.08``, no Coulomb friction), the fit's defaults (4 starts). The time
is the whole process, from start to exit: interpreter start, imports, the Dask local
cluster's start and stop, the runs and the file. It also reports the CPU time of the
process and its children (the workers), the runs per second of the study itself (from
the command's own report), the machine's load average before and after and the UTC time,
because the machine is shared. Every repeat's study file must have the same bytes.
Target (issue 20): 100 runs in <= 30 s on 2 cores.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine  # noqa: E402

TRUE = """[parameters]
C_w = 0.07e-3
Theta = 5.8e-3
Theta_w = 0.52e-3
l_h = 0.08
C_c = 0.0
"""


def run_once(tmp: Path, runs: int, workers: int, k: int) -> dict:
    """One whole ``cubli-sysid montecarlo`` process."""
    out = tmp / f"study{k}.h5"
    cmd = [sys.executable, "-m", "cubli_sysid", "montecarlo", str(tmp / "design.h5"), "-o",
           str(out), "--params", str(tmp / "true.toml"), "--runs", str(runs), "--workers",
           str(workers)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False,
                         env={**os.environ, "COLUMNS": "140"})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-3000:])
    m = re.search(r"computed now .* in ([0-9.]+) s", res.stdout)
    return {"whole_process_s": round(wall, 2),
            "study_s_reported": float(m.group(1)) if m else None,
            "cpu_s_process_and_workers": round(after.ru_utime + after.ru_stime
                                               - before.ru_utime - before.ru_stime, 2),
            "load_avg_1min_before": round(load0, 2),
            "load_avg_1min_after": round(os.getloadavg()[0], 2),
            "utc": datetime.datetime.now(datetime.UTC).strftime("%H:%M:%S"),
            "sha256": hashlib.sha256(out.read_bytes()).hexdigest()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        subprocess.run([sys.executable, "-m", "cubli_sysid", "design", "-o",
                        str(tmp / "design.h5")], check=True, capture_output=True)
        (tmp / "true.toml").write_text(TRUE)
        rounds = [run_once(tmp, args.runs, args.workers, k) for k in range(args.repeat)]
    walls = sorted(r["whole_process_s"] for r in rounds)
    out = {"benchmark": "cubli-sysid montecarlo, whole process", "machine": machine(),
           "runs": args.runs, "workers": args.workers, "rounds": rounds,
           "whole_process_s_median": walls[len(walls) // 2],
           "whole_process_s_min": walls[0],
           "same_bytes_every_round": len({r["sha256"] for r in rounds}) == 1,
           "target_s": 30.0,
           "target_ok_median": walls[len(walls) // 2] <= 30.0}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
