"""`cubli-sysid demo`."""

from __future__ import annotations

from ._common import not_yet


def demo() -> None:
    """Not yet available in this version."""
    not_yet("demo")
