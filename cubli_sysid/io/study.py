"""Monte Carlo study files (``cubli-sysid montecarlo``): HDF5, rewritten whole as runs
finish.

Layout (``schema = "cubli-sysid/study"``, ``schema_version = 1``):

- root attributes: ``schema``, ``schema_version``, ``tool_version``, ``settings`` (JSON:
  everything that fixes the numbers of the study: model, design SHA-256, true plant,
  prior, simulator, estimate and fit options, seed, runs, free parameters, fitted
  elements);
- ``/design`` (``/design3d`` for a corner design): the design, as in a design file;
- ``/runs``: one dataset per column of :class:`cubli_sysid.fit.study.StudyRuns`, row
  ``i`` = run ``i`` (``status`` 0 pending, 1 done, 2 failed), with attributes ``free``
  and ``plant_names`` (JSON lists);
- ``/f``: the frequencies of the FRF lines [Hz].

Each write builds the whole file in memory and replaces the previous one atomically
(:func:`cubli_sysid.io.files.atomic_output`), so the file on disk is always a complete
study of the runs done so far: an interrupted study can be resumed from it. Nothing in
the file depends on the time or the number of workers, so the same study gives the
same bytes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.fit.study import StudyRuns
from cubli_sysid.io.design3d import read_design3d_group, write_design3d_group
from cubli_sysid.io.files import atomic_output
from cubli_sysid.io.h5safe import _attr, heaps_ok, memory_h5, open_h5, read_array, safe_child
from cubli_sysid.io.hdf5 import json_object_attr, read_design_group, write_design_group

#: Schema of a study file.
STUDY_SCHEMA = "cubli-sysid/study"
STUDY_SCHEMA_VERSION = 1

#: Columns stored as strings, as booleans.
_TEXT = ("verdict", "message")
_BOOL = ("within_nonlinear", "nonlinear", "realization_level", "converged")

#: Largest number of runs a study file may hold.
MAX_RUNS = 10**7


@dataclass(frozen=True)
class StudyFile:
    """The content of a study file."""

    settings: dict
    design: Any
    runs: StudyRuns
    f: np.ndarray


def write_study(path: str | Path, study: StudyFile, force: bool = False,
                inputs: tuple = ()) -> Path:
    """Write (or replace, with ``force``) a study file atomically."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with memory_h5(tmp) as fh:
            fh.attrs["schema"] = STUDY_SCHEMA
            fh.attrs["schema_version"] = STUDY_SCHEMA_VERSION
            fh.attrs["tool_version"] = __version__
            fh.attrs["settings"] = json.dumps(study.settings, sort_keys=True)
            if isinstance(study.design, Design):
                write_design_group(fh, study.design)
            else:  # a multi-input (corner) design
                write_design3d_group(fh, study.design)
            fh.create_dataset("f", data=np.asarray(study.f, dtype=np.float64))
            g = fh.create_group("runs", track_order=True)
            g.attrs["free"] = json.dumps(list(study.runs.free))
            g.attrs["plant_names"] = json.dumps(list(study.runs.plant_names))
            for col in StudyRuns.columns():
                a = getattr(study.runs, col)
                if col in _TEXT:
                    a = np.array([str(x) for x in a], dtype=h5py.string_dtype())
                elif col in _BOOL:
                    a = np.asarray(a, dtype=np.int8)
                g.create_dataset(col, data=a)
    return Path(path)


def is_study_file(path: str | Path) -> bool:
    """Whether ``path`` is an HDF5 file with the study schema (False for anything else,
    without opening a FIFO or a device: the caller's reader refuses those by name)."""
    import stat

    try:
        if not stat.S_ISREG(Path(path).stat().st_mode) or not heaps_ok(path):
            return False
        with h5py.File(path, "r") as fh:
            return fh.attrs.get("schema") == STUDY_SCHEMA
    except (OSError, ValueError):
        return False


