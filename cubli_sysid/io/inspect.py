"""``cubli-sysid inspect``: what a log holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import refuse_special_file
from cubli_sysid.io.mcap_common import is_mcap

# --------------------------------------------------------------------------- inspect


def inspect_log(path: str | Path) -> dict:
    """What a log holds: MCAP topics (type, count, rate, time span, field paths) or HDF5
    datasets (path, shape, dtype). The result is JSON-friendly."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise CubliError(f"log not found: {p}")
    refuse_special_file(p, "log")  # a FIFO or device would block or never end
    from cubli_sysid.io.segmented_map import is_npy

    if is_npy(p):
        try:
            a = np.load(p, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CubliError(f"{p}: not a readable .npy array ({exc})") from None
        return {"kind": "npy", "path": p.name, "shape": list(a.shape), "dtype": str(a.dtype)}
    if is_mcap(p):
        kind = "mcap"
    else:
        try:
            ok = p.is_file() and h5py.is_hdf5(p)
        except OSError:
            ok = False
        if not ok:
            raise CubliError(f"{p}: neither MCAP nor HDF5")
        kind = "hdf5"
    if kind == "mcap":
        from cubli_sysid.io.mcap_read import inspect_mcap

        reports: list = []
        infos = inspect_mcap(p, reports=reports)
        t0 = min((i.first_s for i in infos), default=0.0)
        t1 = max((i.last_s for i in infos), default=0.0)
        return {"kind": "mcap", "path": p.name, "duration_s": t1 - t0,
                "topics": [i.as_dict() for i in infos],
                "files": [r.as_dict() for r in reports]}
    from cubli_sysid.io.h5safe import open_h5

    datasets: list[dict] = []
    with open_h5(p, "log") as fh:
        def visit(name: str, obj) -> None:  # noqa: ANN001
            if isinstance(obj, h5py.Dataset):
                cls = obj.attrs.get("MATLAB_class")
                datasets.append({"path": "/" + name, "shape": list(obj.shape),
                                 "dtype": str(obj.dtype),
                                 "matlab_class": cls.decode() if isinstance(cls, bytes)
                                 else (str(cls) if cls is not None else None)})

        fh.visititems(visit)
        attrs = {k: _json_attr(v) for k, v in fh.attrs.items() if k != "metadata"}
    return {"kind": kind, "path": p.name, "attributes": attrs, "datasets": datasets}


def _json_attr(v: object) -> object:
    """An HDF5 attribute as a JSON value: numbers stay numbers (non-finite ones, which JSON
    lacks, become strings), arrays become lists, bytes are decoded."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        if v.size <= 1000 and v.dtype.kind in "biufSU":
            return _json_attr(v.tolist())
        return f"array {v.shape} {v.dtype}"
    if isinstance(v, (list, tuple)):
        return [_json_attr(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if np.isfinite(f) else str(f)
    return str(v)


def format_inspection(info: dict) -> str:
    """Plain-text form of :func:`inspect_log`."""
    lines = [f"{info['path']}: {info['kind']}"]
    if info["kind"] == "npy":
        lines[0] += (f" array {tuple(info['shape'])} {info['dtype']} (read it through a "
                     "channel map with [layout] axes naming its axes)")
        return lines[0]
    if info["kind"] == "mcap":
        lines[0] += f", {len(info['topics'])} topics, duration {info['duration_s']:.3f} s"
        for t in info["topics"]:
            lines.append(f"{t['topic']}  [{t['type']}, {t['encoding']}]  {t['count']} messages"
                         f", {t['rate_hz']:.3f} Hz, {t['last_s'] - t['first_s']:.3f} s")
            for fp, typ in t["fields"]:
                lines.append(f"    {fp}: {typ}")
        for f in info.get("files", []):
            how = ("counts from the summary (statistics, message indexes)"
                   if f["source"] == "summary" else "counts from a scan of every record")
            refused = f"; {len(f['chunks_refused'])} chunk(s) refused" \
                if f["chunks_refused"] else ""
            lines.append(f"{f['file']}: {how}; {f['chunks_read']} of {f['chunks']} chunk(s) "
                         f"read{refused}")
    else:
        for k, v in info.get("attributes", {}).items():
            lines.append(f"  @{k} = {v}")
        for d in info["datasets"]:
            mc = f" (MATLAB {d['matlab_class']})" if d.get("matlab_class") else ""
            lines.append(f"{d['path']}  {tuple(d['shape'])} {d['dtype']}{mc}")
    return "\n".join(lines)
