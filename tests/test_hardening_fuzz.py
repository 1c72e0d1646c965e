"""Fuzzing (issue 15): hostile values in every attribute of FRF, design and experiment
HDF5 files and in every JSON field the readers use (FRF ``quality``, experiment
``metadata``, the fit JSON), under resource limits (:mod:`hostile`).

Each mutated file goes through the commands that read it (``fit``, ``simulate``,
``estimate``) in one limited child per family, and through the report's builder
(:func:`cubli_sysid.report.build.collect_report`, what ``report`` runs before drawing).
The contract: a clean success or a one-line refusal (exit 2; for the builder a
CubliError), never a traceback, an internal error, a hang or a partial output; and the
attributes that define the data (sample rate, N, R, P) are never accepted with a hostile
value (that would be a silently wrong result).

The fast suite runs a fixed eighth of each family's cases, chosen so that every hostile
value and every attribute is tried; ``pytest -m slow`` runs all of them.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hostile import assert_clean, run_batch

from cubli_sysid.errors import CubliWarning

DELETE = object()

#: Hostile attribute values: every type and every edge a reader can meet.
ATTR_VALUES: dict[str, object] = {
    "deleted": DELETE, "zero": 0, "negative": -1, "huge-int": 2**62,
    "uint64-max": np.uint64(2**64 - 1), "nan": np.nan, "inf": np.inf, "fraction": 0.5,
    "tiny": 1e-300, "empty-text": "", "text": "x", "bad-utf8": np.bytes_(b"\xff\xfe"),
    "int-array": np.array([1, 2]), "empty-array": np.array([], dtype=float),
    "text-array": np.array(["a", "b"], dtype=h5py.string_dtype()), "bool": np.bool_(True),
}

#: Hostile JSON values of a field.
JSON_VALUES: dict[str, object] = {
    "deleted": DELETE, "null": None, "int": 5, "negative": -1, "huge": 1e308,
    "big-int": 10**400, "text": "x", "empty-text": "", "empty-list": [], "int-list": [1],
    "text-list": ["a"], "empty-object": {}, "object": {"a": 1}, "bool": True,
    "nested": [[[[{"a": [None]}]]]],
}

#: Attributes that define the data: a hostile value must be refused, never used.
CRITICAL = {("frf", "fs"), ("frf", "samples_per_period"), ("frf", "realizations"),
            ("frf", "periods"), ("design", "fs"), ("design", "samples_per_period"),
            ("design", "periods"), ("design", "realizations")}

#: Of the cases, the fast suite runs those with ``index % STRIDE == 0``.
STRIDE = 8


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A random-odd design, its experiment, FRF (with detection lines) and fit."""
    from cubli_sysid.edge.simulation import simulate_edge
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.io.hdf5 import write_design, write_experiment
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.fit import run_fit

    d = tmp_path_factory.mktemp("fuzz")
    design = design_multisine(fs=50, f_min=1, f_max=10, df=1, realizations=2, periods=4,
                              transient_periods=2, lines="random-odd", seed=2)
    write_design(d / "design.h5", design)
    write_experiment(d / "exp.h5", simulate_edge(design, seed=3).experiment)
    with warnings.catch_warnings():  # the short design's residual transient
        warnings.simplefilter("ignore", CubliWarning)
        estimate_logs([d / "exp.h5"], output=d / "frf.h5")
    run_fit(d / "frf.h5", d / "fit.json", n_starts=1)
    return d


def selected(cases: list, full: bool) -> list:
    """All cases, or the fast suite's eighth: the stride walks over the values of
    consecutive targets, so each value and each target is met."""
    return cases if full else [c for i, c in enumerate(cases) if i % STRIDE == 0]


def attr_cases(targets: list[tuple[str, str]]) -> list[tuple[str, str, str]]:
    """(group, attribute, value name) for every target and value, the value order turned
    by one per target so that a stride over the list meets every value."""
    names = list(ATTR_VALUES)
    return [(g, a, names[(k + i) % len(names)])
            for i, (g, a) in enumerate(targets) for k in range(len(names))]


def mutate_attr(src: Path, dst: Path, group: str, name: str, value) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as fh:
        obj = fh[group]
        if value is DELETE:
            if name in obj.attrs:
                del obj.attrs[name]
        else:
            obj.attrs[name] = value
    return dst


