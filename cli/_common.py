"""Shared pieces of the command modules: consoles, the debug flag, signal handling."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Iterator


def _console(name: str):  # noqa: ANN202 - a rich Console
    """The console ``out`` or ``err``, made (and rich imported, ~15 ms) on first use, so
    that ``--help`` and ``--version`` never load rich."""
    got = globals().get(name)
    if got is None:
        from rich.console import Console

        if name == "out":
            # Standard output (tables, summaries). Piped or captured output is not cut at
            # 80 columns: it gets 140 unless COLUMNS says otherwise.
            got = Console(highlight=False, width=None if sys.stdout.isatty()
                          or os.environ.get("COLUMNS") else 140)
        else:
            # Standard error (warnings and errors), never wrapped: an error stays on one line.
            got = Console(stderr=True, highlight=False, soft_wrap=True)
        globals()[name] = got
    return got


def __getattr__(name: str):  # noqa: ANN202
    """``out`` (standard output) and ``err`` (standard error): rich consoles made on first
    use (:func:`_console`)."""
    if name in ("out", "err"):
        return _console(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


state = {"debug": bool(os.environ.get("CUBLI_SYSID_DEBUG"))}


class Terminated(BaseException):
    """SIGTERM or SIGHUP received: raised in the main thread (like KeyboardInterrupt for
    Ctrl-C) so that every ``finally`` and the atomic outputs' cleanup run."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


#: Signals that stop a command cleanly (SIGINT is Python's KeyboardInterrupt already;
#: Windows has no SIGHUP).
TERMINATING = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


def _on_terminate(signum: int, frame) -> None:  # noqa: ANN001
    for s in TERMINATING:  # a second signal must not interrupt the cleanup
        signal.signal(s, signal.SIG_IGN)
    raise Terminated(signum)


@contextlib.contextmanager
def terminating_signals() -> Iterator[None]:
    """Inside the block, SIGTERM and SIGHUP raise :class:`Terminated`; the previous
    handlers come back afterwards. Outside the main thread nothing changes."""
    old = {}
    try:
        for s in TERMINATING:
            old[s] = signal.signal(s, _on_terminate)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def warn(message: str) -> None:
    """Print a one-line warning on stderr."""
    _console("err").print(f"warning: {message}", markup=False)
