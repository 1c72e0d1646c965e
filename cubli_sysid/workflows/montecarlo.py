"""``cubli-sysid montecarlo``: a Monte Carlo study of a design, run as tasks on Dask.

Every run simulates the design on the true plant (the study's, or one drawn from a prior
around it), estimates the FRF and fits it with the functions the ``simulate``,
``estimate`` and ``fit`` commands use, in memory. Runs are grouped into tasks of
several experiments (one batch simulation each). The tasks run on an embedded Dask
``LocalCluster`` (one worker process per core by default), on an existing cluster
(``scheduler="tcp://host:8786"``), or in this process (``workers=0``). Each run's seeds
derive from the study seed and the run index alone (:func:`cubli_sysid.fit.study.run_seeds`),
so the numbers do not depend on the workers, the tasks or the order they finish in.
The study file is rewritten (atomically) as tasks finish, at most once a second, and at
the end or on an interruption, so a study resumes from it (``resume=True``) to the same
numbers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import signal
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.edge.params import check_plausible_value
from cubli_sysid.edge.simulation import SimSettings, simulate_edge_batch
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.fit.estimator import UNCERTAINTY, fit_frf, resolve_free
from cubli_sysid.fit.study import (
    DONE,
    FAILED,
    PENDING,
    Prior,
    StudyRuns,
    StudyStats,
    draw_plant,
    parse_prior,
    run_seeds,
    summarize_runs,
    vec_rows,
)
from cubli_sysid.frf.data import OUTPUTS_DEFAULT
from cubli_sysid.frf.estimator import TRANSIENT, estimate_frf
from cubli_sysid.io.study import StudyFile, read_study, write_study
from cubli_sysid.models import PlantModel, get_model
from cubli_sysid.workflows.estimate import check_signals
from cubli_sysid.workflows.fit import NUMERICAL_ERRORS

#: Options of the fit (``--fit-option KEY=VALUE``): the ``fit`` command's flags.
FIT_OPTIONS = ("free", "fix", "outputs", "cost", "weight", "delay", "uncertainty", "starts")
#: Options of the estimate (``--estimate-option``).
ESTIMATE_OPTIONS = ("transient", "outputs")
#: Options of the simulator (``--sim-option``) per model: :class:`SimSettings` fields and
#: the ``simulate`` command's switches (edge), :class:`CornerSettings` fields (corner).
SIM_OPTIONS = {
    "edge": ("coulomb", "input_noise", "gyro_noise", "tilt_noise", "wheel_noise",
             "quantization", "delay", "initial_tilt", "substeps", "no_noise", "no_friction"),
    "corner": ("acc_noise", "gyro_noise", "wheel_noise", "input_noise", "lead_in",
               "substeps"),
}

#: Seconds between two writes of the study file while runs finish.
CHECKPOINT_S = 1.0


# --------------------------------------------------------------------------- options


def parse_options(items: Sequence[str], known: Sequence[str], what: str) -> dict[str, str]:
    """``KEY=VALUE`` items (also ``--key=value``, ``--key value`` and a bare ``--flag``
    for true; ``-`` and ``_`` alike) as ``{key: value}``.

    ``fix`` may repeat (its values are joined by commas); any other key given twice is a
    CubliError, as is a key not in ``known``.
    """
    out: dict[str, str] = {}
    for item in items:
        text = item.strip()
        if text.startswith("--"):
            text = text[2:]
            key, sep, value = text.partition("=")
            if not sep:
                key, _, value = text.partition(" ")
                value = value.strip() or "true"
        else:
            key, sep, value = text.partition("=")
            if not sep:
                raise CubliError(f"{what}: expected KEY=VALUE, got {item!r}")
        key = key.strip().replace("-", "_")
        if key not in known:
            raise CubliError(f"{what}: unknown option {key!r}; known: "
                             f"{', '.join(k.replace('_', '-') for k in known)}")
        if key in out and key != "fix":
            raise CubliError(f"{what}: {key} is given twice")
        out[key] = f"{out[key]},{value.strip()}" if key in out else value.strip()
    return out


def _bool(text: str, what: str) -> bool:
    low = text.lower()
    if low in ("true", "yes", "1", "on"):
        return True
    if low in ("false", "no", "0", "off"):
        return False
    raise CubliError(f"{what}: expected true or false, got {text!r}")


def _number(text: str, what: str, kind: type = float) -> float:
    try:
        v = kind(text)
    except ValueError:
        raise CubliError(f"{what}: not {'an integer' if kind is int else 'a number'}: "
                         f"{text!r}") from None
    if not math.isfinite(v):
        raise CubliError(f"{what}: not a finite number: {text!r}")
    return v


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _name_list(text: str, what: str, noun: str, known: Sequence[str]) -> list[str]:
    """The comma-separated names of option ``what``: at least one, none twice (``known``:
    the choices, for the message)."""
    names = _names(text)
    if not names:
        raise CubliError(f"{what}: no {noun} given; a comma-separated list of "
                         f"{', '.join(known)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CubliError(f"{what}: {', '.join(twice)} listed twice")
    return names


def fit_kwargs(options: Mapping[str, str], model: PlantModel) -> dict[str, Any]:
    """The :func:`fit_frf` keyword arguments of ``--fit-option`` values (as ``fit``) for
    ``model``."""
    kw: dict[str, Any] = {}
    for key, value in options.items():
        what = f"--fit-option {key}"
        if key in ("free", "outputs"):
            kw[key] = _name_list(value, what, "parameter" if key == "free" else "output",
                                 model.fit_parameters if key == "free" else model.outputs)
        elif key == "fix":
            fixed = {}
            for part in _names(value):
                name, sep, v = part.partition("=")
                if not sep:
                    raise CubliError(f"{what}: expected NAME=VALUE, got {part!r}")
                fixed[name.strip()] = _number(v, f"{what} {name.strip()}")
            kw["fixed"] = fixed
        elif key == "delay":
            kw["delay"] = _bool(value, what)
        elif key == "starts":
            kw["n_starts"] = int(_number(value, what, int))
            if kw["n_starts"] < 1:
                raise CubliError(f"{what}: at least 1")
        else:
            choices = {"cost": ("auto", "sml", "paper"), "weight": ("auto", "total", "noise"),
                       "uncertainty": UNCERTAINTY}[key]
            if value not in choices:
                raise CubliError(f"{what}: choose {', '.join(choices)}, got {value!r}")
            kw[key] = value
    return kw


def sim_settings(options: Mapping[str, str], params_has_friction: bool,
                 prior: Prior) -> SimSettings:
    """The simulator settings of ``--sim-option`` values (as ``simulate``).

    The Coulomb friction is the plant's ``C_c`` when the parameter file gives it or the
    prior draws it, else the simulator default; likewise the delay is the plant's ``tau``.
    """
    changes: dict[str, Any] = {}
    for key, value in options.items():
        what = f"--sim-option {key}"
        if key in ("no_noise", "no_friction"):
            continue
        changes[key] = int(_number(value, what, int)) if key == "substeps" \
            else _number(value, what)
    no_noise = _bool(options.get("no_noise", "false"), "--sim-option no-noise")
    no_friction = _bool(options.get("no_friction", "false"), "--sim-option no-friction")
    if no_friction and changes.get("coulomb"):
        raise CubliError("--sim-option coulomb contradicts no-friction")
    if no_noise:  # as simulate: a noise level given with no-noise is a contradiction
        for key in ("input_noise", "gyro_noise", "tilt_noise", "wheel_noise"):
            if changes.get(key):
                raise CubliError(f"--sim-option {key.replace('_', '-')} contradicts no-noise")
    drawn = {e.name for e in prior.entries}
    if no_friction:
        changes["coulomb"] = 0.0
    elif "coulomb" not in changes and (params_has_friction or "C_c" in drawn):
        changes["coulomb"] = None
    try:
        settings = dataclasses.replace(SimSettings(), **changes)
    except CubliError as exc:
        raise CubliError(str(exc).replace("simulation setting ", "--sim-option ")) from None
    return settings.without_noise() if no_noise else settings


def corner_settings(options: Mapping[str, str]) -> Any:
    """The corner simulator's settings of ``--sim-option`` values (as ``simulate --mode
    corner``)."""
    from cubli_sysid.corner.simulation import CornerSettings

    changes = {k: int(_number(v, f"--sim-option {k}", int)) if k == "substeps"
               else _number(v, f"--sim-option {k}") for k, v in options.items()}
    try:
        return dataclasses.replace(CornerSettings(), **changes)
    except CubliError as exc:
        raise CubliError(str(exc).replace("corner settings: ", "--sim-option ")) from None


# --------------------------------------------------------------------------- the runs


@dataclass(frozen=True)
class StudySpec:
    """Everything a task needs to compute its runs (sent to the workers).

    Attributes
    ----------
    model : str
        Model name (:data:`cubli_sysid.models.MODELS`).
    design : Design
    plant : object
        The study's true plant (parameters of the model).
    controller : object
        Parameters the controller is designed from.
    settings : SimSettings
    prior : Prior
    seed : int
        Study seed.
    transient, outputs
        Estimate options (:func:`estimate_frf`).
    fit : dict
        :func:`fit_frf` keyword arguments.
    start : object
        Start (and nominal) parameters of the fit.
    free : tuple of str
        Fitted parameters.
    fitted : tuple of str
        Fitted FRF outputs (for every input).
    layout : ImuLayout or None
        The corner's IMU layout (None on the edge).
    """

    model: str
    design: Design
    plant: Any
    controller: Any
    settings: SimSettings
    prior: Prior
    seed: int
    transient: str
    outputs: tuple[str, ...]
    fit: dict
    start: Any
    free: tuple[str, ...]
    fitted: tuple[str, ...]
    layout: Any = None


def run_batch(spec: StudySpec, indices: Sequence[int]) -> list[tuple[int, dict]]:
    """Simulate, estimate and fit the runs ``indices`` of a study (one Dask task).

    Returns ``(index, record)`` pairs (:meth:`StudyRuns.set_run` records). A run whose
    simulation falls or whose estimate or fit is refused (a CubliError or a numerical
    failure) is recorded as failed with the message; the others are fitted.
    """
    model = get_model(spec.model)
    names = tuple(model.as_dict(spec.plant))
    seeds, plants, drawn = [], [], []
    for i in indices:
        sim_seed, rng = run_seeds(spec.seed, int(i))
        seeds.append(sim_seed)
        values = draw_plant(spec.prior, model.as_dict(spec.plant), rng)
        drawn.append([values[n] for n in names])
        try:
            plants.append(model.with_values(spec.plant, values) if spec.prior.entries
                          else spec.plant)
        except CubliError as exc:  # a drawn value the model refuses
            plants.append(f"plant drawn from the prior: {exc}")
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sims = _simulate(spec, seeds, plants)
        for i, seed, plant, sim, row in zip(indices, seeds, plants, sims, drawn, strict=True):
            base = {"sim_seed": seed, "plant": row}
            if isinstance(sim, str):
                out.append((int(i), {**base, "status": FAILED, "message": sim}))
                continue
            try:
                rec = _estimate_and_fit(spec, model, sim, plant)
            except CubliError as exc:
                rec = {"status": FAILED, "message": f"estimate or fit: {exc}"}
            except NUMERICAL_ERRORS as exc:
                rec = {"status": FAILED, "message": f"estimate or fit failed numerically "
                                                    f"({type(exc).__name__}: {exc})"}
            out.append((int(i), {**base, **rec}))
    return out


def _simulate(spec: StudySpec, seeds: list[int], plants: list) -> list:
    """The simulations of a task (a run's entry is its error message if it fell, or if its
    plant is one: a draw the model refused): one batch when the plant is common, else one
    simulation per run."""
    def one(group_seeds: list[int], plant) -> list:  # noqa: ANN001
        try:
            if spec.model == "corner":
                from cubli_sysid.corner.simulation import simulate_corner_batch

                return simulate_corner_batch(spec.design, group_seeds, plant, spec.settings,
                                             controller_params=spec.controller,
                                             layout=spec.layout)
            return simulate_edge_batch(spec.design, group_seeds, plant, spec.controller,
                                       spec.settings)
        except (CubliError, *NUMERICAL_ERRORS) as exc:
            if len(group_seeds) > 1:  # which run fell: each alone
                return [x for s in group_seeds for x in one([s], plant)]
            return [f"simulation: {exc}"]

    if not spec.prior.entries:
        return one(seeds, spec.plant)
    return [p if isinstance(p, str) else one([s], p)[0]
            for s, p in zip(seeds, plants, strict=True)]


def _estimate_and_fit(spec: StudySpec, model: PlantModel, sim: Any, plant: Any) -> dict:
    """A run's record from its simulation: :func:`estimate_frf` and :func:`check_signals`
    as ``estimate`` (corner: :func:`estimate_corner_frf`, as ``estimate`` of corner logs),
    :func:`fit_frf` as ``fit``. The truth is the simulator's linearised plant (edge), or
    the plant itself (corner: no Coulomb friction)."""
    if spec.model == "corner":  # estimate_corner_logs's path, on the realizations
        from cubli_sysid.io.corner_ingest import CornerExperiments, estimate_corner_frf

        d = spec.design
        exps = [[{} for _ in range(d.experiments)] for _ in range(d.realizations)]
        for info, sig in zip(sim.info, sim.realizations, strict=True):
            exps[info["realization"]][info["experiment"]] = sig
        frf = estimate_corner_frf(CornerExperiments(d, exps, {}), outputs=spec.outputs,
                                  transient=spec.transient)
        truth = {n: model.value(plant, n) for n in spec.free}
    else:
        with np.errstate(all="ignore"):
            frf = estimate_frf(spec.design, sim.experiment.realizations, outputs=spec.outputs,
                               transient=spec.transient)
            check_signals(frf)
        truth = sim.experiment.metadata["true_params_linear"]
    res = fit_frf(frf, start=spec.start, nominal=spec.start, model=model, **spec.fit)
    rows = vec_rows(frf.outputs, frf.nu, spec.fitted)
    G = np.transpose(frf.G, (1, 0, 2)).reshape(frf.ny * frf.nu, -1)[rows]
    u, v = res.uncertainty, res.validation
    return {
        "status": DONE, "truth": [truth[n] for n in spec.free],
        "estimate": [model.value(res.params, n) for n in spec.free],
        "std": [res.std[n] for n in spec.free],
        "crb": [res.crb_std.get(n, np.nan) for n in spec.free], "t95": u["t95"],
        "cost": res.cost, "expected_cost": res.expected_cost, "cost_std": res.cost_std,
        "z": res.cost_z, "verdict": res.verdict,
        "within_nonlinear": bool(v["within_nonlinear"]), "nonlinear": bool(v["nonlinear"]),
        "realization_level": u["method"] == "realizations",
        "converged": bool(res.converged), "G": G, "message": "",
    }


# --------------------------------------------------------------------------- statistics


def summarize_study(study: StudyFile) -> StudyStats:
    """The figures of a study file (:func:`cubli_sysid.fit.study.summarize_runs`)."""
    return summarize_runs(study.runs, study.settings, study.f, study.design.fs)


# --------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class StudyResult:
    """What :func:`run_study` did: the study, its figures, and the runs of this call."""

    path: Path
    study: StudyFile
    stats: StudyStats
    computed: int
    complete: bool
    workers: int
    seconds: float


def prepare_study(
    design_path: str | Path,
    *,
    params_path: str | Path | None = None,
    prior_path: str | Path | None = None,
    controller_params_path: str | Path | None = None,
    runs: int = 100,
    seed: int = 0,
    fit_options: Sequence[str] = (),
    estimate_options: Sequence[str] = (),
    sim_options: Sequence[str] = (),
) -> tuple[StudySpec, dict]:
    """The task spec and the settings (the file's ``settings``) of a study, from files and
    options; every option is checked here, before any run."""
    from cubli_sysid.io.design3d import read_any_design
    from cubli_sysid.io.files import load_toml, sha256_file
    from cubli_sysid.io.hdf5 import check_seed

    seed = check_seed(seed)
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= 10**6:
        raise CubliError(f"--runs must be an integer from 1 to 1000000, got {runs!r}")
    design = read_any_design(design_path)
    kind = "edge" if isinstance(design, Design) else "corner"
    model = get_model(kind)
    nominal, plant, ctrl, layout = _plants(kind, params_path, controller_params_path)
    prior = (parse_prior(load_toml(prior_path, "prior file"), tuple(model.param_info),
                         str(prior_path)) if prior_path else Prior())
    fopts = parse_options(fit_options, FIT_OPTIONS, "--fit-option")
    eopts = parse_options(estimate_options, ESTIMATE_OPTIONS, "--estimate-option")
    sopts = parse_options(sim_options, SIM_OPTIONS[kind], "--sim-option")
    if kind == "edge":
        has_cc = bool(params_path) and "C_c" in (
            load_toml(params_path, "parameter file").get("parameters") or {})
        settings = sim_settings(sopts, has_cc, prior)
    else:
        from cubli_sysid.corner.design import CornerDesign

        design = CornerDesign.of(design)
        settings = corner_settings(sopts)
    kw = fit_kwargs(fopts, model)
    transient = eopts.get("transient", "lpm")
    if transient not in TRANSIENT:
        raise CubliError(f"--estimate-option transient: choose {', '.join(TRANSIENT)}")
    outputs = (tuple(_name_list(eopts["outputs"], "--estimate-option outputs", "output",
                                model.outputs)) if "outputs" in eopts else
               (OUTPUTS_DEFAULT if kind == "edge" else tuple(model.outputs)))
    bad = [o for o in outputs if o not in model.outputs]
    if bad:
        raise CubliError(f"--estimate-option outputs: unknown output(s) {', '.join(bad)}; "
                         f"known: {', '.join(model.outputs)}")
    fitted = tuple(kw.get("outputs") or [o for o in outputs if o in model.outputs])
    missing = [o for o in fitted if o not in outputs]
    if missing:
        raise CubliError(f"--fit-option outputs: {', '.join(missing)} not estimated "
                         f"(estimate outputs: {', '.join(outputs)})")
    for name, value in (kw.get("fixed") or {}).items() if kind == "edge" else ():
        check_plausible_value(name, float(value), "--fit-option fix")
    try:
        free = resolve_free(kw.get("free"), kw.get("fixed"), kw.get("delay", False), model)
    except CubliError as exc:  # the fit command's flags, named as this command's options
        raise CubliError(re.sub(r"--(free|fix|delay)\b", r"--fit-option \1", str(exc))) \
            from None
    try:
        start = model.with_values(nominal, kw["fixed"]) if kw.get("fixed") else nominal
    except CubliError as exc:
        raise CubliError(f"--fit-option fix: {exc}") from None
    spec = StudySpec(kind, design, plant, ctrl, settings, prior, seed, transient, outputs,
                     kw, start, tuple(free), fitted, layout)
    study_settings = {
        "model": kind, "design": Path(design_path).name,
        "design_sha256": sha256_file(design_path), "runs": runs, "seed": seed,
        "plant": model.as_dict(plant), "controller": model.as_dict(ctrl),
        "params_sha256": sha256_file(params_path) if params_path else None,
        "controller_params_sha256": (sha256_file(controller_params_path)
                                     if controller_params_path else None),
        "prior": prior.as_dict(), "simulator": dataclasses.asdict(settings),
        "estimate": {"transient": transient, "outputs": list(outputs)},
        "fit_options": dict(sorted(fopts.items())), "free": list(free),
        "fitted": list(fitted), "start": model.as_dict(start),
    }
    return spec, study_settings


def _plants(kind: str, params_path: str | Path | None,
            controller_params_path: str | Path | None) -> tuple[Any, Any, Any, Any]:
    """Nominal, true plant, controller parameters and the IMU layout (corner; None on the
    edge), read as ``simulate`` reads them."""
    if kind == "edge":
        from cubli_sysid.io.params import load_model_nominal, read_model_params

        model = get_model("edge")
        nominal = load_model_nominal(model)
        plant = read_model_params(model, params_path) if params_path else nominal
        ctrl = read_model_params(model, controller_params_path) if controller_params_path \
            else nominal
        return nominal, plant, ctrl, None
    from cubli_sysid.io.params import (
        load_nominal3d,
        load_nominal_layout,
        read_imu_layout,
        read_params3d,
    )

    nominal = load_nominal3d()
    plant = read_params3d(params_path) if params_path else nominal
    layout = read_imu_layout(params_path) if params_path else load_nominal_layout()
    ctrl = read_params3d(controller_params_path) if controller_params_path else nominal
    return nominal, plant, ctrl, layout


def run_study(
    design_path: str | Path,
    output: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    batch: int | None = None,
    resume: bool = False,
    force: bool = False,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    **options: Any,
) -> StudyResult:
    """``cubli-sysid montecarlo``: run (or resume) a study and write its file.

    Parameters
    ----------
    design_path : path-like
        Design HDF5 (``cubli-sysid design``).
    output : path-like
        Study HDF5 file (.h5); rewritten as runs finish.
    workers : int, optional
        Worker processes of the local cluster (default: one per core); 0 runs the tasks in
        this process, one after the other.
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``); then ``workers`` must
        not be given.
    batch : int, optional
        Runs per task (default: about four tasks per worker, at most 8 runs each). The
        numbers do not depend on it.
    resume : bool
        Continue the study in ``output`` (its settings must match; ``runs`` may grow).
    force : bool
        Replace an existing ``output`` (a new study).
    limit : int, optional
        Stop after this many new runs (the file stays resumable).
    progress : callable, optional
        ``progress(done, total)`` after every finished task.
    **options
        :func:`prepare_study`'s keyword arguments (``params_path``, ``prior_path``,
        ``controller_params_path``, ``runs``, ``seed``, ``fit_options``,
        ``estimate_options``, ``sim_options``).
    """
    from cubli_sysid.io.files import check_output_path, require_suffix

    t0 = time.perf_counter()
    require_suffix(output, (".h5", ".hdf5"), "a study file")
    inputs = [p for p in (design_path, options.get("params_path"),
                          options.get("prior_path"), options.get("controller_params_path"))
              if p is not None]
    if scheduler is not None and workers is not None:
        raise CubliError("--workers is for the local cluster; with --scheduler the "
                         "cluster's workers run the tasks")
    if workers is not None and not 0 <= workers <= 1024:
        raise CubliError(f"--workers must be from 0 to 1024, got {workers}")
    if batch is not None and not 1 <= batch <= 10**4:
        raise CubliError(f"--batch must be from 1 to 10000, got {batch}")
    spec, settings = prepare_study(design_path, **options)
    if resume:
        study = _resumed(output, settings, spec)
    else:
        check_output_path(output, force=force, inputs=inputs)
        runs = StudyRuns.empty(settings["runs"], spec.free,
                               tuple(get_model(spec.model).as_dict(spec.plant)),
                               len(spec.fitted) * len(get_model(spec.model).inputs),
                               spec.design.lines.size)
        study = StudyFile(settings, spec.design, runs, spec.design.f)
        write_study(output, study, force=force, inputs=inputs)
    pending = [int(i) for i in np.flatnonzero(study.runs.status == PENDING)]
    if limit is not None:
        pending = pending[:max(0, int(limit))]
    try:
        computed, used = _execute(spec, study, output, pending, workers, scheduler, batch,
                                  progress)
    except BaseException:
        # a new study stopped before its first run (no cluster, Ctrl-C): nothing to keep
        if not resume and np.all(study.runs.status == PENDING):
            Path(output).unlink(missing_ok=True)
        raise
    complete = not np.any(study.runs.status == PENDING)
    return StudyResult(Path(output), study, summarize_study(study), computed, complete, used,
                       time.perf_counter() - t0)


def _resumed(output: str | Path, settings: dict, spec: StudySpec) -> StudyFile:
    """The study of ``output``, checked against ``settings`` (all but ``runs`` equal; more
    runs than stored extend it)."""
    from cubli_sysid import __version__
    from cubli_sysid.io.study import study_tool_version

    old = read_study(output)
    made_by = study_tool_version(output)
    if made_by and made_by != __version__:
        raise CubliError(f"--resume: {output} was run by cubli-sysid {made_by}, this is "
                         f"{__version__}: its simulator or fit may differ, so the runs "
                         "would not be one study; resume with that version or start anew")
    # the design by its content (design_sha256), not its file name
    a = {k: v for k, v in old.settings.items() if k not in ("runs", "design")}
    b = {k: v for k, v in settings.items() if k not in ("runs", "design")}
    if _jsonable(a) != _jsonable(b):
        diff = sorted(k for k in set(a) | set(b) if _jsonable(a.get(k)) != _jsonable(b.get(k)))
        raise CubliError(f"--resume: {output} was run with other settings ({', '.join(diff)}"
                         "); give the same design, plant, prior and options, or start a new "
                         "study")
    if settings["runs"] < old.settings["runs"]:
        raise CubliError(f"--resume: {output} has {old.settings['runs']} runs; --runs may "
                         f"only grow (got {settings['runs']})")
    runs = old.runs.resized(settings["runs"])
    return StudyFile(settings, old.design, runs, old.f)


def _jsonable(v: Any) -> Any:
    import json

    return json.loads(json.dumps(v, sort_keys=True))


def _chunks(pending: list[int], size: int) -> list[list[int]]:
    return [pending[k:k + size] for k in range(0, len(pending), size)]


def _execute(spec: StudySpec, study: StudyFile, output: str | Path, pending: list[int],
             workers: int | None, scheduler: str | None, batch: int | None,
             progress: Callable[[int, int], None] | None) -> tuple[int, int]:
    """Run the pending runs as tasks and record them; the file is rewritten at most once
    a :data:`CHECKPOINT_S`, and always at the end (also on an error or an interruption:
    the runs recorded so far). Returns the runs computed and the workers used."""
    total = study.runs.status.size
    state = {"computed": 0, "written": time.monotonic(), "dirty": False}

    def record(results: list[tuple[int, dict]]) -> None:
        for i, rec in results:
            study.runs.set_run(i, rec)
        state["computed"] += len(results)
        state["dirty"] = True
        if time.monotonic() - state["written"] >= CHECKPOINT_S:
            _flush()
        if progress is not None:
            progress(int(np.sum(study.runs.status != PENDING)), total)

    def _flush() -> None:
        write_study(output, study, force=True)
        state["written"], state["dirty"] = time.monotonic(), False

    if progress is not None:
        progress(int(np.sum(study.runs.status != PENDING)), total)
    used = 0
    try:
        if not pending:
            return 0, 0
        if workers == 0:  # here, one task after the other; BLAS on one thread as the
            from threadpoolctl import threadpool_limits  # Dask workers have it

            used = 1
            with threadpool_limits(1):
                for chunk in _chunks(pending, batch or 4):
                    record(run_batch(spec, chunk))
        else:
            with _client(workers, scheduler) as client:
                used = max(1, len(client.scheduler_info().get("workers", {})))
                size = batch or max(1, min(8, math.ceil(len(pending) / (4 * used))))
                _dask_tasks(client, spec, _chunks(pending, size), record)
    finally:
        if state["dirty"]:
            _flush()
    return state["computed"], used


def _dask_tasks(client: Any, spec: StudySpec, chunks: list[list[int]],
                record: Callable[[list[tuple[int, dict]]], None]) -> None:
    """Submit every chunk as a task, record the results as they complete; cancel what is
    left on any exit."""
    from distributed import as_completed

    [spec_f] = client.scatter([spec], broadcast=True)
    futures = [client.submit(run_batch, spec_f, chunk, pure=False) for chunk in chunks]
    try:
        for fut in as_completed(futures):
            record(fut.result())
    finally:
        client.cancel(futures)



def _check_address(address: str) -> None:
    """Refuse a scheduler address Dask cannot parse (scheme, host and port), one line."""
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import get_backend

    try:
        scheme, loc = parse_address(address)
        get_backend(scheme)
        if scheme in ("tcp", "tls"):
            parse_host_port(loc)
    except (ValueError, TypeError) as exc:
        raise CubliError(f"--scheduler {address!r} is not a Dask scheduler address ({exc}); "
                         "give e.g. tcp://host:8786") from None

class _client:  # noqa: N801 (a context manager used like a function)
    """A Dask client: connected to ``scheduler``, or on a new ``LocalCluster`` of
    ``workers`` processes (default one per core) that is closed on exit."""

    def __init__(self, workers: int | None, scheduler: str | None) -> None:
        self.workers, self.scheduler = workers, scheduler
        self.cluster = self.client = None

    def __enter__(self) -> Any:
        import logging

        from distributed import Client, LocalCluster

        try:
            if self.scheduler is not None:
                _check_address(self.scheduler)  # before a Client exists: a half-built one
                # closes itself when collected, which can hang the next one's start
                self.client = Client(self.scheduler, timeout="10s")
                return self.client
            n = self.workers if self.workers is not None else _cores()
            with _sigint_ignored():  # the workers inherit it: Ctrl-C stops this process,
                # which writes the file and closes the cluster, not each worker with a trace
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1,
                                            processes=True, dashboard_address=None,
                                            silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            return self.client
        except OSError as exc:  # unreachable
            self.__exit__(None, None, None)
            where = self.scheduler or "a local cluster"
            raise CubliError(f"cannot start or reach the Dask scheduler ({where}): "
                             f"{exc}") from None

    def __exit__(self, *exc: object) -> None:
        for obj in (self.client, self.cluster):
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.close()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored inside the block (in the main thread; elsewhere nothing changes)."""
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)
