"""Monte Carlo studies of an experiment: run seeds, plant priors and the study statistics.

A study repeats one experiment design ``N`` times on a true plant (fixed, or drawn from a
prior around it for every run), estimates and fits each run as the commands do, and
compares what the fit reports with what the runs show. This module holds the maths of
it, on arrays: the seed of every run (:func:`run_seeds`), the prior (:class:`Prior`,
:func:`parse_prior`, :func:`draw_plant`), the Cramer-Rao bound from the scatter of the
FRFs (:func:`scatter_crb`) and the statistics (:func:`study_statistics`). The
orchestration (Dask) is :mod:`cubli_sysid.workflows.montecarlo`, the file
:mod:`cubli_sysid.io.study`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.crb import crb_from_covariance
from cubli_sysid.models import get_model

#: Largest seed of a simulation (the simulator and the files store int64 seeds).
_SEED_BITS = 63

#: Distributions of a prior entry.
DISTRIBUTIONS: tuple[str, ...] = ("normal", "uniform")

#: Status codes of a run in a study.
PENDING, DONE, FAILED = 0, 1, 2


# --------------------------------------------------------------------------- seeds


def run_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """The simulator seed and the prior's random generator of run ``index`` of a study.

    Both derive from ``numpy.random.SeedSequence(seed, spawn_key=(index, k))`` alone
    (``k = 0`` for the simulator, ``1`` for the prior), so a run gives the same numbers
    whatever the number of runs, workers or tasks, and whichever runs are done before it.

    Parameters
    ----------
    seed : int
        The study seed (>= 0).
    index : int
        Run index (>= 0).

    Returns
    -------
    sim_seed : int
        ``0 <= sim_seed < 2**63``.
    prior_rng : numpy.random.Generator
    """
    if seed < 0 or index < 0:
        raise CubliError(f"run_seeds: seed and index must be >= 0, got {seed}, {index}")
    words = np.random.SeedSequence(seed, spawn_key=(index, 0)).generate_state(1, np.uint64)
    sim_seed = int(words[0]) >> (64 - _SEED_BITS)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 1)))
    return sim_seed, rng


# --------------------------------------------------------------------------- prior


@dataclass(frozen=True)
class PriorEntry:
    """One parameter of a prior: ``value * (1 + spread * x)``.

    Attributes
    ----------
    name : str
        Parameter name of the model.
    distribution : {"normal", "uniform"}
        ``x`` standard normal (``spread`` is the relative std) or uniform on [-1, 1]
        (``spread`` is the relative half-width).
    spread : float
        Relative spread (> 0; below 1 for ``uniform``).
    """

    name: str
    distribution: str
    spread: float


@dataclass(frozen=True)
class Prior:
    """A plant prior: independent relative spreads around the study's plant."""

    entries: tuple[PriorEntry, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict[str, dict]:
        """``{name: {"distribution": ..., "spread": ...}}`` (the TOML table's content)."""
        return {e.name: {"distribution": e.distribution, "spread": e.spread}
                for e in self.entries}


def parse_prior(doc: Mapping, known: Sequence[str], origin: str = "prior") -> Prior:
    """A :class:`Prior` from the content of a prior file (``[prior]`` table).

    Each key of ``doc["prior"]`` is a parameter of ``known`` whose value is a table
    ``{distribution = "normal" | "uniform", spread = <relative>}``.

    Raises
    ------
    CubliError
        Missing table, unknown parameter or key, bad distribution or spread.
    """
    table = doc.get("prior") if isinstance(doc, Mapping) else None
    if not isinstance(table, Mapping) or not table:
        raise CubliError(f"{origin}: expected a [prior] table with at least one parameter")
    extra = [k for k in doc if k not in ("prior", "schema", "description")]
    if extra:
        raise CubliError(f"{origin}: unknown key(s) {', '.join(extra)}; expected [prior]")
    entries = []
    for name, spec in table.items():
        where = f"{origin}: prior.{name}"
        if name not in known:
            raise CubliError(f"{where}: unknown parameter; known: {', '.join(known)}")
        if not isinstance(spec, Mapping):
            raise CubliError(f"{where}: expected a table {{distribution = ..., spread = ...}}")
        bad = [k for k in spec if k not in ("distribution", "spread")]
        if bad:
            raise CubliError(f"{where}: unknown key(s) {', '.join(bad)}; expected "
                             "distribution, spread")
        dist = spec.get("distribution", "normal")
        if dist not in DISTRIBUTIONS:
            raise CubliError(f"{where}: distribution must be one of "
                             f"{', '.join(DISTRIBUTIONS)}, got {dist!r}")
        spread = spec.get("spread")
        ok = isinstance(spread, (int, float)) and not isinstance(spread, bool)
        if not ok or not math.isfinite(spread) or spread <= 0:
            raise CubliError(f"{where}: spread must be a number > 0, got {spread!r}")
        limit = 1.0 if dist == "uniform" else 0.3
        if spread >= limit:
            raise CubliError(f"{where}: a relative spread of {spread:g} can make the "
                             f"parameter zero or negative; give one below {limit:g}")
        entries.append(PriorEntry(str(name), dist, float(spread)))
    return Prior(tuple(entries))


def draw_plant(prior: Prior, center: Mapping[str, float],
               rng: np.random.Generator) -> dict[str, float]:
    """Parameter values of one run: ``center`` with every prior entry drawn from ``rng``.

    The entries are drawn in the prior's order; a normal draw that would make a value
    zero or negative is drawn again (probability below 1e-3 per draw at the largest
    spread accepted).
    """
    values = dict(center)
    for e in prior.entries:
        for _ in range(100):
            x = rng.standard_normal() if e.distribution == "normal" else rng.uniform(-1, 1)
            factor = 1.0 + e.spread * float(x)
            if factor > 0:
                break
        values[e.name] = float(center[e.name]) * factor
    return values


# --------------------------------------------------------------------------- statistics


def scatter_crb(J: np.ndarray, deviations: np.ndarray, centred: bool) -> np.ndarray:
    """The Cramer-Rao bound of an experiment from the scatter of its FRFs over runs.

    Parameters
    ----------
    J : ndarray, shape (F, m, n), complex
        ``dG/d eta`` of the m fitted elements at the true plant.
    deviations : ndarray, shape (runs, m, F), complex
        FRF errors: ``G_hat`` minus the mean over the runs (``centred``) or minus each
        run's true FRF.
    centred : bool
        Whether the mean was removed (one degree of freedom less).

    Returns
    -------
    ndarray, shape (n, n)
        ``(2 sum_k s Re J_k^H Sigma_k^-1 J_k)^-1`` with ``Sigma_k`` the sample covariance
        of the deviations at line k and ``s = (nu - m) / nu`` (``nu`` the degrees of
        freedom), which makes the information unbiased for a sample covariance.
    """
    runs, m = deviations.shape[:2]
    nu = runs - 1 if centred else runs
    if nu <= m:
        n = J.shape[2]
        return np.full((n, n), np.nan)
    Sigma = np.einsum("rif,rjf->fij", deviations, np.conj(deviations)) / nu
    return crb_from_covariance(J, Sigma, (nu - m) / nu)


@dataclass(frozen=True)
class ParamStats:
    """The Monte Carlo figures of one parameter (SI units).

    Attributes
    ----------
    name : str
    true_mean : float
        Mean of the runs' true values (the linearised truth of the simulator).
    mean : float
        Mean estimate.
    bias_over_std : float
        Mean error (estimate minus the run's truth) over ``empirical_std``.
    empirical_std : float
        Std of the errors over the runs.
    reported_std_rms : float
        Root mean square of the std the fits report.
    std_ratio : float
        ``empirical_std / reported_std_rms`` (1 for an honest std).
    coverage_95 : float
        Fraction of runs whose truth lies in the reported 95 % interval
        (``estimate +- t95 std``; ``t95`` per run from the fit).
    crb : float
        Square root of the Cramer-Rao bound from the true model and the scatter of the
        FRFs (:func:`scatter_crb`).
    std_over_crb : float
        ``empirical_std / crb``.
    reported_crb_rms : float
        Root mean square of the bound the fits report.
    """

    name: str
    true_mean: float
    mean: float
    bias_over_std: float
    empirical_std: float
    reported_std_rms: float
    std_ratio: float
    coverage_95: float
    crb: float
    std_over_crb: float
    reported_crb_rms: float


@dataclass(frozen=True)
class StudyStats:
    """The figures of a study over its successful runs.

    Attributes
    ----------
    runs, done, failed : int
        Runs asked for, fitted, failed (simulation fell, or estimate / fit refused).
    params : tuple of ParamStats
    cost_mean, expected_cost_mean, cost_ratio : float
        Mean cost, mean expected cost, their ratio (1 for a correct model).
    cost_std_empirical, cost_std_reported_mean : float
        Std of the cost over the runs; mean of the std the fits report.
    z_mean, z_std : float
        Mean and std of the cost's ``z`` (0 and 1 for a correct model).
    rates : dict
        Fractions of the fitted runs: ``consistent``, ``model_error``,
        ``model_error_within_nonlinear``, ``nonlinear_detected``, ``realization_level``
        (realization-level uncertainty), ``converged``.
    """

    runs: int
    done: int
    failed: int
    params: tuple[ParamStats, ...]
    cost_mean: float
    expected_cost_mean: float
    cost_ratio: float
    cost_std_empirical: float
    cost_std_reported_mean: float
    z_mean: float
    z_std: float
    rates: dict

    def param(self, name: str) -> ParamStats:
        """The figures of parameter ``name``."""
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)

    def as_dict(self) -> dict:
        """Plain data (JSON-able)."""
        d = {k: getattr(self, k) for k in ("runs", "done", "failed", "cost_mean",
                                           "expected_cost_mean", "cost_ratio",
                                           "cost_std_empirical", "cost_std_reported_mean",
                                           "z_mean", "z_std")}
        d["rates"] = dict(self.rates)
        d["params"] = {p.name: {k: getattr(p, k) for k in ParamStats.__dataclass_fields__
                                if k != "name"} for p in self.params}
        return d


