"""Shared test helpers. Keep this file small: fixtures of one topic live in its test file."""

from __future__ import annotations

import io
import sys
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@dataclass
class CliResult:
    code: int
    stdout: str
    stderr: str


def run_cli(*args: str) -> CliResult:
    """Run the ``cubli-sysid`` command line in-process; returns exit code and output."""
    from cubli_sysid.cli._common import err, out
    from cubli_sysid.cli.main import main

    so, se = io.StringIO(), io.StringIO()
    old_out, old_err = out.file, err.file
    out.file, err.file = so, se
    code = 0
    try:
        with redirect_stdout(so), redirect_stderr(se):
            main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        out.file, err.file = old_out, old_err
    return CliResult(code, so.getvalue(), se.getvalue())


@pytest.fixture
def cli():
    """The in-process command-line runner (see :func:`run_cli`)."""
    return run_cli


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    monkeypatch.delenv("CUBLI_SYSID_DEBUG", raising=False)
    from cubli_sysid.cli._common import state

    state["debug"] = False
    yield
    sys.modules.get("cubli_sysid.cli._common").state["debug"] = False
