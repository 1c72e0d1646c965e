"""HDF5 files of the workbench: design, experiment and FRF (formats in ``docs/``).

Readers treat every file as untrusted: external links, external raw storage and
virtual datasets (which would read other files) are refused, and dataset sizes are
checked before anything is read. Writers go through :func:`atomic_output`.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..errors import CubliError
from ..excitation import Design
from ..frf import DetectionData, FRFData
from .files import atomic_output, check_input_file

#: Largest number of elements one dataset may have before the reader refuses it: 2**27
#: (1 GiB of float64, over 30 days of one signal at 50 Hz). A compressed dataset of
#: constant values is tiny on disk, so the size must be checked before reading.
MAX_ELEMENTS = 2**27

EXPERIMENT_SCHEMA = "cubli-sysid/experiment"
FRF_SCHEMA = "cubli-sysid/frf"
DESIGN_SCHEMA = "cubli-sysid/design"
SCHEMA_VERSION = 1

#: Signals of an edge experiment and their units.
SIGNAL_UNITS: dict[str, str] = {
    "r": "A",
    "u": "A",
    "theta_h": "rad",
    "omega_h": "rad/s",
    "omega_w": "rad/s",
}


# --------------------------------------------------------------------------- safe reading


@contextlib.contextmanager
def open_h5(path: str | Path, what: str = "HDF5") -> Iterator[h5py.File]:
    """Open an HDF5 file read-only, turning every failure into a one-line CubliError."""
    p = check_input_file(path, what)
    try:
        fh = h5py.File(p, "r")
    except OSError as exc:
        msg = str(exc).split("(")[-1].rstrip(")") if "(" in str(exc) else str(exc)
        raise CubliError(f"{p}: not a readable HDF5 file ({msg})") from None
    try:
        yield fh
    except (KeyError, ValueError, TypeError, OSError, RuntimeError) as exc:
        # h5py raises these for corrupt files met while reading
        if isinstance(exc, CubliError):
            raise
        raise CubliError(f"{p}: corrupt or unreadable HDF5 content ({exc})") from None
    finally:
        fh.close()


def _where(obj: h5py.HLObject) -> str:
    return f"{Path(obj.file.filename).name}:{obj.name}"


def safe_child(group: h5py.Group, name: str, kind: type | None = None, required: bool = True):
    """Get ``group[name]`` refusing soft/external links, external storage and VDS."""
    link = group.get(name, getlink=True)
    if link is None:
        if required:
            raise CubliError(f"{_where(group)}: missing {name!r}")
        return None
    if isinstance(link, (h5py.ExternalLink, h5py.SoftLink)):
        raise CubliError(f"{_where(group)}/{name}: links are not accepted (refusing to follow)")
    obj = group[name]
    if kind is not None and not isinstance(obj, kind):
        want = "group" if kind is h5py.Group else "dataset"
        raise CubliError(f"{_where(obj)}: expected a {want}")
    if isinstance(obj, h5py.Dataset):
        if obj.is_virtual:
            raise CubliError(f"{_where(obj)}: virtual datasets are not accepted")
        if obj.external:
            raise CubliError(f"{_where(obj)}: external raw storage is not accepted")
    return obj


def read_array(
    group: h5py.Group,
    name: str,
    ndim: int | None = None,
    kind: str = "f",
    shape: Sequence[int | None] | None = None,
    required: bool = True,
) -> np.ndarray | None:
    """Read a dataset after checking links, storage, rank, dtype kind and size.

    Parameters
    ----------
    group : h5py.Group
    name : str
    ndim : int, optional
        Required rank.
    kind : str
        Accepted numpy dtype kinds: ``"f"`` real (ints accepted and converted),
        ``"c"`` complex (real accepted), ``"i"`` integer.
    shape : sequence, optional
        Required shape, ``None`` entries free.
    """
    ds = safe_child(group, name, h5py.Dataset, required=required)
    if ds is None:
        return None
    where = _where(ds)
    if ndim is not None and ds.ndim != ndim:
        raise CubliError(f"{where}: expected {ndim}-D data, got shape {ds.shape}")
    if shape is not None:
        for want, got in zip(shape, ds.shape, strict=False):
            if want is not None and want != got:
                raise CubliError(f"{where}: expected shape {tuple(shape)}, got {ds.shape}")
    if ds.size > MAX_ELEMENTS:
        raise CubliError(f"{where}: {ds.size} elements is more than this tool reads")
    dk = ds.dtype.kind
    ok = {"f": "fiu", "c": "cfiu", "i": "iu"}[kind]
    if dk not in ok or ds.dtype.names is not None and kind != "c":
        if kind == "c" and ds.dtype.names is not None and set(ds.dtype.names) >= {"r", "i"}:
            pass  # compound complex (h5py default for complex writes it natively anyway)
        else:
            raise CubliError(f"{where}: expected {'numeric' if kind != 'c' else 'complex'} "
                             f"data, got dtype {ds.dtype}")
    data = ds[()]
    if kind == "f":
        return np.asarray(data, dtype=np.float64)
    if kind == "c":
        return np.asarray(data, dtype=np.complex128)
    return np.asarray(data, dtype=np.int64)


def _attr(obj: h5py.HLObject, name: str, typ: type, required: bool = True, default=None):
    if name not in obj.attrs:
        if required:
            raise CubliError(f"{_where(obj)}: missing attribute {name!r}")
        return default
    v = obj.attrs[name]
    try:
        if typ is str:
            if isinstance(v, bytes):
                return v.decode("utf-8", "replace")
            return str(v)
        if typ is int:
            if np.ndim(v) != 0 or float(v) != int(v):
                raise ValueError
            return int(v)
        if typ is float:
            fv = float(v)
            return fv
    except (TypeError, ValueError):
        raise CubliError(f"{_where(obj)}: attribute {name!r} is not a {typ.__name__}") from None
    return v


# --------------------------------------------------------------------------- design


def write_design_group(parent: h5py.Group, design: Design) -> h5py.Group:
    """Write ``design`` as the ``/design`` group of an open file."""
    g = parent.create_group("design")
    g.attrs["fs"] = design.fs
    g.attrs["samples_per_period"] = design.samples_per_period
    g.attrs["periods"] = design.periods
    g.attrs["transient_periods"] = design.transient_periods
    g.attrs["realizations"] = design.realizations
    if design.seed is not None:
        g.attrs["seed"] = design.seed
    g.attrs["tool_version"] = __version__
    for k, v in design.extra.items():
        g.attrs[k] = v if not isinstance(v, (dict, list)) else json.dumps(v)
    g.create_dataset("lines", data=design.lines.astype(np.int64))
    g.create_dataset("amplitudes", data=design.amplitudes)
    g.create_dataset("phases", data=design.phases)
    g.create_dataset("r", data=design.r())
    g.create_dataset("detection_lines", data=design.detection_lines.astype(np.int64))
    g["lines"].attrs["unit"] = "DFT bin"
    g["amplitudes"].attrs["unit"] = "A"
    g["phases"].attrs["unit"] = "rad"
    g["r"].attrs["unit"] = "A"
    return g


_DESIGN_CORE_ATTRS = {"fs", "samples_per_period", "periods", "transient_periods", "realizations",
                      "seed", "tool_version", "schema", "schema_version"}


def read_design_group(g: h5py.Group) -> Design:
    """Read and validate a ``/design`` group (see :func:`write_design_group`)."""
    fs = _attr(g, "fs", float)
    N = _attr(g, "samples_per_period", int)
    P = _attr(g, "periods", int)
    Pt = _attr(g, "transient_periods", int, required=False, default=0)
    R = _attr(g, "realizations", int)
    lines = read_array(g, "lines", ndim=1, kind="i")
    amps = read_array(g, "amplitudes", ndim=1, shape=(lines.size,))
    phases = read_array(g, "phases", ndim=2, shape=(R, lines.size))
    det = read_array(g, "detection_lines", ndim=1, kind="i", required=False)
    seed = _attr(g, "seed", int, required=False)
    extra = {k: (v.decode() if isinstance(v, bytes) else v)
             for k, v in g.attrs.items() if k not in _DESIGN_CORE_ATTRS}
    try:
        design = Design(
            fs=fs, samples_per_period=N, periods=P, transient_periods=Pt, lines=lines,
            amplitudes=amps, phases=phases,
            detection_lines=det if det is not None else np.zeros(0, np.int64),
            seed=seed, extra=extra,
        )
    except CubliError as exc:
        raise CubliError(f"{_where(g)}: {exc}") from None
    r = read_array(g, "r", ndim=2, required=False)
    if r is not None:
        if r.shape != (R, N):
            raise CubliError(f"{_where(g)}/r: expected shape {(R, N)}, got {r.shape}")
        ref = design.r()
        if not np.allclose(r, ref, rtol=0, atol=1e-9 * max(1.0, np.abs(ref).max())):
            raise CubliError(
                f"{_where(g)}/r does not match lines, amplitudes and phases of the design"
            )
    return design


def write_design(path: str | Path, design: Design, force: bool = False) -> Path:
    """Write a design file (root attributes ``schema``, ``schema_version``, group ``/design``)."""
    with atomic_output(path, force=force) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = DESIGN_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = design.fs
            write_design_group(fh, design)
    return Path(path)


def read_design(path: str | Path) -> Design:
    """Read the ``/design`` group of a design, experiment or FRF file."""
    with open_h5(path, "design") as fh:
        g = safe_child(fh, "design", h5py.Group, required=False)
        if g is None:
            raise CubliError(f"{path}: no /design group (is it a design or experiment file?)")
        return read_design_group(g)


# --------------------------------------------------------------------------- experiment


@dataclass(frozen=True)
class Experiment:
    """A logged (or simulated) multisine experiment.

    Attributes
    ----------
    design : Design
    realizations : list of dict
        ``realizations[i][signal]`` is a 1-D float array; sample 0 is the first sample of
        that realization's first transient period.
    fs : float
        Sample rate [Hz].
    units : dict
        Unit of each signal.
    metadata : dict
        Anything JSON-serialisable (simulation settings, true parameters, quality).
    """

    design: Design
    realizations: list[dict[str, np.ndarray]]
    fs: float
    units: dict[str, str] = field(default_factory=lambda: dict(SIGNAL_UNITS))
    metadata: dict = field(default_factory=dict)

    @property
    def signals(self) -> tuple[str, ...]:
        """Signal names (of the first realization)."""
        return tuple(self.realizations[0]) if self.realizations else ()


def write_experiment(path: str | Path, exp: Experiment, force: bool = False,
                     inputs: Sequence[str | Path] = ()) -> Path:
    """Write an experiment HDF5 file (layout in ``docs/simulator.md``)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = EXPERIMENT_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = exp.fs
            fh.attrs["tool_version"] = __version__
            fh.attrs["metadata"] = json.dumps(exp.metadata, sort_keys=True, default=_json_default)
            write_design_group(fh, exp.design)
            rg = fh.create_group("realizations", track_order=True)
            for i, sig in enumerate(exp.realizations):
                g = rg.create_group(str(i), track_order=True)
                lengths = {len(v) for v in sig.values()}
                if len(lengths) != 1:
                    raise CubliError(f"realization {i}: signals of unequal length")
                for name, data in sig.items():
                    ds = g.create_dataset(name, data=np.asarray(data, dtype=np.float64))
                    ds.attrs["unit"] = exp.units.get(name, "")
    return Path(path)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def is_experiment_file(path: str | Path) -> bool:
    """True if ``path`` is an HDF5 file with the experiment schema attribute."""
    try:
        with h5py.File(path, "r") as fh:
            s = fh.attrs.get("schema", b"")
            return (s.decode() if isinstance(s, bytes) else str(s)) == EXPERIMENT_SCHEMA
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, UnicodeDecodeError):
        return False  # a corrupt file: the reader that opens it for real says what is wrong


