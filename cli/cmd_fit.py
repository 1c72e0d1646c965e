"""`cubli-sysid fit`."""

from __future__ import annotations

from ._common import not_yet


def fit() -> None:
    """Not yet available in this version."""
    not_yet("fit")
