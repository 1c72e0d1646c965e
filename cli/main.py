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
from typer.core import TyperCommand, TyperGroup

from cubli_sysid.errors import CubliError, CubliWarning

from . import _common, commands
from ._common import Terminated, state, terminating_signals


def _exception_modules() -> list:
    """The click exception modules typer may raise from: its own bundled copy (typer >=
    0.20, which no longer needs click installed) and click itself if something imported it
    (click is not imported for this: what never imported click cannot raise its errors)."""
    mods = []
    try:
        from typer._click import exceptions as bundled

        mods.append(bundled)
    except ImportError:  # pragma: no cover - older typer raises click's own exceptions
        pass
    real = sys.modules.get("click.exceptions")
    if real is not None:
        mods.append(real)
    return mods


def _classes(name: str, *more: type) -> tuple[type, ...]:
    """The exception classes ``name`` of :func:`_exception_modules`, and ``more``; looked
    up when an exception is being handled (an ``except`` clause evaluates it then)."""
    return tuple(getattr(m, name) for m in _exception_modules() if hasattr(m, name)) + more


def _plain_coercion(descriptor):  # noqa: ANN001, ANN202
    """A coercion of a command-line value for the plain annotations the commands use
    (str, int, float, bool, pathlib.Path, lists of them; typer's min/max/clamp and path
    checks kept), as typer >= 0.26 does it through a pydantic TypeAdapter, without
    importing pydantic (0.1-0.3 s at every command start). None: leave it to typer."""
    try:
        from typer._coercion import RuntimeParam
        from typer._param_types import coerce_cli_path
    except ImportError:  # pragma: no cover - another typer: its own coercion
        return None
    from pathlib import Path
    from typing import get_args, get_origin

    info, ann = descriptor.parameter_info, descriptor.annotation
    many = get_origin(ann) is list
    leaf = get_args(ann)[0] if many and len(get_args(ann)) == 1 else ann
    if getattr(info, "parser", None) is not None or getattr(info, "click_type", None) \
            is not None or leaf not in (str, int, float, bool, Path) \
            or descriptor.file_annotation is not None:
        return None
    if leaf is not Path and (info.allow_dash or info.path_type is not None
                             or info.resolve_path):
        return None
    lo, hi = info.min, info.max

    def one(value, param, ctx):  # noqa: ANN001, ANN202
        if leaf is Path:
            return coerce_cli_path(value if isinstance(value, Path) else Path(value),
                                   info, path_type=info.path_type or Path, param=param,
                                   ctx=ctx)
        if leaf is str:
            if isinstance(value, str):
                return value
            return value.decode() if isinstance(value, bytes) else str(value)
        if leaf is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("1", "true", "t", "yes", "y", "on"):
                return True
            if text in ("0", "false", "f", "no", "n", "off"):
                return False
            raise typer.BadParameter(f"{value!r} is not a valid boolean.", ctx=ctx,
                                     param=param)
        try:
            if isinstance(value, bool):
                raise ValueError
            x = leaf(value) if isinstance(value, (str, int, float)) else None
            if x is None or (leaf is int and isinstance(value, float)
                             and not value.is_integer()):
                raise ValueError
        except (ValueError, OverflowError):
            kind = "integer" if leaf is int else "number"
            raise typer.BadParameter(f"{value!r} is not a valid {kind}.", ctx=ctx,
                                     param=param) from None
        if info.clamp:
            x = leaf(lo) if lo is not None and x < lo else x
            return leaf(hi) if hi is not None and x > hi else x
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            rng = " and ".join(t for t in ((f">= {lo}" if lo is not None else ""),
                                           (f"<= {hi}" if hi is not None else "")) if t)
            raise typer.BadParameter(f"{x} is not in the range {rng}.", ctx=ctx,
                                     param=param)
        return x

    class PlainRuntimeParam(RuntimeParam):
        def _coerce_value(self, value, param, ctx):  # noqa: ANN001, ANN202
            if many:
                return [one(v, param, ctx) for v in value]
            return one(value, param, ctx)

    return PlainRuntimeParam(parameter_info=info, annotation=ann)


def _without_pydantic(cmd, params=None):  # noqa: ANN001, ANN202
    """``cmd`` with :func:`_plain_coercion` for each parameter it covers (``params``:
    these instead of the command's)."""
    for p in getattr(cmd, "params", ()) if params is None else params:
        desc = getattr(p, "type_descriptor", None)
        if desc is not None and getattr(p, "_runtime_param", 0) is None:
            fast = _plain_coercion(desc)
            if fast is not None:
                p._runtime_param = fast
    return cmd


class PlainCommand(TyperCommand):
    """A command whose ``--help`` option is coerced without pydantic too."""

    def get_help_option(self, ctx):  # noqa: ANN001, ANN201
        opt = super().get_help_option(ctx)
        return _without_pydantic(self, [opt] if opt is not None else []) and opt