#: Schema of the corner (3-input) experiment files of ``simulate --mode corner``
#: (:mod:`cubli_sysid.simulation3d`).
CORNER_SCHEMA = "cubli-sysid/corner-experiment"


def _not_experiment(path: str | Path, fh: h5py.File, schema: str) -> str:
    """Why an HDF5 file is not an edge experiment file, right for every command."""
    head = f"{path}: not a cubli-sysid experiment file"
    if schema == FRF_SCHEMA:
        return f"{head}; it is an FRF file (written by cubli-sysid estimate)"
    if schema == CORNER_SCHEMA:
        return (f"{head}; it is a corner (3-input) experiment (simulate --mode corner), "
                "and only edge (1-input) experiments are supported here")
    if schema == DESIGN_SCHEMA or ("design" in fh and "realizations" not in fh):
        return f"{head}; it is a design file (it has /design but no /realizations)"
    return (f"{head} (schema {schema!r}); cubli-sysid estimate reads other layouts "
            "through a channel map")


def _experiment_header(
    fh: h5py.File, path: str | Path
) -> tuple[float, h5py.Group, Design, dict, h5py.Group, list[str]]:
    """Check an experiment file's schema, version and fs.

    Returns ``(fs, /design group, Design, metadata dict, /realizations group, sorted
    realization keys)``; an empty ``/realizations`` is refused.
    """
    schema = _attr(fh, "schema", str, required=False, default="")
    if schema != EXPERIMENT_SCHEMA:
        raise CubliError(_not_experiment(path, fh, schema))
    version = _attr(fh, "schema_version", int, required=False, default=1)
    if version > SCHEMA_VERSION:
        raise CubliError(f"{path}: schema_version {version} is newer than this tool reads")
    fs = _attr(fh, "fs", float)
    dg = safe_child(fh, "design", h5py.Group)
    design = read_design_group(dg)
    if abs(fs - design.fs) > 1e-9 * fs:
        raise CubliError(f"{path}: file fs {fs} Hz differs from the design's {design.fs} Hz")
    try:
        metadata = json.loads(_attr(fh, "metadata", str, required=False, default="{}"))
    except json.JSONDecodeError:
        metadata = {}
    rg = safe_child(fh, "realizations", h5py.Group)
    keys = sorted(rg.keys(), key=lambda k: (not k.isdigit(), int(k) if k.isdigit() else 0, k))
    if not keys:
        raise CubliError(f"{path}: /realizations is empty")
    return fs, dg, design, metadata, rg, keys


