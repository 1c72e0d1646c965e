"""Already-segmented data through a channel map: arrays of samples x channel x record x period.

Some data sets come cut into records and periods already (a benchmark's ``.npy`` arrays, an
N-D HDF5 dataset). For the single-input ``estimate`` of such data, a channel map with
``[layout] axes = [...]`` names the array's axes
(``sample``, ``channel``, ``realization``, ``period``, any order; only ``sample`` is
required) and each ``[signals.NAME]`` picks its array (``topic``: the ``.npy`` file name or
the HDF5 dataset path) and channel (``field = "[i]"``). Each record along ``realization`` is
one design realization, in order. Its periods are the design's periods, transient ones
first; records of exactly ``P`` periods (already in steady state, no transient period
stored) are estimated with the design's ``P`` periods and no transient period (the design
is used with ``transient_periods = 0``, and a note says so). (Multi-input segmented data
have their own description file: :mod:`cubli_sysid.io.segmented`.)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.io.channels import ChannelMap, parse_field_path

NPY_MAGIC = b"\x93NUMPY"

#: Largest segmented array read [bytes].
MAX_ARRAY_BYTES = 4 << 30


def is_npy(path: Path) -> bool:
    """True for a file starting with the ``.npy`` magic bytes."""
    try:
        with open(path, "rb") as fh:
            return fh.read(6) == NPY_MAGIC
    except OSError:
        return False


def _load(path: Path, topic: str) -> np.ndarray:
    """The array ``topic`` names: the ``.npy`` file itself, or an HDF5 dataset."""
    if is_npy(path):
        try:
            a = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CubliError(f"{path.name}: not a readable .npy array ({exc})") from None
        return a
    from cubli_sysid.io.h5safe import open_h5, read_array

    with open_h5(path, "log") as fh:
        parts = [s for s in topic.strip("/").split("/") if s]
        g = fh
        for part in parts[:-1]:
            if part not in g:
                raise CubliError(f"{path.name}: no group {part} (dataset {topic})")
            g = g[part]
        if not parts or parts[-1] not in g:
            raise CubliError(f"{path.name}: no dataset {topic}")
        return read_array(g, parts[-1])


def _records(a: np.ndarray, axes: tuple[str, ...], channel: int | None, where: str,
             N: int) -> np.ndarray:
    """``a`` as (realization, samples) for one channel (periods joined)."""
    if a.ndim != len(axes):
        raise CubliError(f"{where}: array of shape {a.shape} has {a.ndim} axes, [layout] "
                         f"axes names {len(axes)} ({', '.join(axes)})")
    if a.nbytes > MAX_ARRAY_BYTES:
        raise CubliError(f"{where}: array of {a.nbytes} bytes is too large to read")
    if "channel" in axes:
        if channel is None:
            raise CubliError(f"{where}: give field = \"[i]\", the channel index (the array "
                             f"has {a.shape[axes.index('channel')]} channels)")
        k = axes.index("channel")
        if not 0 <= channel < a.shape[k]:
            raise CubliError(f"{where}: channel [{channel}] out of range (the array has "
                             f"{a.shape[k]})")
        a = np.take(a, channel, axis=k)
        axes = tuple(x for x in axes if x != "channel")
    elif channel is not None:
        raise CubliError(f"{where}: field [{channel}] given but [layout] axes has no channel")
    order = [axes.index(x) for x in ("realization", "period", "sample") if x in axes]
    a = np.asarray(np.transpose(a, order), dtype=float)
    if "realization" not in axes:
        a = a[None]
    if "period" in axes:
        if a.shape[-1] != N:
            raise CubliError(f"{where}: {a.shape[-1]} samples per period, the design has {N}")
        a = a.reshape(a.shape[0], -1)
    if not np.all(np.isfinite(a)):
        raise CubliError(f"{where}: NaN/inf samples")
    return a


def read_segmented(paths: Sequence[Path], chmap: ChannelMap, design: Design,
                   names: Sequence[str]
                   ) -> tuple[list[dict[str, np.ndarray]], list[str], Design]:
    """The realizations of already-segmented arrays, notes on how they were formed, and the
    design they follow (``design``, or it without transient periods).

    Raises
    ------
    CubliError
        Naming the file, signal and layout: an array whose shape does not fit the layout or
        the design (samples per period, realizations, periods).
    """
    N, P, Pt, R = (design.samples_per_period, design.periods, design.transient_periods,
                   design.realizations)
    by_name = {p.name: p for p in paths}
    sig: dict[str, np.ndarray] = {}
    for name in names:
        c = chmap.signals[name]
        path = by_name.get(c.topic) or by_name.get(Path(c.topic).name)
        if path is None:
            path = next((p for p in paths if not is_npy(p)), None)
        if path is None:
            raise CubliError(f"signal {name}: topic {c.topic!r} names none of the logs "
                             f"({', '.join(by_name)})")
        idx = parse_field_path(c.field)
        if idx and (len(idx) != 1 or not isinstance(idx[0], int)):
            raise CubliError(f"signal {name}: field {c.field!r}: give \"[i]\", a channel")
        where = f"{path.name}: signal {name} (layout {', '.join(chmap.layout)})"
        sig[name] = _records(_load(path, c.topic), chmap.layout, idx[0] if idx else None,
                             where, N) * c.scale
    shapes = {s: a.shape for s, a in sig.items()}
    if len(set(shapes.values())) != 1:
        raise CubliError(f"segmented signals differ in shape: {shapes}")
    n_rec, n = next(iter(shapes.values()))
    if n_rec != R:
        raise CubliError(f"the arrays hold {n_rec} records (realizations), the design {R}")
    notes = []
    if n == P * N and Pt:
        from dataclasses import replace

        notes.append(f"records of {P} period(s), without the design's {Pt} transient "
                     "period(s): taken as steady state and estimated with no transient "
                     "period")
        design = replace(design, transient_periods=0)
    elif n != (P + Pt) * N:
        raise CubliError(f"records of {n} samples ({n / N:g} periods of {N}); the design "
                         f"has {Pt} transient + {P} periods")
    reals = [{s: np.ascontiguousarray(a[i]) for s, a in sig.items()} for i in range(R)]
    return reals, notes, design
