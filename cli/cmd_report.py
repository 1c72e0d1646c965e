"""`cubli-sysid report`."""

from __future__ import annotations

from ._common import not_yet


def report() -> None:
    """Not yet available in this version."""
    not_yet("report")