def read_experiment(
    path: str | Path, signals: Sequence[str] | None = None
) -> Experiment:
    """Read an experiment HDF5 file, validating layout, shapes and values.

    Parameters
    ----------
    path : path-like
    signals : sequence of str, optional
        Signals to read (default all five edge signals that are present; ``r`` and ``u``
        are required).
    """
    with open_h5(path, "experiment") as fh:
        fs, _, design, metadata, rg, keys = _experiment_header(fh, path)
        wanted = list(signals) if signals is not None else None
        reals: list[dict[str, np.ndarray]] = []
        units: dict[str, str] = {}
        for k in keys:
            if not k.isdigit():
                raise CubliError(f"{path}: /realizations/{k}: group names must be 0, 1, 2, ...")
            g = safe_child(rg, k, h5py.Group)
            names = wanted if wanted is not None else [s for s in SIGNAL_UNITS if s in g]
            for req in ("r", "u"):
                if wanted is None and req not in g:
                    raise CubliError(f"{path}: /realizations/{k}: missing signal {req!r}")
            sig: dict[str, np.ndarray] = {}
            for name in names:
                x = read_array(g, name, ndim=1)
                if not np.all(np.isfinite(x)):
                    bad = int(np.flatnonzero(~np.isfinite(x))[0])
                    raise CubliError(
                        f"{path}: /realizations/{k}/{name}: non-finite value at sample {bad}"
                    )
                sig[name] = x
                units[name] = _attr(g[name], "unit", str, required=False, default="")
            lengths = {v.size for v in sig.values()}
            if len(lengths) > 1:
                raise CubliError(
                    f"{path}: /realizations/{k}: signals have unequal lengths {sorted(lengths)}"
                )
            reals.append(sig)
    return Experiment(design, reals, fs, units, metadata)


