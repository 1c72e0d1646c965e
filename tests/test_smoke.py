"""The command line answers --help and --version and errors the project's way."""

from cubli_sysid import __version__


def test_version(cli):
    r = cli("--version")
    assert r.code == 0
    assert __version__ in r.stdout


def test_help_lists_every_command(cli):
    r = cli("--help")
    assert r.code == 0
    for name in ("design", "simulate", "estimate", "fit", "report", "export", "demo",
                 "inspect"):
        assert name in r.stdout


def test_help_summaries_are_whole_sentences(cli):
    r = cli("--help")
    listing = r.stdout.split("Commands:", 1)[1]
    lines = [ln for ln in listing.splitlines() if ln.strip()]
    from cubli_sysid.cli.commands import COMMANDS

    assert len(lines) == len(COMMANDS)  # one line each: a summary that wraps fails here
    for ln in lines:
        assert ln.rstrip().endswith("."), ln
        assert not ln.rstrip().endswith("..."), ln
