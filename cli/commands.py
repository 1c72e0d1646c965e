"""The registry of commands, in the order ``--help`` lists them."""

from __future__ import annotations

import importlib
from collections.abc import Callable

#: One-line summaries for ``cubli-sysid --help`` (each command's --help has the full text).
SHORT_HELP = {
    "design": "Design a random-phase multisine (eq. 25) and export it.",
    "simulate": "Simulate an edge or corner experiment under an LQR.",
    "inspect": "List the topics, types, rates and fields of a log.",
    "estimate": "FRFs with noise and total variances from logs.",
    "fit": "Fit the physical parameters by maximum likelihood.",
    "fit-joint": "Fit 3D parameters to edge and corner FRFs jointly.",
    "report": "Write an HTML or PDF report of an FRF, fit or study.",
    "export": "Export FRFs, models, LQR gains to MATLAB, CSV, C, ROS 2.",
    "design-controller": "Design the corner LQR on (fitted) 3D parameters.",
    "montecarlo": "Monte Carlo study of a design's fit, on Dask.",
    "demo": "Design, simulate, estimate, fit and report end to end.",
}

#: ``(name, "module:function")``: a command's module (in ``cli/``) is imported only when
#: that command runs or prints its own help, so ``cubli-sysid --help`` and ``--version``
#: import none of them and no command pays for another's dependencies. Register a new
#: command the same way (a string, never an import at the top of this file);
#: ``tests/test_perf_paths.py`` checks what ``--help`` and the commands import.
COMMANDS = [
    ("design", "cmd_design:design"),
    ("simulate", "cmd_simulate:simulate"),
    ("inspect", "cmd_estimate:inspect"),
    ("estimate", "cmd_estimate:estimate"),
    ("fit", "cmd_fit:fit"),
    ("fit-joint", "cmd_fit_joint:fit_joint"),
    ("report", "cmd_report:report"),
    ("export", "cmd_export:export"),
    ("design-controller", "cmd_controller:design_controller"),
    ("montecarlo", "cmd_montecarlo:montecarlo"),
    ("demo", "cmd_demo:demo"),
]


def load_command(name: str) -> Callable:
    """The function of command ``name`` (its module imported now)."""
    target = dict(COMMANDS)[name]
    if callable(target):  # registered as a function: works, but is imported eagerly
        return target
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(f".{module}", __package__), func)