@dataclass(frozen=True)
class StudyRuns:
    """Every run's results, as arrays over the runs (row ``i`` = run ``i``; rows of runs
    not done are ``nan``, ``0`` or ``""``).

    Attributes
    ----------
    free : tuple of str
        Fitted parameters (columns of ``estimate`` ...).
    plant_names : tuple of str
        Parameters of the true plant (columns of ``plant``).
    status : ndarray of int8, shape (N,)
        :data:`PENDING`, :data:`DONE` or :data:`FAILED`.
    sim_seed : ndarray of int64, shape (N,)
        Simulator seed of each run (:func:`run_seeds`).
    plant : ndarray, shape (N, P)
        The run's true plant (drawn from the prior, or the study's plant).
    truth, estimate, std, crb : ndarray, shape (N, n)
        Linearised true values, estimates, reported std and reported Cramer-Rao bound.
    t95 : ndarray, shape (N,)
        Factor of the reported 95 % interval.
    cost, expected_cost, cost_std, z : ndarray, shape (N,)
    verdict : ndarray of str, shape (N,)
        The fit's verdict ("consistent" or "model error"; "" if not fitted).
    within_nonlinear, nonlinear, realization_level, converged : ndarray of bool, shape (N,)
    G : ndarray, shape (N, m, F), complex
        The estimated FRF of the fitted elements of vec(G).
    message : ndarray of str, shape (N,)
        Why a run failed ("" otherwise).
    """

    free: tuple[str, ...]
    plant_names: tuple[str, ...]
    status: np.ndarray
    sim_seed: np.ndarray
    plant: np.ndarray
    truth: np.ndarray
    estimate: np.ndarray
    std: np.ndarray
    crb: np.ndarray
    t95: np.ndarray
    cost: np.ndarray
    expected_cost: np.ndarray
    cost_std: np.ndarray
    z: np.ndarray
    verdict: np.ndarray
    within_nonlinear: np.ndarray
    nonlinear: np.ndarray
    realization_level: np.ndarray
    converged: np.ndarray
    G: np.ndarray
    message: np.ndarray

    @classmethod
    def empty(cls, runs: int, free: Sequence[str], plant_names: Sequence[str], m: int,
              F: int) -> StudyRuns:
        """A table of ``runs`` pending runs."""
        n, P = len(free), len(plant_names)
        nan = (lambda *shape: np.full(shape, np.nan))  # noqa: E731
        false = (lambda: np.zeros(runs, dtype=bool))  # noqa: E731
        return cls(tuple(free), tuple(plant_names), np.zeros(runs, dtype=np.int8),
                   np.zeros(runs, dtype=np.int64), nan(runs, P), nan(runs, n), nan(runs, n),
                   nan(runs, n), nan(runs, n), nan(runs), nan(runs), nan(runs), nan(runs),
                   nan(runs), np.full(runs, "", dtype=object), false(), false(), false(),
                   false(), np.full((runs, m, F), np.nan + 0j), np.full(runs, "", dtype=object))

    @staticmethod
    def columns() -> tuple[str, ...]:
        """The names of the array fields, in order."""
        return tuple(f for f in StudyRuns.__dataclass_fields__
                     if f not in ("free", "plant_names"))

    def set_run(self, index: int, record: Mapping) -> None:
        """Fill row ``index`` from a run's record (keys: :meth:`columns`; missing keys
        keep their empty value). The arrays are changed in place."""
        for key, value in record.items():
            getattr(self, key)[index] = value

    def resized(self, runs: int) -> StudyRuns:
        """The same table with ``runs >= N`` rows (the new ones pending)."""
        N = self.status.size
        if runs < N:
            raise CubliError(f"a study cannot shrink from {N} to {runs} runs")
        new = StudyRuns.empty(runs, self.free, self.plant_names, self.G.shape[1],
                              self.G.shape[2])
        for c in self.columns():
            getattr(new, c)[:N] = getattr(self, c)
        return new

    @property
    def done(self) -> np.ndarray:
        """Mask of the fitted runs."""
        return self.status == DONE

    def standardized_errors(self) -> np.ndarray:
        """``(estimate - truth) / std`` of the fitted runs, shape (done, n)."""
        ok = self.done
        return (self.estimate[ok] - self.truth[ok]) / self.std[ok]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _std(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1)) if x.size > 1 else math.nan


