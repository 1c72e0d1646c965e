"""`cubli-sysid simulate`."""

from __future__ import annotations

from ._common import not_yet


def simulate() -> None:
    """Not yet available in this version."""
    not_yet("simulate")