def check_jobs(work: Path, jobs: list[dict], outputs: list[str | None],
               critical: list[bool]) -> tuple[int, int]:
    """Run the jobs in one limited child and check each; returns (cases, refused)."""
    res = run_batch(jobs, cwd=work, job_timeout=30)
    refused = 0
    for job, r, out, crit in zip(jobs, res, outputs, critical, strict=True):
        if "cli" in job:
            assert_clean(r)
            ok = r["code"] == 0
            if not ok and out is not None:
                assert not (work / out).exists(), (job, r)
        else:
            assert r["status"] in ("ok", "refused"), (job, r["message"])
            ok = r["status"] == "ok"
        assert not (crit and ok), ("a hostile value of a defining attribute was used", job)
        refused += not ok
    assert not list(work.glob("*.part")) and not list(work.glob(".*.part"))
    return len(jobs), refused


def report_job(frf: str, fit: str | None = None, exp: str | None = None) -> dict:
    return {"call": "cubli_sysid.report.build:collect_report", "args": [frf, fit, exp]}


# --------------------------------------------------------------------------- HDF5 attributes

FRF_TARGETS = [("/", "schema_version"), ("/", "fs"), ("/", "tool_version"),
               ("frf", "fs"), ("frf", "samples_per_period"), ("frf", "realizations"),
               ("frf", "periods"), ("frf", "outputs"), ("frf", "inputs"), ("frf", "quality"),
               ("frf/detection", "signals"), ("design", "fs"), ("design", "samples_per_period"),
               ("design", "periods"), ("design", "transient_periods"), ("design", "realizations"),
               ("design", "seed")]


def run_frf_attrs(base: Path, work: Path, full: bool) -> None:
    jobs, outs, crit = [], [], []
    for i, (g, a, v) in enumerate(selected(attr_cases(FRF_TARGETS), full)):
        name = f"frf-{i}.h5"
        mutate_attr(base / "frf.h5", work / name, g, a, ATTR_VALUES[v])
        hostile = v != "deleted" or (g, a) in CRITICAL
        jobs += [{"cli": ["fit", name, "-o", f"{name}.json", "--starts", "1"]},
                 report_job(name, "fit.json")]
        outs += [f"{name}.json", None]
        crit += [g == "frf" and (g, a) in CRITICAL and hostile, (g, a) in CRITICAL and hostile]
    check_jobs(work, jobs, outs, crit)


DESIGN_TARGETS = [("/", "schema"), ("/", "fs"), ("design", "fs"),
                  ("design", "samples_per_period"), ("design", "periods"),
                  ("design", "transient_periods"), ("design", "realizations"),
                  ("design", "seed"), ("design", "tool_version"), ("design", "phase_type"),
                  ("design/lines", "unit")]


def run_design_attrs(base: Path, work: Path, full: bool) -> None:
    jobs, outs, crit = [], [], []
    for i, (g, a, v) in enumerate(selected(attr_cases(DESIGN_TARGETS), full)):
        name = f"design-{i}.h5"
        mutate_attr(base / "design.h5", work / name, g, a, ATTR_VALUES[v])
        c = (g, a) in CRITICAL
        jobs += [{"cli": ["simulate", name, "-o", f"sim-{i}.h5", "--no-noise"]},
                 {"cli": ["estimate", "exp.h5", "--design", name, "-o", f"est-{i}.h5"]}]
        outs += [f"sim-{i}.h5", f"est-{i}.h5"]
        crit += [c, c]
    check_jobs(work, jobs, outs, crit)


EXPERIMENT_TARGETS = [("/", "schema"), ("/", "schema_version"), ("/", "fs"),
                      ("/", "tool_version"), ("/", "metadata"), ("design", "fs"),
                      ("design", "samples_per_period"), ("design", "periods"),
                      ("design", "realizations"), ("design", "seed"),
                      ("realizations/0/u", "unit"), ("realizations/1/omega_w", "unit")]


def run_experiment_attrs(base: Path, work: Path, full: bool) -> None:
    jobs, outs, crit = [], [], []
    for i, (g, a, v) in enumerate(selected(attr_cases(EXPERIMENT_TARGETS), full)):
        name = f"exp-{i}.h5"
        mutate_attr(base / "exp.h5", work / name, g, a, ATTR_VALUES[v])
        c = (g, a) in CRITICAL
        jobs += [{"cli": ["estimate", name, "-o", f"est-{i}.h5"]},
                 report_job("frf.h5", None, name)]
        outs += [f"est-{i}.h5", None]
        crit += [c, c]
    check_jobs(work, jobs, outs, crit)