class LazyRealization(Mapping):
    """One ``/realizations/k`` group of an open experiment file, read signal by signal.

    Reading a signal (``rz[name]``) checks it like :func:`read_experiment` does (links,
    storage, rank, dtype, finite values) and returns a fresh array; nothing is cached, so
    a consumer holding one signal at a time holds one signal's memory.
    """

    def __init__(self, group: h5py.Group, path: str | Path, names: Sequence[str]) -> None:
        self._g, self._path, self._names = group, Path(path), tuple(names)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(name)
        x = read_array(self._g, name, ndim=1)
        if not np.isfinite(x.sum()) and not np.all(np.isfinite(x)):  # finite sum: all finite
            bad = int(np.flatnonzero(~np.isfinite(x))[0])
            raise CubliError(f"{self._path}: {self._g.name}/{name}: non-finite value at "
                             f"sample {bad}")
        return x

    def __contains__(self, name: object) -> bool:
        return name in self._names  # (Mapping's default would read the data)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def length(self, name: str) -> int:
        """Samples of dataset ``name`` (read from its shape, not its data)."""
        ds = safe_child(self._g, name, h5py.Dataset)
        if ds.ndim != 1:
            raise CubliError(f"{_where(ds)}: expected 1-D data, got shape {ds.shape}")
        return int(ds.shape[0])

    @property
    def where(self) -> str:
        """``file:/realizations/k`` for messages."""
        return f"{self._path.name}:{self._g.name}"


