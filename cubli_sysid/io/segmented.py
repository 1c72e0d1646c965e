"""Already-segmented multi-input data: N-D arrays (``.npy`` or HDF5 datasets) with a layout
the user names in a small TOML description (``schema = "cubli-sysid/segmented"``).

Example (the fine-steering-mirror benchmark: 8192 samples a period, 3 channels, 6 records
= 2 realizations x 3 orthogonal experiments, 2 periods)::

    schema = "cubli-sysid/segmented"
    fs = 6400.0
    layout = ["sample", "channel", "record", "period"]
    experiments = 3            # record = experiments * realization + experiment
    lines = [1, 3839]          # first and last excited bin (every bin; [a, b, step])
    transient_periods = 0

    [inputs]
    file = "u_100mV_train.npy"  # relative to this file; or an HDF5 file and dataset = "/u"
    names = ["u1", "u2", "u3"]

    [outputs]
    file = "y_100mV_train.npy"
    names = ["y1", "y2", "y3"]

``layout`` names every axis of the arrays: ``sample`` (one period), ``channel``,
``period`` and either ``record`` (with ``experiments`` per realization, realization
major) or both ``realization`` and ``experiment``. Without a logged reference the
spectra are aligned with the measured inputs (:func:`cubli_sysid.frf.mimo.alignment`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData

SEGMENTED_SCHEMA = "cubli-sysid/segmented"


#: Largest array a description may name [elements].
MAX_ELEMENTS = 10**9


_AXES = ("sample", "channel", "period")


def is_segmented_description(path: str | Path) -> bool:
    """True for a TOML file whose ``schema`` is :data:`SEGMENTED_SCHEMA`."""
    p = Path(path)
    if not (p.is_file() and p.suffix.lower() == ".toml"):
        return False
    try:
        from cubli_sysid.io.files import load_toml

        return load_toml(p, "segmented-data description").get("schema") == SEGMENTED_SCHEMA
    except CubliError:
        return False


def _load_array(base: Path, table: dict, what: str) -> np.ndarray:
    """The array of an ``[inputs]`` / ``[outputs]`` table (``.npy`` or HDF5 dataset)."""
    from cubli_sysid.io.files import check_input_file

    if not isinstance(table, dict) or not isinstance(table.get("file"), str):
        raise CubliError(f"[{what}] needs file = \"...\" (.npy, or HDF5 with dataset)")
    p = check_input_file(base / table["file"], f"[{what}] file")
    if p.suffix.lower() == ".npy":
        try:
            a = np.load(p, allow_pickle=False, mmap_mode="r")
        except (ValueError, OSError) as exc:
            raise CubliError(f"{p}: not a readable .npy array ({exc})") from None
    else:
        from cubli_sysid.io.h5safe import open_h5, read_array

        ds = table.get("dataset")
        if not isinstance(ds, str):
            raise CubliError(f"[{what}]: an HDF5 file needs dataset = \"/path\"")
        parts = [s for s in ds.strip("/").split("/") if s]
        with open_h5(p, f"[{what}] file") as fh:
            g = fh
            for part in parts[:-1]:
                g = g[part]
            a = read_array(g, parts[-1])
    if a.size > MAX_ELEMENTS or not np.issubdtype(a.dtype, np.number) \
            or np.iscomplexobj(a):
        raise CubliError(f"{p}: [{what}] must be a real numeric array of at most "
                         f"{MAX_ELEMENTS:.0e} elements (got {a.dtype}, {a.size})")
    return np.asarray(a, dtype=float)


def _standard(a: np.ndarray, layout: list, experiments: int | None, what: str) -> np.ndarray:
    """``a`` rearranged to (realization, experiment, period, channel, sample)."""
    if len(layout) != a.ndim or len(set(layout)) != len(layout):
        raise CubliError(f"layout {layout} names {len(layout)} axes but [{what}] has shape "
                         f"{a.shape}")
    names = set(layout)
    if names == {*_AXES, "record"}:
        rec = a.shape[layout.index("record")]
        if not experiments or rec % experiments:
            raise CubliError(f"[{what}]: {rec} records are not a whole number of realizations "
                             f"of experiments = {experiments}")
        a = np.moveaxis(a, [layout.index(n) for n in ("record", "period", "channel",
                                                      "sample")], [0, 1, 2, 3])
        return a.reshape(rec // experiments, experiments, *a.shape[1:])
    if names == {*_AXES, "realization", "experiment"}:
        order = [layout.index(n) for n in ("realization", "experiment", "period", "channel",
                                           "sample")]
        return np.moveaxis(a, order, list(range(5)))
    raise CubliError(f"layout must name the axes sample, channel, period and record (or "
                     f"realization and experiment), got {layout}")


def _lines(doc: dict, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Excited bins and the unexcited (detection) bins between them."""
    v = doc.get("lines")
    if not (isinstance(v, list) and len(v) in (2, 3) and all(isinstance(x, int) for x in v)):
        raise CubliError("lines = [first, last] or [first, last, step] (DFT bins) is required")
    first, last = v[0], v[1]
    step = v[2] if len(v) == 3 else 1
    if not (1 <= first <= last < N / 2 and step >= 1):
        raise CubliError(f"lines {v}: need 1 <= first <= last < N/2 = {N / 2:g} and step >= 1")
    exc = np.arange(first, last + 1, step, dtype=np.int64)
    return exc, np.setdiff1d(np.arange(first, last + 1, dtype=np.int64), exc)