def read_study(path: str | Path) -> StudyFile:
    """Read and check a study file.

    Raises
    ------
    CubliError
        Not a study file, a newer schema, or inconsistent columns.
    """
    with open_h5(path, "study file") as fh:
        if _attr(fh, "schema", str, required=False) != STUDY_SCHEMA:
            raise CubliError(f"{path}: not a study file (written by cubli-sysid montecarlo)")
        version = _attr(fh, "schema_version", int)
        if version > STUDY_SCHEMA_VERSION:
            raise CubliError(f"{path}: study schema version {version} is newer than this "
                             f"tool's {STUDY_SCHEMA_VERSION}; update cubli-sysid")
        settings = json_object_attr(fh, "settings", path)
        if safe_child(fh, "design3d", h5py.Group, required=False) is not None:
            design = read_design3d_group(safe_child(fh, "design3d", h5py.Group))
        else:
            design = read_design_group(safe_child(fh, "design", h5py.Group))
        f = read_array(fh, "f", ndim=1)
        g = safe_child(fh, "runs", h5py.Group)
        free = _json_list(g, "free", path)
        names = _json_list(g, "plant_names", path)
        cols = {}
        for col in StudyRuns.columns():
            if col in _TEXT:
                ds = safe_child(g, col, h5py.Dataset)
                if ds.ndim != 1 or ds.size > MAX_RUNS or ds.dtype.kind not in "SO":
                    raise CubliError(f"{path}: /runs/{col}: expected 1-D strings")
                cols[col] = np.array([x.decode("utf-8", "replace") if isinstance(x, bytes)
                                      else str(x) for x in ds[()]], dtype=object)
            else:
                kind = "c" if col == "G" else "i" if col in _BOOL + ("status", "sim_seed") \
                    else "f"
                cols[col] = read_array(g, col, kind=kind, max_elements=MAX_RUNS * 1000)
    runs = _check_runs(cols, free, names, f, path)
    _check_settings(settings, runs, path)
    return StudyFile(settings, design, runs, f)


def study_tool_version(path: str | Path) -> str:
    """The ``tool_version`` root attribute of a study file ("" when absent)."""
    with open_h5(path, "study file") as fh:
        return _attr(fh, "tool_version", str, required=False, default="") or ""


def _check_settings(settings: dict, runs: StudyRuns, path: str | Path) -> None:
    """The settings a report and a resume use: a known model, its outputs, a prior table
    and the number of runs stored (one-line CubliError naming the key)."""
    from cubli_sysid.models import MODELS

    model = MODELS.get(settings.get("model")) if isinstance(settings.get("model"), str) \
        else None
    if model is None:
        raise CubliError(f"{path}: settings: model {settings.get('model')!r} is not one of "
                         f"{', '.join(MODELS)}")
    fitted = settings.get("fitted")
    if not (isinstance(fitted, list) and fitted and all(o in model.outputs for o in fitted)):
        raise CubliError(f"{path}: settings: fitted {fitted!r} is not a list of the "
                         f"{model.name} model's outputs")
    if settings.get("prior") is not None and not isinstance(settings.get("prior"), dict):
        raise CubliError(f"{path}: settings: prior must be a table")
    n = settings.get("runs")
    if isinstance(n, bool) or not isinstance(n, int) or n != runs.status.size:
        raise CubliError(f"{path}: settings: runs {n!r} is not the {runs.status.size} runs "
                         "stored")


def _json_list(g: h5py.Group, name: str, path: str | Path) -> list[str]:
    try:
        v = json.loads(_attr(g, name, str))
    except json.JSONDecodeError:
        v = None
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise CubliError(f"{path}: /runs attribute {name!r} is not a JSON list of names")
    return v


def _check_runs(cols: dict, free: list[str], names: list[str], f: np.ndarray,
                path: str | Path) -> StudyRuns:
    """The columns as :class:`StudyRuns`, their shapes checked against each other."""
    N = cols["status"].shape[0] if cols["status"].ndim == 1 else -1
    n, P = len(free), len(names)
    want = {"plant": (N, P), "truth": (N, n), "estimate": (N, n), "std": (N, n),
            "crb": (N, n)}
    for col, a in cols.items():
        shape = want.get(col, (N,) if col != "G" else None)
        if col == "G":
            ok = a.ndim == 3 and a.shape[0] == N and a.shape[2] == f.size
        else:
            ok = a.shape == shape
        if N < 0 or not ok:
            raise CubliError(f"{path}: /runs/{col} has shape {a.shape}, inconsistent with "
                             f"{N} runs, {n} free parameters and {f.size} lines")
    if not np.isin(cols["status"], (0, 1, 2)).all():
        raise CubliError(f"{path}: /runs/status holds codes other than 0, 1, 2")
    cols["status"] = cols["status"].astype(np.int8)
    for col in _BOOL:
        cols[col] = cols[col].astype(bool)
    return StudyRuns(tuple(free), tuple(names), **cols)
