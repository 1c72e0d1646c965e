"""Benchmark: start-up of the command line (``cubli-sysid --help`` and ``--version``).

Run by hand: ``python benchmarks/bench_startup.py [--repeat 15]``; prints one JSON object.

- ``whole_processes``: ``cubli-sysid --help``, ``cubli-sysid --version`` and
  ``cubli-sysid estimate --help`` (the console script of this interpreter's environment),
  next to the floor ``python -c pass`` and ``python -c "import typer"`` (the command-line
  framework alone), run in turn ``--repeat`` times (same machine load for each), medians
  (:func:`_measure.run_processes`). Goal: ``--help`` and ``--version`` <= 0.2 s. If the
  ``cubli-sysid`` found on ``PATH`` is another file (a version manager's shim), it is
  measured too (``help_via_path``): its own start-up is not the tool's.
- ``imports``: ``python -X importtime`` of ``--help`` (in-process): the microseconds spent
  importing, in all and in the largest top-level packages.
- ``modules``: for ``--help``, ``--version`` and each command's ``--help``, which of the
  heavy libraries were imported (none for ``--help`` and ``--version``; a command's own
  ``--help`` imports its module and rich, nothing else: a command imports what it uses
  when it runs; ``tests/test_perf_paths.py`` checks the same).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import ENV, machine, run_processes  # noqa: E402

#: Libraries that no start-up should load.
HEAVY = ("numpy", "scipy", "h5py", "mcap", "mcap_ros2", "matplotlib", "dask", "distributed",
         "numba", "rich", "pydantic", "importlib.metadata")

_MODULES = """
import json, sys
from cubli_sysid.cli.main import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(json.dumps(sorted(sys.modules)), file=sys.stderr)
"""


def cli_script() -> str:
    """The ``cubli-sysid`` console script next to this interpreter."""
    here = Path(sys.executable).parent / "cubli-sysid"
    return str(here) if here.exists() else (shutil.which("cubli-sysid") or "cubli-sysid")


def import_times(args: list[str]) -> dict:
    """``-X importtime`` of the command line with ``args``: total and largest packages."""
    code = (f"from cubli_sysid.cli.main import main\ntry:\n    main({args!r})\n"
            "except SystemExit:\n    pass\n")
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True,
                         text=True, env=ENV, check=False)
    top: dict[str, int] = {}
    total = 0
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        parts = line.split("|")  # "import time: self | cumulative | name"
        self_us = int(parts[0].split(":")[1])
        cum_us = int(parts[1])
        name = parts[2]
        total += self_us
        if not name.startswith("  "):  # imported at top level: its cumulative time
            top[name.strip()] = top.get(name.strip(), 0) + cum_us
    largest = dict(sorted(top.items(), key=lambda kv: -kv[1])[:10])
    return {"args": args, "total_import_ms": round(total / 1e3, 1),
            "largest_top_level_ms": {k: round(v / 1e3, 1) for k, v in largest.items()}}


def modules(args: list[str]) -> dict:
    """Which of :data:`HEAVY` (and how many modules in all) the command line imports."""
    out = subprocess.run([sys.executable, "-c", _MODULES, *args], capture_output=True,
                         text=True, env=ENV, check=False)
    mods = set(json.loads(out.stderr.strip().splitlines()[-1]))
    heavy = [h for h in HEAVY if h in mods or any(m.startswith(h + ".") for m in mods)]
    cmds = sorted(m.rsplit(".", 1)[1] for m in mods if m.startswith("cubli_sysid.cli.cmd_"))
    return {"modules": len(mods), "heavy": heavy, "command_modules": cmds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="rounds (medians)")
    args = ap.parse_args()
    exe = cli_script()
    cmds = {"help": [exe, "--help"], "version": [exe, "--version"],
            "estimate_help": [exe, "estimate", "--help"],
            "python_pass": [sys.executable, "-c", "pass"],
            "python_import_typer": [sys.executable, "-c", "import typer"]}
    on_path = shutil.which("cubli-sysid")
    if on_path and Path(on_path).resolve() != Path(exe).resolve():
        cmds["help_via_path"] = [on_path, "--help"]
    procs = run_processes(cmds, repeat=args.repeat)
    for name in ("help", "version"):
        procs[name]["over_python_pass_s"] = round(procs[name]["wall_s"]
                                                  - procs["python_pass"]["wall_s"], 4)
    from cubli_sysid.cli.commands import COMMANDS

    mods = {"--help": modules(["--help"]), "--version": modules(["--version"])}
    for name, _ in COMMANDS:
        mods[f"{name} --help"] = modules([name, "--help"])
    print(json.dumps({
        "benchmark": "command-line start-up", "machine": machine(), "script": exe,
        "whole_processes": procs,
        "goal_s": 0.2,
        "help_ok": procs["help"]["wall_s"] <= 0.2,
        "version_ok": procs["version"]["wall_s"] <= 0.2,
        "imports": [import_times(["--help"]), import_times(["--version"])],
        "modules": mods,
        # a command's own --help imports its module, which prints through rich
        "no_heavy_module_at_startup": all(
            not [h for h in m["heavy"] if h != "rich" or k in ("--help", "--version")]
            for k, m in mods.items()),
    }, indent=2))


if __name__ == "__main__":
    main()
