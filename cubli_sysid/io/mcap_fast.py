"""The vectorised MCAP reader alone (docs/performance.md): values, or ``None``.

:func:`read_signals_fast` reads like :func:`cubli_sysid.io.mcap_read.read_signals` but only
through the vectorised decoders (:mod:`cubli_sysid.io.mcap_cdr`); it returns ``None`` where
any wanted message would need the stock decoder, or where the read fails (the stock path
then words the error). The everyday reader uses both per channel and block
(:mod:`cubli_sysid.io.mcap_decode`); this entry point exists to compare the two.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cubli_sysid.errors import CubliError
from cubli_sysid.io.channels import ChannelMap
from cubli_sysid.io.mcap_cdr import PRIMITIVE_SIZES  # noqa: F401 - re-exported
from cubli_sysid.io.mcap_signals import NotFast, read_mcap_signals


def read_signals_fast(paths: Sequence[str | Path], chmap: ChannelMap) -> dict | None:
    """Signals of ``chmap`` from MCAP logs by the vectorised decoders only, or ``None`` if
    they cannot vouch for every wanted message (or the read fails).

    Parameters
    ----------
    paths : sequence of path-like
        MCAP files or rosbag2 directories (concatenated in order).
    chmap : ChannelMap

    Returns
    -------
    dict of str to RawSignal, or None
        Exactly what :func:`cubli_sysid.io.mcap_read.read_signals` returns.
    """
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return read_mcap_signals(paths, chmap, mode="fast").signals
    except (NotFast, CubliError):
        return None


__all__ = ["read_signals_fast"]
