"""The registry of commands, in the order ``--help`` lists them."""

from __future__ import annotations

from .cmd_demo import demo
from .cmd_design import design
from .cmd_estimate import estimate, inspect
from .cmd_export import export
from .cmd_fit import fit
from .cmd_report import report
from .cmd_simulate import simulate

#: One-line summaries for ``cubli-sysid --help`` (each command's --help has the full text).
SHORT_HELP = {
    "design": "Design a random-phase multisine (paper eq. 25) and export it.",
    "simulate": "Simulate the Cubli on an edge (or corner) under the nominal LQR.",
    "inspect": "List the topics, types, rates and field paths of a log.",
    "estimate": "FRFs with noise and total variances from logs (eqs. 26-30).",
    "fit": "Fit the physical parameters by maximum likelihood (eq. 31).",
    "report": "Write an HTML or PDF report of an FRF and its fit.",
    "export": "Export FRFs, fitted models and LQR gains (MATLAB, CSV, C, ROS 2).",
    "demo": "Run design, simulate, estimate, fit and report end to end.",
}

COMMANDS = [
    ("design", design),
    ("simulate", simulate),
    ("inspect", inspect),
    ("estimate", estimate),
    ("fit", fit),
    ("report", report),
    ("export", export),
    ("demo", demo),
]
