"""Entry point of the ``cubli-sysid`` command line.

Errors follow one pattern: a problem the user caused (:class:`cubli_sysid.CubliError`,
a missing file, a bad option, any OSError such as a full disk or a read-only file system,
running out of memory) prints one line on stderr and exits with code 2, without a
traceback; ``--debug`` (or ``CUBLI_SYSID_DEBUG=1``) shows the traceback. Ctrl-C (exit
130), SIGTERM (143) and SIGHUP (129) stop the command after removing its unfinished
outputs.
"""

from __future__ import annotations

import signal
import sys
import traceback
import warnings

import typer

from cubli_sysid import CubliError, CubliWarning, __version__

from . import commands
from ._common import Terminated, err, state, terminating_signals


def _exception_modules() -> list:
    """The click exception modules typer may raise from: its own bundled copy (typer >=
    0.20, which no longer needs click installed) and click itself when it is present."""
    mods = []
    try:
        from typer._click import exceptions as bundled

        mods.append(bundled)
    except ImportError:  # pragma: no cover - older typer raises click's own exceptions
        pass
    try:
        import click.exceptions as real

        mods.append(real)
    except ImportError:
        pass
    return mods


def _classes(name: str) -> tuple[type, ...]:
    return tuple(getattr(m, name) for m in _exception_modules() if hasattr(m, name))


_USAGE_ERRORS = _classes("UsageError")
_NO_ARGS = _classes("NoArgsIsHelpError")
_CLICK_ERRORS = _classes("ClickException") + (typer.exceptions.TyperException,)
_ABORTS = _classes("Abort") + (typer.Abort,)

app = typer.Typer(
    name="cubli-sysid",
    help=(
        "Frequency-domain system identification of the Cubli balancing on an edge: "
        "design a multisine, simulate or log an experiment, estimate FRFs, fit the "
        "physical parameters, report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        from cubli_sysid.io.versions import library_versions

        print(f"cubli-sysid {__version__}")
        print("with " + ", ".join(f"{k} {v}" for k, v in library_versions().items()))
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version and exit."
    ),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks of errors."),
) -> None:
    """Frequency-domain system identification workbench for the Cubli."""
    if debug:
        state["debug"] = True


for _name, _func in commands.COMMANDS:
    app.command(_name, short_help=commands.SHORT_HELP[_name])(_func)


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
    if issubclass(category, CubliWarning):
        err.print(f"warning: {message}", markup=False)
    else:  # pragma: no cover - foreign warnings keep the standard format
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _fail(message: str, code: int = 2) -> None:
    if state["debug"]:
        traceback.print_exc()
    message = " ".join(str(message).split())  # always one line
    err.print(f"cubli-sysid: error: {message}", markup=False)
    sys.exit(code)


def _os_error_text(exc: OSError) -> str:
    """One line for an OSError: what went wrong and on which file."""
    what = exc.strerror or str(exc) or type(exc).__name__
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{what}: {' -> '.join(names)}" if names else what


def main(argv: list[str] | None = None) -> None:
    """Run the command line; exit code 0 on success, 2 on user error, 1 on internal error."""
    warnings.showwarning = _show_warning
    if argv is None and "--debug" in sys.argv[1:]:
        state["debug"] = True
    try:
        with terminating_signals():
            rv = app(args=argv, prog_name="cubli-sysid", standalone_mode=False)
    except _NO_ARGS as exc:  # bare ``cubli-sysid``: the help, not an error
        print(exc.format_message())
        sys.exit(0)
    except _USAGE_ERRORS as exc:
        where = exc.ctx.command_path if exc.ctx is not None else "cubli-sysid"
        _fail(f"{exc.format_message()} (see '{where} --help')")
    except _ABORTS:
        err.print("cubli-sysid: aborted", markup=False)
        sys.exit(130)
    except KeyboardInterrupt:
        err.print("cubli-sysid: interrupted; no partial output was left", markup=False)
        sys.exit(130)
    except Terminated as exc:
        err.print(f"cubli-sysid: terminated by {signal.Signals(exc.signum).name}; no partial "
                  "output was left", markup=False)
        sys.exit(128 + exc.signum)
    except CubliError as exc:
        _fail(" ".join(str(exc).split()) or type(exc).__name__)
    except _CLICK_ERRORS as exc:
        _fail(exc.format_message())
    except OSError as exc:  # file name too long, read-only file system, I/O error...
        _fail(_os_error_text(exc))
    except MemoryError:
        _fail("out of memory: the input needs more memory than this machine gives; nothing "
              "was written")
    except Exception as exc:  # a bug: say so, without hiding it
        if state["debug"]:
            traceback.print_exc()
        err.print(
            f"cubli-sysid: internal error: {type(exc).__name__}: {exc} "
            "(please report it; --debug shows the traceback)",
            markup=False,
        )
        sys.exit(1)
    if rv == 130:  # typer turns a KeyboardInterrupt into Exit(130), returned here
        err.print("cubli-sysid: interrupted; no partial output was left", markup=False)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