class LazyGroup(TyperGroup):
    """The root command: each command of :data:`commands.COMMANDS` is built (its module
    imported) only when it is called or asked for its help; the command list of ``--help``
    comes from :data:`commands.SHORT_HELP` without importing any command."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:  # noqa: ANN001
        _without_pydantic(self)  # --version, --debug
        return super().parse_args(ctx, args)

    def get_help_option(self, ctx):  # noqa: ANN001, ANN201
        opt = super().get_help_option(ctx)
        return _without_pydantic(self, [opt] if opt is not None else []) and opt

    def list_commands(self, ctx) -> list[str]:  # noqa: ANN001
        names = [n for n, _ in commands.COMMANDS]
        return names + [n for n in self.commands if n not in names]

    def get_command(self, ctx, cmd_name: str):  # noqa: ANN001, ANN201
        cmd = self.commands.get(cmd_name)
        if cmd is None and cmd_name in dict(commands.COMMANDS):
            sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                              rich_markup_mode=self.rich_markup_mode)
            sub.command(cmd_name, short_help=commands.SHORT_HELP.get(cmd_name),
                        cls=PlainCommand)(
                commands.load_command(cmd_name))
            cmd = self.commands[cmd_name] = _without_pydantic(typer.main.get_command(sub))
        return cmd

    def format_commands(self, ctx, formatter) -> None:  # noqa: ANN001
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.commands.get(name)
            if cmd is None:
                rows.append((name, commands.SHORT_HELP.get(name, "")))
            elif not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(
                    formatter.width - 6 - max(len(n) for n in self.list_commands(ctx)))))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


app = typer.Typer(
    cls=LazyGroup,
    name="cubli-sysid",
    help=(
        "Frequency-domain system identification of the Cubli on an edge or its corner: "
        "design a multisine, simulate or log an experiment, estimate FRFs, fit the "
        "physical parameters, redesign the controller, plan by Monte Carlo, report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        from cubli_sysid import __version__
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


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
    if issubclass(category, CubliWarning):
        _common.err.print(f"warning: {message}", markup=False)
    else:  # pragma: no cover - foreign warnings keep the standard format
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _fail(message: str, code: int = 2) -> None:
    if state["debug"]:
        traceback.print_exc()
    message = " ".join(str(message).split())  # always one line
    _common.err.print(f"cubli-sysid: error: {message}", markup=False)
    sys.exit(code)


def _os_error_text(exc: OSError) -> str:
    """One line for an OSError: what went wrong and on which file."""
    what = exc.strerror or str(exc) or type(exc).__name__
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{what}: {' -> '.join(names)}" if names else what


def _interrupt_note() -> str:
    """What an interrupted command leaves: nothing, unless it said otherwise (a Monte Carlo
    study keeps its finished runs)."""
    return _common.state.get("interrupt_note") or "no partial output was left"


def main(argv: list[str] | None = None) -> None:
    """Run the command line; exit code 0 on success, 2 on user error, 1 on internal error."""
    warnings.showwarning = _show_warning
    if argv is None and "--debug" in sys.argv[1:]:
        state["debug"] = True
    state.pop("interrupt_note", None)
    try:
        with terminating_signals():
            rv = app(args=argv, prog_name="cubli-sysid", standalone_mode=False)
    except _classes("NoArgsIsHelpError") as exc:  # bare ``cubli-sysid``: the help, not an error
        print(exc.format_message())
        sys.exit(0)
    except _classes("UsageError") as exc:
        where = exc.ctx.command_path if exc.ctx is not None else "cubli-sysid"
        _fail(f"{exc.format_message()} (see '{where} --help')")
    except _classes("Abort", typer.Abort):
        _common.err.print("cubli-sysid: aborted", markup=False)
        sys.exit(130)
    except KeyboardInterrupt:
        _common.err.print(f"cubli-sysid: interrupted; {_interrupt_note()}", markup=False)
        sys.exit(130)
    except Terminated as exc:
        _common.err.print(f"cubli-sysid: terminated by {signal.Signals(exc.signum).name}; "
                          f"{_interrupt_note()}", markup=False)
        sys.exit(128 + exc.signum)
    except CubliError as exc:
        _fail(" ".join(str(exc).split()) or type(exc).__name__)
    except _classes("ClickException", typer.exceptions.TyperException) as exc:
        _fail(exc.format_message())
    except OSError as exc:  # file name too long, read-only file system, I/O error...
        _fail(_os_error_text(exc))
    except MemoryError:
        _fail("out of memory: the input needs more memory than this machine gives; nothing "
              "was written")
    except Exception as exc:  # a bug: say so, without hiding it
        if state["debug"]:
            traceback.print_exc()
        _common.err.print(
            f"cubli-sysid: internal error: {type(exc).__name__}: {exc} "
            "(please report it; --debug shows the traceback)",
            markup=False,
        )
        sys.exit(1)
    if rv == 130:  # typer turns a KeyboardInterrupt into Exit(130), returned here
        _common.err.print(f"cubli-sysid: interrupted; {_interrupt_note()}", markup=False)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
