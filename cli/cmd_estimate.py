"""`cubli-sysid estimate` and `cubli-sysid inspect`."""

from __future__ import annotations

from ._common import not_yet


def estimate() -> None:
    """Not yet available in this version."""
    not_yet("estimate")


def inspect() -> None:
    """Not yet available in this version."""
    not_yet("inspect")
