"""Design and experiment HDF5 files."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design, multisine
from cubli_sysid.experiment import SIGNAL_UNITS, Experiment
from cubli_sysid.io.files import atomic_output
from cubli_sysid.io.h5safe import (
    _attr,
    _where,
    dataset_shape,
    memory_h5,
    open_h5,
    read_array,
    safe_child,
)

EXPERIMENT_SCHEMA = "cubli-sysid/experiment"


FRF_SCHEMA = "cubli-sysid/frf"


DESIGN_SCHEMA = "cubli-sysid/design"


SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- design

#: Seeds are stored as 64-bit signed integers (exactly, never as floats): every seed is
#: an integer with ``0 <= seed < SEED_LIMIT``.
SEED_LIMIT = 2**63


#: Most samples :func:`read_experiment` reads from one file, all realizations and signals
#: together: 2**27 (1 GiB of float64, 7 days of five signals at 50 Hz).
MAX_EXPERIMENT_ELEMENTS = 2**27


#: Most samples one signal of a design may have, all realizations with their transient
#: periods: as many as an experiment file of the five edge signals may hold within
#: :data:`MAX_EXPERIMENT_ELEMENTS`, ``R N (P_t + P) <= 2**27 // 5 = 26 843 545`` (205 MiB
#: of float64 a signal; 149 h at 50 Hz, 7.5 h at 1 kHz). The attributes of a design file
#: size the simulation and the spectra, so they are bounded before anything is computed.
MAX_DESIGN_SAMPLES = MAX_EXPERIMENT_ELEMENTS // len(SIGNAL_UNITS)


def check_seed(seed: object, what: str = "--seed") -> int:
    """``seed`` as an int if ``0 <= seed < 2**63`` (storable exactly as int64).

    Raises
    ------
    CubliError
        ``--seed must be an integer from 0 to 9223372036854775807, got ...``.
    """
    ok = isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_))
    if not ok or not 0 <= int(seed) < SEED_LIMIT:
        raise CubliError(f"{what} must be an integer from 0 to {SEED_LIMIT - 1} (2**63 - 1), "
                         f"got {seed!r}")
    return int(seed)


def write_design_group(parent: h5py.Group, design: Design) -> h5py.Group:
    """Write ``design`` as the ``/design`` group of an open file."""
    g = parent.create_group("design")
    g.attrs["fs"] = design.fs
    g.attrs["samples_per_period"] = design.samples_per_period
    g.attrs["periods"] = design.periods
    g.attrs["transient_periods"] = design.transient_periods
    g.attrs["realizations"] = design.realizations
    if design.seed is not None:
        g.attrs["seed"] = np.int64(check_seed(design.seed, "the design's seed"))
    g.attrs["tool_version"] = __version__
    for k, v in design.extra.items():
        g.attrs[k] = v if not isinstance(v, (dict, list)) else json.dumps(v)
    g.create_dataset("lines", data=design.lines.astype(np.int64))
    g.create_dataset("amplitudes", data=design.amplitudes)
    g.create_dataset("phases", data=design.phases)
    # one realization at a time (a long design's periods would be two arrays of its size)
    r = g.create_dataset("r", shape=(design.realizations, design.samples_per_period),
                         dtype=float)
    for i in range(design.realizations):
        r[i] = multisine(design.lines, design.amplitudes, design.phases[i],
                         design.samples_per_period)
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
    _check_design_size(g, N, P, Pt, R)
    lines = read_array(g, "lines", ndim=1, kind="i")
    amps = read_array(g, "amplitudes", ndim=1, shape=(lines.size,))
    phases = read_array(g, "phases", ndim=2, shape=(R, lines.size))
    det = read_array(g, "detection_lines", ndim=1, kind="i", required=False)
    seed = _attr(g, "seed", int, required=False)
    if seed is not None and not 0 <= seed < SEED_LIMIT:
        raise CubliError(f"{_where(g)}: attribute 'seed' is {seed}, outside 0 .. 2**63 - 1")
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
    ds = safe_child(g, "r", h5py.Dataset, required=False)
    if ds is not None:
        from cubli_sysid.excitation.multisine import multisine

        # the checks of read_array, then /design/r read and compared with design.r() row
        # by row (no (R, N) array in memory); NaN fails "<="
        if ds.ndim != 2:
            raise CubliError(f"{_where(ds)}: expected 2-D data, got shape {ds.shape}")
        if tuple(ds.shape) != (R, N):
            raise CubliError(f"{_where(ds)}: expected shape {(R, N)}, got {ds.shape}")
        if ds.dtype.kind not in "fiu" or ds.dtype.names is not None:
            raise CubliError(f"{_where(ds)}: expected numeric data, got dtype {ds.dtype}")
        diff, top = 0.0, 1.0
        for i in range(R):
            ref = multisine(design.lines, design.amplitudes, design.phases[i:i + 1], N)[0]
            d = float(np.max(np.abs(np.asarray(ds[i], dtype=np.float64) - ref)))
            diff = max(diff, d) if d == d else float("inf")  # NaN: a mismatch
            top = max(top, float(ref.max()), -float(ref.min()))
        if not diff <= 1e-9 * top:
            raise CubliError(
                f"{_where(g)}/r does not match lines, amplitudes and phases of the design"
            )
    return design


def _check_design_size(g: h5py.Group, N: int, P: int, Pt: int, R: int) -> None:
    """Refuse design attributes that would make the reader or a simulation allocate
    without bound (checked before any array is read)."""
    where = _where(g)
    for name, v, lo in (("samples_per_period", N, 4), ("periods", P, 1),
                        ("transient_periods", Pt, 0), ("realizations", R, 1)):
        if v < lo:
            raise CubliError(f"{where}: attribute {name!r} is {v}; it must be >= {lo}")
    total = R * N * (Pt + P)
    if total > MAX_DESIGN_SAMPLES:
        raise CubliError(f"{where}: R N (P_t + P) = {R} x {N} x {Pt + P} = {total} samples "
                         f"per signal is more than this tool handles ({MAX_DESIGN_SAMPLES})")
    for name in ("lines", "detection_lines"):
        shape = dataset_shape(g, name, required=name == "lines")
        if shape is not None and len(shape) == 1 and shape[0] >= N / 2:
            raise CubliError(f"{where}/{name}: {shape[0]} lines do not fit below N/2 = "
                             f"{N / 2:g} (samples_per_period {N})")


def write_design(path: str | Path, design: Design, force: bool = False) -> Path:
    """Write a design file (root attributes ``schema``, ``schema_version``, group ``/design``)."""
    with atomic_output(path, force=force) as tmp:
        with memory_h5(tmp) as fh:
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


def write_experiment(path: str | Path, exp: Experiment, force: bool = False,
                     inputs: Sequence[str | Path] = ()) -> Path:
    """Write an experiment HDF5 file (layout in ``docs/simulator.md``)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with memory_h5(tmp) as fh:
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


