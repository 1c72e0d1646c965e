"""The registry of commands, in the order ``--help`` lists them."""

from __future__ import annotations

from .cmd_demo import demo
from .cmd_design import design
from .cmd_estimate import estimate, inspect
from .cmd_fit import fit
from .cmd_report import report
from .cmd_simulate import simulate

COMMANDS = [
    ("design", design),
    ("simulate", simulate),
    ("inspect", inspect),
    ("estimate", estimate),
    ("fit", fit),
    ("report", report),
    ("demo", demo),
]
