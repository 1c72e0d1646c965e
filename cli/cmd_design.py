"""`cubli-sysid design`."""

from __future__ import annotations

from ._common import not_yet


def design() -> None:
    """Not yet available in this version."""
    not_yet("design")