@dataclass(frozen=True)
class ExperimentHandle:
    """An experiment file opened for streaming (see :func:`open_experiment`)."""

    design: Design
    fs: float
    metadata: dict
    keys: tuple[str, ...]
    realizations: tuple[LazyRealization, ...]
    design_r: np.ndarray | None = None  # /design/r as stored (checked against the design)


@contextlib.contextmanager
def open_experiment(path: str | Path, signals: Sequence[str]) -> Iterator[ExperimentHandle]:
    """Open an experiment file for reading realization by realization (streaming).

    The header, design and group layout are validated as by :func:`read_experiment`;
    signal data are read only when a :class:`LazyRealization` is indexed, while the file
    is open (inside the ``with``).

    Parameters
    ----------
    path : path-like
    signals : sequence of str
        Signals each realization must have.
    """
    with open_h5(path, "experiment") as fh:
        fs, dg, design, metadata, rg, keys = _experiment_header(fh, path)
        design_r = read_array(dg, "r", ndim=2, required=False)
        reals = []
        for k in keys:
            if not k.isdigit():
                raise CubliError(f"{path}: /realizations/{k}: group names must be 0, 1, 2, ...")
            g = safe_child(rg, k, h5py.Group)
            for name in signals:
                if name not in g:
                    raise CubliError(f"{path}: /realizations/{k}: missing {name!r}")
            reals.append(LazyRealization(g, path, signals))
        yield ExperimentHandle(design, fs, metadata, tuple(keys), tuple(reals), design_r)


# --------------------------------------------------------------------------- FRF