def study_statistics(runs: StudyRuns, crb: np.ndarray | None = None) -> StudyStats:
    """The figures of a study (:class:`StudyStats`) over its fitted runs.

    Parameters
    ----------
    runs : StudyRuns
    crb : ndarray, shape (n, n), optional
        The Cramer-Rao bound of the experiment (:func:`scatter_crb`); ``nan`` if absent.
    """
    ok = runs.done
    n = len(runs.free)
    crb_std = (np.sqrt(np.diag(crb)) if crb is not None and crb.shape == (n, n)
               else np.full(n, np.nan))
    err = runs.estimate[ok] - runs.truth[ok]
    std, t95 = runs.std[ok], runs.t95[ok]
    params = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for j, name in enumerate(runs.free):
            emp = _std(err[:, j])
            rep = _rms(std[:, j])
            params.append(ParamStats(
                name=name, true_mean=float(np.mean(runs.truth[ok, j])) if ok.any() else math.nan,
                mean=float(np.mean(runs.estimate[ok, j])) if ok.any() else math.nan,
                bias_over_std=float(np.mean(err[:, j]) / emp) if ok.any() else math.nan,
                empirical_std=emp, reported_std_rms=rep, std_ratio=emp / rep,
                coverage_95=float(np.mean(np.abs(err[:, j]) <= t95 * std[:, j]))
                if ok.any() else math.nan,
                crb=float(crb_std[j]), std_over_crb=emp / float(crb_std[j]),
                reported_crb_rms=_rms(runs.crb[ok, j])))
        cost, expected = runs.cost[ok], runs.expected_cost[ok]
        mean = (lambda x: float(np.mean(x)) if x.size else math.nan)  # noqa: E731
        verdict = runs.verdict[ok]
        rates = {
            "consistent": mean(verdict == "consistent"),
            "model_error": mean(verdict == "model error"),
            "model_error_within_nonlinear": mean((verdict == "model error")
                                                 & runs.within_nonlinear[ok]),
            "nonlinear_detected": mean(runs.nonlinear[ok]),
            "realization_level": mean(runs.realization_level[ok]),
            "converged": mean(runs.converged[ok]),
        }
        return StudyStats(
            runs=int(runs.status.size), done=int(ok.sum()),
            failed=int(np.sum(runs.status == FAILED)), params=tuple(params),
            cost_mean=mean(cost), expected_cost_mean=mean(expected),
            cost_ratio=mean(cost) / mean(expected),
            cost_std_empirical=_std(cost), cost_std_reported_mean=mean(runs.cost_std[ok]),
            z_mean=mean(runs.z[ok]), z_std=_std(runs.z[ok]), rates=rates)


