"""The command line's basics: help, version, and the one error pattern.

Errors a user causes print one line on stderr and exit with code 2, without a traceback;
``--debug`` shows the traceback; a bug exits with code 1 and says so.
"""

from __future__ import annotations

import inspect
import os
import shutil
import subprocess
import sys
import warnings
from importlib.metadata import version

import pytest
import typer

from cubli_sysid import CubliError, CubliWarning, __version__

#: The commands the issue requires (the registry may add more).
REQUIRED = ("design", "simulate", "estimate", "fit", "report", "demo")


def _one_line_error(r, code: int = 2) -> str:
    assert r.code == code, r
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture
def probe_app(monkeypatch):
    """Register a hidden ``probe`` command on the real app for this test only."""
    from cubli_sysid.cli.main import app

    monkeypatch.setattr(app, "registered_commands", list(app.registered_commands))

    def probe(
        path: str = typer.Argument(..., help="An input file."),
        mode: str = typer.Option("read", "--mode"),
    ) -> None:
        from cubli_sysid.io.files import check_input_file

        if mode == "read":
            check_input_file(path, "design")
        elif mode == "open":
            open(path, encoding="utf-8").close()
        elif mode == "multiline":
            raise CubliError(f"{path}: first line\n  second line")
        elif mode == "bug":
            raise ZeroDivisionError("division by zero in a probe")
        elif mode == "bad-parameter":
            raise typer.BadParameter("must be positive", param_hint="'--mode'")
        elif mode == "warn":
            warnings.warn(f"{path}: low signal-to-noise ratio", CubliWarning, stacklevel=1)
        print("probe ok")

    app.command("probe", hidden=True)(probe)
    return app


# --------------------------------------------------------------------------- help, version


def test_help_lists_every_command(cli):
    from cubli_sysid.cli.commands import COMMANDS

    r = cli("--help")
    assert r.code == 0 and r.stderr == ""
    listed = {line.split()[0] for line in r.stdout.split("Commands:")[1].splitlines()
              if line.strip()}
    assert set(REQUIRED) <= listed
    assert {name for name, _ in COMMANDS} <= listed
    assert "--version" in r.stdout and "--debug" in r.stdout


def test_bare_command_prints_help(cli):
    r = cli()
    assert r.code == 0
    assert "Commands:" in r.stdout and "design" in r.stdout


@pytest.mark.parametrize("name", REQUIRED)
def test_every_command_has_help(cli, name):
    r = cli(name, "--help")
    assert r.code == 0, r
    assert f"cubli-sysid {name}" in r.stdout


def test_version(cli):
    r = cli("--version")
    assert r.code == 0 and r.stderr == ""
    assert r.stdout.splitlines()[0] == f"cubli-sysid {version('cubli-sysid')}"
    assert __version__ == version("cubli-sysid")


def _subprocess_env():
    env = dict(os.environ)
    env.pop("CUBLI_SYSID_DEBUG", None)
    return env


def test_python_dash_m_version(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cubli_sysid", "--version"], capture_output=True,
                       text=True, timeout=120, cwd=tmp_path, env=_subprocess_env())
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0] == f"cubli-sysid {__version__}"


def test_python_dash_m_usage_error_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cubli_sysid", "no-such-command"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env=_subprocess_env())
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "no-such-command" in r.stderr


@pytest.mark.skipif(shutil.which("cubli-sysid") is None, reason="console script not on PATH")
def test_console_script_version(tmp_path):
    r = subprocess.run(["cubli-sysid", "--version"], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=_subprocess_env())
    assert r.returncode == 0 and __version__ in r.stdout


# --------------------------------------------------------------------------- error pattern


def test_missing_input_file_is_one_line_exit_2(cli, probe_app, tmp_path):
    missing = tmp_path / "missing-design.h5"
    line = _one_line_error(cli("probe", missing))
    assert line.startswith("cubli-sysid: error: ")
    assert "missing-design.h5" in line and "not found" in line


def test_os_error_is_one_line_exit_2(cli, probe_app, tmp_path):
    line = _one_line_error(cli("probe", tmp_path / "gone.toml", "--mode", "open"))
    assert "gone.toml" in line


def test_multiline_message_is_folded_into_one_line(cli, probe_app):
    line = _one_line_error(cli("probe", "x.h5", "--mode", "multiline"))
    assert "first line second line" in line


def test_bad_parameter_is_one_line_exit_2(cli, probe_app):
    line = _one_line_error(cli("probe", "x.h5", "--mode", "bad-parameter"))
    assert "must be positive" in line


@pytest.mark.parametrize(
    "args",
    [("--no-such-option",), ("no-such-command",), ("design", "--no-such-option"),
     ("probe",)],
    ids=["root-option", "command", "command-option", "missing-argument"],
)
def test_usage_errors_are_one_line_exit_2(cli, probe_app, args):
    line = _one_line_error(cli(*args))
    assert line.startswith("cubli-sysid: error: ") and "--help" in line


def test_debug_shows_traceback(cli, probe_app, tmp_path):
    r = cli("--debug", "probe", tmp_path / "missing.h5")
    assert r.code == 2
    assert "Traceback" in r.stderr and "CubliError" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("cubli-sysid: error: ")


def test_debug_from_environment(tmp_path):
    env = _subprocess_env()
    env["CUBLI_SYSID_DEBUG"] = "1"
    r = subprocess.run([sys.executable, "-m", "cubli_sysid", "no-such-command"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert r.returncode == 2
    assert "Traceback" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("cubli-sysid: error: ")


def test_internal_error_exit_1_says_so(cli, probe_app):
    line = _one_line_error(cli("probe", "x.h5", "--mode", "bug"), code=1)
    assert "internal error" in line and "ZeroDivisionError" in line and "--debug" in line
    r = cli("--debug", "probe", "x.h5", "--mode", "bug")
    assert r.code == 1 and "Traceback" in r.stderr


def test_cubli_warning_is_one_line_and_run_succeeds(cli, probe_app):
    r = cli("probe", "x.h5", "--mode", "warn")
    assert r.code == 0
    assert r.stdout.strip() == "probe ok"
    assert r.stderr.strip() == "warning: x.h5: low signal-to-noise ratio"


def test_success_path_of_probe(cli, probe_app, tmp_path):
    f = tmp_path / "present.h5"
    f.write_bytes(b"x")
    r = cli("probe", f)
    assert r.code == 0 and r.stdout.strip() == "probe ok" and r.stderr == ""


def test_no_command_is_a_stub_any_more():
    from cubli_sysid.cli.commands import COMMANDS, load_command

    funcs = [(name, load_command(name)) for name, _ in COMMANDS]
    stubs = [name for name, func in funcs
             if (func.__doc__ or "").startswith("Not yet available")
             or not inspect.signature(func).parameters]
    assert stubs == []