def estimate_segmented(path: str | Path, transient: str = "lpm") -> FRFData:
    """The MIMO FRF of the segmented data a description names (module docstring).

    ``transient``: ``"lpm"`` (default) the local polynomial method of each record's kept
    periods (:func:`cubli_sysid.frf.mimo.mimo_lpm`; the periods of a record must be
    consecutive), ``"skip"`` the period scatter of eq. (27).

    Returns
    -------
    FRFData
        With ``quality`` holding the description, the array shapes, the condition numbers
        and the :func:`~cubli_sysid.frf.mimo.mimo_summary`.
    """
    from dataclasses import replace

    from cubli_sysid.frf.estimator import detection_from_spectra
    from cubli_sysid.frf.mimo import mimo_frf_from_spectra, mimo_summary
    from cubli_sysid.io.files import load_toml

    if transient not in ("lpm", "skip"):
        raise CubliError(f"--transient: unknown method {transient!r}; choose lpm, skip")
    p = Path(path)
    doc = load_toml(p, "segmented-data description")
    unknown = set(doc) - {"schema", "fs", "layout", "experiments", "lines",
                          "transient_periods", "inputs", "outputs", "description"}
    if unknown:
        raise CubliError(f"{p}: unknown key(s) {', '.join(sorted(unknown))}")
    fs = doc.get("fs")
    if isinstance(fs, bool) or not isinstance(fs, (int, float)) or not fs > 0:
        raise CubliError(f"{p}: fs = sample rate [Hz] > 0 is required")
    layout = doc.get("layout")
    if not (isinstance(layout, list) and all(isinstance(x, str) for x in layout)):
        raise CubliError(f"{p}: layout = [axis names] is required")
    xs = {}
    for what in ("inputs", "outputs"):
        a = _standard(_load_array(p.parent, doc.get(what), what), layout,
                      doc.get("experiments"), what)
        names = doc[what].get("names", [f"{what[0]}{i + 1}" for i in range(a.shape[3])])
        if len(names) != a.shape[3]:
            raise CubliError(f"{p}: [{what}] names {len(names)} channels, the array has "
                             f"{a.shape[3]}")
        xs[what] = (a, tuple(str(n) for n in names))
    (u, inputs), (y, outputs) = xs["inputs"], xs["outputs"]
    if u.shape[:3] != y.shape[:3] or u.shape[4] != y.shape[4]:
        raise CubliError(f"{p}: inputs {u.shape} and outputs {y.shape} differ in "
                         "realizations, experiments, periods or samples")
    Pt = int(doc.get("transient_periods", 0))
    R, E, P_all, _, N = u.shape
    exc, det = _lines(doc, N)
    x = np.concatenate([u, y], axis=3)[:, :, Pt:]  # (R, E, P, nz, N)
    X = np.fft.rfft(x, axis=-1) * (2.0 / N)
    q = {"source": p.name, "layout": layout, "shape": {"inputs": list(u.shape),
                                                        "outputs": list(y.shape)},
         "reference": "measured inputs", "warnings": []}
    if transient == "lpm":
        from cubli_sysid.frf.mimo import mimo_lpm

        R_, E_, P_, nz_, _ = x.shape
        rec = np.swapaxes(x, 2, 3).reshape(R_, E_, nz_, P_ * N)  # periods back to back
        frf = mimo_lpm(rec, float(fs), N, exc, inputs, outputs, quality=q,
                       dropped_periods=Pt)
    else:
        frf = mimo_frf_from_spectra(X[..., exc], float(fs), N, exc, inputs, outputs,
                                    quality=q)
    if det.size:
        d = detection_from_spectra(X[..., det].reshape(R * E, *X.shape[2:4], det.size),
                                   float(fs), N, det, (*inputs, *outputs))
        frf = replace(frf, detection=d)
    frf.quality["summary"] = mimo_summary(frf)
    return frf
