"""``python -m cubli_sysid``: the command-line entry point (the CLI lives in :mod:`cli`)."""

from cubli_sysid.cli.main import main

if __name__ == "__main__":
    main()
