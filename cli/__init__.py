"""The ``cubli-sysid`` command line (typer). Thin: parse, call one library function, print."""
