"""``cubli-sysid demo --corner``: the corner workflow on the simulator, closing the loop.

Design a 3-input orthogonal multisine -> simulate a corner experiment on an off-nominal true
plant (cross couplings in the inertia tensor, the centre of mass tilted off the cube's
diagonal) under the LQR designed on the nominal parameters -> estimate the MIMO FRF -> fit
the corner model -> redesign the LQR on the fitted parameters -> simulate the same
experiment (same excitation and noise) under it, and under the LQR of the true parameters
for reference -> report: the tensor with its std next to the truth, the principal axes,
and the balancing before and after.

The design is the paper's (0.1 to 5 Hz by 0.1 Hz, R = 4, P = 7, 0.15 A rms per wheel); the
two corner simulations use the compiled loop (``engine="numba"``), so the whole demo stays
well under a minute (rendering the report takes most of it).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubli_sysid.corner.params import CornerParams
from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io.files import check_output_path

#: Steps of the corner demo, in order (for progress display).
STEPS: tuple[str, ...] = ("design", "simulate", "estimate", "fit", "redesign",
                          "simulate again", "report")

#: Files the corner demo writes into its output directory.
FILES: dict[str, str] = {
    "design": "design3d.h5",
    "truth": "truth.toml",
    "experiment": "corner.h5",
    "frf": "frf3.h5",
    "fit": "fit3.json",
    "fitted_params": "fitted3.toml",
    "controller_nominal": "lqr-nominal.toml",
    "controller_fitted": "lqr-fitted.toml",
    "experiment_after": "corner-after.h5",
    "report_html": "report3.html",
}

#: The demo's design (options of :func:`~cubli_sysid.excitation.orthogonal.design_orthogonal`).
DESIGN = dict(fs=50.0, f_min=0.1, f_max=5.0, df=0.1, realizations=4, periods=7,
              transient_periods=1, rms=0.15)
#: The corner simulator's loop engine of the demo (the compiled one: the same results as
#: the reference loop to rounding, about 50 times faster).
ENGINE = "numba"

#: Changes of the demo's true plant from the nominal one: the inertia about the pivot
#: [kg m^2] (diagonal and cross couplings, a few per cent of the entries) ...
TRUTH_THETA_CHANGES = {"Theta_11": 0.5e-3, "Theta_22": -0.3e-3, "Theta_33": 0.2e-3,
                       "Theta_12": 0.4e-3, "Theta_13": -0.3e-3, "Theta_23": 0.25e-3}
#: ... and the first mass moment: turned by this angle [deg] about (1, -1, 0) off the
#: cube's diagonal and scaled by this factor.
TRUTH_C_TILT_DEG = 4.0
TRUTH_C_SCALE = 1.03


def demo_truth3d(nominal: CornerParams) -> CornerParams:
    """The corner demo's true plant: ``nominal`` with :data:`TRUTH_THETA_CHANGES` and its
    ``c`` tilted :data:`TRUTH_C_TILT_DEG` off the diagonal, :data:`TRUTH_C_SCALE` larger."""
    from cubli_sysid.corner.fitparams import value3d, with_values3d

    k = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
    th = np.radians(TRUTH_C_TILT_DEG)
    c = np.asarray(nominal.c, dtype=float)
    c = (c * np.cos(th) + np.cross(k, c) * np.sin(th) + k * (k @ c) * (1 - np.cos(th)))
    values = {n: value3d(nominal, n) + d for n, d in TRUTH_THETA_CHANGES.items()}
    values.update({f"c_{i + 1}": float(TRUTH_C_SCALE * c[i]) for i in range(3)})
    return with_values3d(nominal, values)


@dataclass(frozen=True)
class CornerDemoResult:
    """What :func:`run_corner_demo` did and found.

    Attributes
    ----------
    out_dir : Path
    files : dict of str to Path
    truth, nominal, fitted : CornerParams
    fit : dict
        The fit JSON document.
    before, after, reference : dict
        :class:`~cubli_sysid.corner.balancing.BalanceMetrics` (``as_dict``) of the run
        under the nominal controller, the redesigned one and the one designed on the true
        parameters.
    timings : dict of str to float
        Wall time of each step [s].
    """

    out_dir: Path
    files: dict[str, Path]
    truth: CornerParams
    nominal: CornerParams
    fitted: CornerParams
    fit: dict
    before: dict
    after: dict
    reference: dict
    timings: dict[str, float] = field(default_factory=dict)

    def comparison(self) -> list[dict]:
        """Rows ``name, truth, nominal, value, std, z, shift`` of the free parameters
        (``z = (value - truth)/std``, ``shift = (truth - nominal)/std``)."""
        from cubli_sysid.corner.fitparams import value3d

        rows = []
        for name, p in self.fit["parameters"].items():
            if not p.get("free"):
                continue
            t, std = value3d(self.truth, name), p.get("std")
            nom = value3d(self.nominal, name)
            rows.append({"name": name, "unit": p.get("unit", ""), "truth": t, "nominal": nom,
                         "value": float(p["value"]), "std": std,
                         "z": (float(p["value"]) - t) / std if std else float("nan"),
                         "shift": (t - nom) / std if std else float("nan")})
        return rows


def _prepare(out_dir: str | Path, force: bool) -> tuple[Path, dict[str, Path]]:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CubliError(f"demo output {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    files = {k: out / v for k, v in FILES.items()}
    for p in files.values():  # refuse before any work is done
        check_output_path(p, force=force)
    return out, files


def run_corner_demo(
    out_dir: str | Path = "cubli-sysid-demo-corner",
    seed: int = 0,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
) -> CornerDemoResult:
    """Run the corner workflow on the simulator (module docstring) into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Output directory (created if missing); existing demo files need ``force``.
    seed : int
        Seed of the design (``seed``) and of both simulations (``seed + 1``: the same
        sensor noise before and after the redesign).
    force : bool
    progress : callable, optional
        Called with the name of each step (:data:`STEPS`) when it starts.
    """
    from cubli_sysid.corner.design import CornerDesign
    from cubli_sysid.corner.simulation import CornerSettings, simulate_corner
    from cubli_sysid.excitation.orthogonal import design_orthogonal
    from cubli_sysid.io.controller import read_controller
    from cubli_sysid.io.corner_log import write_corner_hdf5
    from cubli_sysid.io.design3d import write_design3d
    from cubli_sysid.io.hdf5 import SEED_LIMIT, check_seed
    from cubli_sysid.io.params import load_nominal3d, load_nominal_layout, nominal3d_path
    from cubli_sysid.report.corner import comparison_from_runs
    from cubli_sysid.workflows.controller import design_controller
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.fit import run_fit

    if check_seed(seed) >= SEED_LIMIT - 1:
        raise CubliError(f"--seed must be at most {SEED_LIMIT - 2} (the simulation uses "
                         f"seed + 1), got {seed}")
    out, files = _prepare(out_dir, force)
    marks: list[tuple[str, float]] = []

    def step(name: str) -> None:
        marks.append((name, time.perf_counter()))
        if progress is not None:
            progress(name)

    step("design")
    design = CornerDesign.of(design_orthogonal(3, seed=seed, **DESIGN))
    write_design3d(files["design"], design, force=force)
    nominal, layout = load_nominal3d(), load_nominal_layout()
    truth = demo_truth3d(nominal)
    _write_truth(files["truth"], truth, force)

    step("simulate")
    settings = CornerSettings(lead_in=2.0)
    design_controller(nominal3d_path(), files["controller_nominal"], fs=design.fs, force=force)
    c_nom = read_controller(files["controller_nominal"])
    before = simulate_corner(truth, design, settings, seed + 1, controller_params=nominal,
                             layout=layout, controller=c_nom.lqr, engine=ENGINE)
    write_corner_hdf5(files["experiment"], before, force=force)

    step("estimate")
    estimate_logs([files["experiment"]], output=files["frf"], force=force)

    step("fit")
    result = run_fit(files["frf"], files["fit"], params_out=files["fitted_params"], force=force)
    fit_doc = result.to_json_dict()

    step("redesign")
    c_fit = design_controller(files["fitted_params"], files["controller_fitted"],
                              fs=design.fs, force=force)

    step("simulate again")
    after = simulate_corner(truth, design, settings, seed + 1, controller_params=c_fit.params,
                            layout=layout, controller=c_fit.lqr, engine=ENGINE)
    write_corner_hdf5(files["experiment_after"], after, force=force)
    # the reference: the LQR of the true parameters (what a perfect fit would give)
    best = simulate_corner(truth, design, settings, seed + 1, controller_params=truth,
                           layout=layout, engine=ENGINE)

    step("report")
    skip = design.transient_periods * design.samples_per_period
    comparison = comparison_from_runs(truth, {"LQR on the nominal parameters": before,
                                              "LQR redesigned on the fit": after,
                                              "LQR on the true parameters (reference)": best},
                                      skip)
    m_before, m_after, m_best = (r["metrics"] for r in comparison["runs"].values())
    _write_report(files, comparison, force)
    marks.append(("end", time.perf_counter()))
    timings = {a[0]: b[1] - a[1] for a, b in zip(marks, marks[1:], strict=False)}
    return CornerDemoResult(out, files, truth, nominal, c_fit.params, fit_doc, m_before,
                            m_after, m_best, timings)


def _write_truth(path: Path, truth: CornerParams, force: bool) -> None:
    from cubli_sysid.io.files import atomic_output
    from cubli_sysid.models import get_model

    text = get_model("corner").format(truth, "the corner demo's true plant (off nominal)")
    with atomic_output(path, force=force) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _write_report(files: dict[str, Path], comparison: dict, force: bool) -> None:
    from cubli_sysid.io.files import atomic_output
    from cubli_sysid.io.frf_file import read_frf
    from cubli_sysid.report.corner import collect_corner_report
    from cubli_sysid.report.render import render_html

    frf = read_frf(files["frf"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CubliWarning)
        content = collect_corner_report(files["frf"], frf, files["fit"], files["experiment"],
                                        title="cubli-sysid corner demo",
                                        comparison=comparison)
    with atomic_output(files["report_html"], force=force) as tmp:
        tmp.write_text(render_html(content), encoding="utf-8")