def json_object_attr(obj: h5py.HLObject, name: str, path: str | Path) -> dict:
    """A string attribute holding a JSON object (``metadata``, ``quality``), parsed; ``{}``
    when absent.

    Raises
    ------
    CubliError
        Not a string, not valid JSON, or JSON of another type than an object
        (``metadata = "[1]"``): the readers use its entries by name.
    """
    text = _attr(obj, name, str, required=False, default=None)
    if text is None:
        return {}
    where = f"{path}:{obj.name}" if obj.name != "/" else str(path)
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CubliError(f"{where}: attribute {name!r} is not valid JSON "
                         f"({getattr(exc, 'msg', 'nested too deeply')})") from None
    if not isinstance(doc, dict):
        raise CubliError(f"{where}: attribute {name!r} must hold a JSON object, not "
                         f"{json_kind(doc)} {_short(text)}")
    if json_depth(doc) > MAX_JSON_DEPTH:
        raise CubliError(f"{where}: attribute {name!r} nests deeper than {MAX_JSON_DEPTH} "
                         "levels")
    return doc


#: Deepest nesting of objects and arrays accepted in a JSON attribute or file.
MAX_JSON_DEPTH = 32


def json_depth(doc: object) -> int:
    """Nesting depth of a parsed JSON value (0 for a scalar), computed without recursion."""
    depth, level = 0, [(doc, 0)]
    while level:
        v, d = level.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            depth = max(depth, d + 1)
            level.extend((x, d + 1) for x in v)
    return depth


def json_kind(v: object) -> str:
    """The JSON type of a parsed value, for messages ("an array", "a string"...)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    return {str: "a string", list: "an array", dict: "an object"}.get(type(v), type(v).__name__)


def _short(text: str, n: int = 40) -> str:
    """``text`` cut to ``n`` characters for a message."""
    return repr(text if len(text) <= n else text[:n] + "...")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def is_experiment_file(path: str | Path) -> bool:
    """True if ``path`` is an HDF5 file with the experiment schema attribute."""
    from cubli_sysid.io.h5safe import heaps_ok

    if not heaps_ok(path):
        return False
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
    metadata = json_object_attr(fh, "metadata", path)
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
        _check_experiment_size(path, rg, keys, wanted)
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


def _check_experiment_size(path: str | Path, rg: h5py.Group, keys: Sequence[str],
                           wanted: Sequence[str] | None) -> None:
    """Refuse, before reading, an experiment whose signals together exceed
    :data:`MAX_EXPERIMENT_ELEMENTS` (chunked fill values take almost no disk)."""
    total = 0
    for k in keys:
        g = safe_child(rg, k, h5py.Group)
        for name in wanted if wanted is not None else [s for s in SIGNAL_UNITS if s in g]:
            shape = dataset_shape(g, name, required=False)
            total += int(np.prod(shape)) if shape is not None else 0
    if total > MAX_EXPERIMENT_ELEMENTS:
        raise CubliError(f"{path}: its signals hold {total} samples in all, more than this "
                         f"tool reads at once ({MAX_EXPERIMENT_ELEMENTS})")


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
        x = self.unchecked(name)
        if not np.isfinite(x.sum()) and not np.all(np.isfinite(x)):  # finite sum: all finite
            bad = int(np.flatnonzero(~np.isfinite(x))[0])
            raise CubliError(f"{self._path}: {self._g.name}/{name}: non-finite value at "
                             f"sample {bad}")
        return x

    def unchecked(self, name: str) -> np.ndarray:
        """Signal ``name`` checked like ``rz[name]`` except for its values: for a consumer
        that proves them finite itself (the estimator, from its spectra) and reads
        ``rz[name]`` for the error when they are not."""
        if name not in self._names:
            raise KeyError(name)
        return read_array(self._g, name, ndim=1)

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
    design_r: np.ndarray | None = None  # (not read: /design/r is checked by the reader)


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
        reals = []
        for k in keys:
            if not k.isdigit():
                raise CubliError(f"{path}: /realizations/{k}: group names must be 0, 1, 2, ...")
            g = safe_child(rg, k, h5py.Group)
            for name in signals:
                if name not in g:
                    raise CubliError(f"{path}: /realizations/{k}: missing {name!r}")
            reals.append(LazyRealization(g, path, signals))
        yield ExperimentHandle(design, fs, metadata, tuple(keys), tuple(reals))