def vec_rows(outputs: Sequence[str], nu: int, fitted: Sequence[str]) -> list[int]:
    """Indices in vec(G) (column-major, ``ny = len(outputs)``) of the ``fitted`` outputs,
    for every input."""
    ny = len(outputs)
    return [list(outputs).index(o) + ny * j for j in range(nu) for o in fitted]


def study_crb(runs: StudyRuns, settings: Mapping, f: np.ndarray, fs: float) -> np.ndarray:
    """The Cramer-Rao bound of a study's experiment: the true model's sensitivities and
    the scatter of the runs' FRFs (:func:`scatter_crb`).

    With a fixed plant the FRFs scatter around their mean; with a prior around each
    run's true model FRF (at its linearised truth). The sensitivities are those at the
    mean linearised truth. ``settings`` gives ``model``, ``fitted`` and ``prior``.
    """
    model = get_model(settings["model"])
    ok = runs.done
    free = list(runs.free)
    if ok.sum() < 2:
        return np.full((len(free), len(free)), np.nan)

    def params_of(plant_row: np.ndarray, truth_row: np.ndarray):  # noqa: ANN202
        base = model.from_values(dict(zip(runs.plant_names, plant_row, strict=True)))
        return model.with_values(base, dict(zip(free, truth_row, strict=True)))

    rows = vec_rows(model.outputs, len(model.inputs), settings["fitted"])
    center = params_of(runs.plant[ok].mean(0), runs.truth[ok].mean(0))
    _, dG = model.frf_sensitivity(center, f, fs, free)  # (n, ny, nu, F)
    n, ny, nu, F = dG.shape
    J = np.transpose(dG, (0, 2, 1, 3)).reshape(n, ny * nu, F)[:, rows]  # (n, m, F)
    J = np.transpose(J, (2, 1, 0))  # (F, m, n)
    G = runs.G[ok]
    if not settings["prior"]:
        return scatter_crb(J, G - G.mean(0), centred=True)
    G0 = np.stack([np.transpose(model.frf(params_of(p, t), f, fs), (1, 0, 2))
                   .reshape(ny * nu, F)[rows]
                   for p, t in zip(runs.plant[ok], runs.truth[ok], strict=True)])
    return scatter_crb(J, G - G0, centred=False)


def summarize_runs(runs: StudyRuns, settings: Mapping, f: np.ndarray,
                   fs: float) -> StudyStats:
    """:func:`study_statistics` with the bound of :func:`study_crb`."""
    return study_statistics(runs, study_crb(runs, settings, f, fs))