def write_frf(path: str | Path, frf: FRFData, force: bool = False,
              design: Design | None = None, inputs: Sequence[str | Path] = ()) -> Path:
    """Write an FRF file: root schema attributes, group ``/frf`` (and ``/design`` if given)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = FRF_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = frf.fs
            fh.attrs["tool_version"] = __version__
            if design is not None:
                write_design_group(fh, design)
            g = fh.create_group("frf", track_order=True)
            g.attrs["fs"] = frf.fs
            g.attrs["samples_per_period"] = frf.samples_per_period
            g.attrs["realizations"] = frf.realizations
            g.attrs["periods"] = frf.periods
            g.attrs["outputs"] = np.array(frf.outputs, dtype=h5py.string_dtype())
            g.attrs["input"] = frf.input
            g.attrs["quality"] = json.dumps(frf.quality, sort_keys=True, default=_json_default)
            g.create_dataset("f", data=frf.f).attrs["unit"] = "Hz"
            g.create_dataset("lines", data=np.asarray(frf.lines, dtype=np.int64))
            for name in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R"):
                g.create_dataset(name, data=getattr(frf, name))
            if frf.G_realizations is not None:
                g.create_dataset("G_realizations", data=frf.G_realizations)
            if frf.detection is not None:
                det = frf.detection
                dg = g.create_group("detection", track_order=True)
                dg.attrs["signals"] = np.array(det.signals, dtype=h5py.string_dtype())
                dg.create_dataset("lines", data=np.asarray(det.lines, dtype=np.int64))
                dg.create_dataset("f", data=np.asarray(det.f, dtype=float)).attrs["unit"] = "Hz"
                dg.create_dataset("power", data=np.asarray(det.power, dtype=float))
                dg.create_dataset("noise", data=np.asarray(det.noise, dtype=float))
    return Path(path)


def read_frf(path: str | Path) -> FRFData:
    """Read and validate the ``/frf`` group of an FRF file."""
    with open_h5(path, "FRF") as fh:
        g = safe_child(fh, "frf", h5py.Group, required=False)
        if g is None:
            raise CubliError(f"{path}: no /frf group (is it an FRF file from 'estimate'?)")
        fs = _attr(g, "fs", float)
        N = _attr(g, "samples_per_period", int)
        R = _attr(g, "realizations", int)
        P = _attr(g, "periods", int)
        outs = g.attrs.get("outputs")
        if outs is None:
            raise CubliError(f"{path}:/frf: missing attribute 'outputs'")
        outputs = tuple(o.decode() if isinstance(o, bytes) else str(o) for o in np.atleast_1d(outs))
        ny = len(outputs)
        f = read_array(g, "f", ndim=1)
        F = f.size
        lines = read_array(g, "lines", ndim=1, kind="i", shape=(F,))
        G = read_array(g, "G", ndim=2, kind="c", shape=(ny, F))
        vt = read_array(g, "var_total", ndim=2, shape=(ny, F))
        vn = read_array(g, "var_noise", ndim=2, shape=(ny, F))
        ct = read_array(g, "cov_total", ndim=3, kind="c", shape=(F, ny, ny))
        cn = read_array(g, "cov_noise", ndim=3, kind="c", shape=(F, ny, ny))
        U_R = read_array(g, "U_R", ndim=1, kind="c", shape=(F,))
        Y_R = read_array(g, "Y_R", ndim=2, kind="c", shape=(ny, F))
        Gr = read_array(g, "G_realizations", ndim=3, kind="c", shape=(None, ny, F),
                        required=False)
        for name, arr in (("f", f), ("G", G), ("var_total", vt), ("var_noise", vn),
                          ("U_R", U_R), ("Y_R", Y_R)):
            bad = ~np.isfinite(arr)
            if bad.any():
                col = np.argwhere(bad)[0][-1]
                raise CubliError(
                    f"{path}:/frf/{name}: {int(bad.sum())} non-finite (NaN/inf) value(s), "
                    f"first at line {col} ({f[col] if np.isfinite(f[col]) else 'nan'} Hz); "
                    "re-estimate the FRF")
        inp = _attr(g, "input", str, required=False, default="u")
        try:
            quality = json.loads(_attr(g, "quality", str, required=False, default="{}"))
        except json.JSONDecodeError:
            quality = {}
        detection = _read_detection(path, g)
    return FRFData(fs=fs, samples_per_period=N, realizations=R, periods=P, outputs=outputs,
                   lines=lines, f=f, G=G, var_total=vt, var_noise=vn, cov_total=ct,
                   cov_noise=cn, U_R=U_R, Y_R=Y_R, G_realizations=Gr, input=inp,
                   quality=quality, detection=detection)


def _read_detection(path: str | Path, g: h5py.Group) -> DetectionData | None:
    """The optional ``/frf/detection`` group (detection-line power and noise)."""
    dg = safe_child(g, "detection", h5py.Group, required=False)
    if dg is None:
        return None
    sig = dg.attrs.get("signals")
    if sig is None:
        raise CubliError(f"{path}:/frf/detection: missing attribute 'signals'")
    signals = tuple(s.decode() if isinstance(s, bytes) else str(s) for s in np.atleast_1d(sig))
    lines = read_array(dg, "lines", ndim=1, kind="i")
    D = lines.size
    f = read_array(dg, "f", ndim=1, shape=(D,))
    power = read_array(dg, "power", ndim=2, shape=(len(signals), D))
    noise = read_array(dg, "noise", ndim=2, shape=(len(signals), D))
    for name, arr in (("f", f), ("power", power), ("noise", noise)):
        if not np.all(np.isfinite(arr)) or (name != "f" and np.any(arr < 0)):
            raise CubliError(f"{path}:/frf/detection/{name}: non-finite or negative values; "
                             "re-estimate the FRF")
    return DetectionData(lines=np.asarray(lines, dtype=np.int64), f=f, signals=signals,
                         power=power, noise=noise)
