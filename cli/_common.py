"""Shared pieces of the command modules: consoles, option types, the debug flag."""

from __future__ import annotations

import os
import sys

from rich.console import Console

#: Standard output (tables, summaries). Piped or captured output is not cut at 80
#: columns: it gets 140 unless COLUMNS says otherwise.
out = Console(highlight=False, width=None if sys.stdout.isatty() or os.environ.get("COLUMNS")
              else 140)
#: Standard error (warnings and errors), never wrapped so an error stays on one line.
err = Console(stderr=True, highlight=False, soft_wrap=True)

state = {"debug": bool(os.environ.get("CUBLI_SYSID_DEBUG"))}


def warn(message: str) -> None:
    """Print a one-line warning on stderr."""
    err.print(f"warning: {message}", markup=False)