# --------------------------------------------------------------------------- JSON fields


def json_cases(doc: dict, paths: list[tuple]) -> list[tuple[tuple, str]]:
    names = list(JSON_VALUES)
    return [(p, names[(k + i) % len(names)]) for i, p in enumerate(paths)
            for k in range(len(names))]


def set_json(doc: dict, path: tuple, value) -> dict:
    doc = json.loads(json.dumps(doc))
    *head, last = path
    obj = doc
    for k in head:
        obj = obj[k]
    if value is DELETE:
        if isinstance(obj, dict):
            obj.pop(last, None)
    else:
        obj[last] = value
    return doc


def fit_paths(fit: dict) -> list[tuple]:
    paths = [(k,) for k in fit if k not in ("schema",)]
    name = next(iter(fit["parameters"]))
    paths += [("parameters", name, k) for k in fit["parameters"][name]]
    for key in ("correlation", "validation", "uncertainty"):
        paths += [(key, k) for k in fit[key]]
    return paths


def run_fit_json(base: Path, work: Path, full: bool) -> None:
    fit = json.loads((base / "fit.json").read_text())
    jobs = []
    for i, (path, v) in enumerate(selected(json_cases(fit, fit_paths(fit)), full)):
        (work / f"fit-{i}.json").write_text(json.dumps(set_json(fit, path, JSON_VALUES[v])))
        jobs.append(report_job("frf.h5", f"fit-{i}.json"))
    check_jobs(work, jobs, [None] * len(jobs), [False] * len(jobs))


def run_quality_and_metadata_json(base: Path, work: Path, full: bool) -> None:
    with h5py.File(base / "frf.h5", "r") as fh:
        quality = json.loads(fh["frf"].attrs["quality"])
    with h5py.File(base / "exp.h5", "r") as fh:
        metadata = json.loads(fh.attrs["metadata"])
    q_paths = [(k,) for k in quality] + [("realizations", 0, k) for k in quality["realizations"][0]]
    m_paths = [(k,) for k in metadata]
    jobs = []
    cases = [("q", p, v) for p, v in json_cases(quality, q_paths)] + \
        [("m", p, v) for p, v in json_cases(metadata, m_paths)]
    for i, (kind, path, v) in enumerate(selected(cases, full)):
        name = f"{kind}-{i}.h5"
        if kind == "q":
            text = json.dumps(set_json(quality, path, JSON_VALUES[v]))
            mutate_attr(base / "frf.h5", work / name, "frf", "quality", text)
            jobs.append(report_job(name, "fit.json"))
        else:
            text = json.dumps(set_json(metadata, path, JSON_VALUES[v]))
            mutate_attr(base / "exp.h5", work / name, "/", "metadata", text)
            jobs += [report_job("frf.h5", "fit.json", name),
                     {"cli": ["estimate", name, "-o", f"est-{name}"]}]
    outs = [None if "call" in j else j["cli"][-1] for j in jobs]
    check_jobs(work, jobs, outs, [False] * len(jobs))


FAMILIES = {"frf-attributes": run_frf_attrs, "design-attributes": run_design_attrs,
            "experiment-attributes": run_experiment_attrs, "fit-json": run_fit_json,
            "quality-metadata-json": run_quality_and_metadata_json}


@pytest.fixture
def work(base, tmp_path):
    for name in ("design.h5", "exp.h5", "frf.h5", "fit.json"):
        shutil.copy(base / name, tmp_path / name)
    return tmp_path


@pytest.mark.parametrize("family", FAMILIES)
def test_fuzz_fast(family, base, work):
    FAMILIES[family](base, work, full=False)


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_fuzz_full(family, base, work):
    FAMILIES[family](base, work, full=True)


def test_the_fast_selection_covers_every_value_and_target():
    for targets in (FRF_TARGETS, DESIGN_TARGETS, EXPERIMENT_TARGETS):
        cases = selected(attr_cases(targets), full=False)
        assert {v for _, _, v in cases} == set(ATTR_VALUES)
        assert {(g, a) for g, a, _ in cases} == set(targets)
