"""``cubli-sysid demo``: the whole workflow on the simulator."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubli_sysid.edge.params import EdgeParams
from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.io.files import check_output_path, data_path

#: The demo's true plant.
TRUTH_FILE = ("params", "cubli-edge-demo-truth.toml")


#: Steps of the demo, in order (for progress display).
STEPS: tuple[str, ...] = (
    "design", "simulate", "write logs", "estimate", "fit", "report",
)


#: Files the demo writes into its output directory.
FILES: dict[str, str] = {
    "design": "design.h5",
    "experiment_h5": "experiment.h5",
    "experiment_mcap": "experiment.mcap",
    "frf": "frf.h5",
    "fit": "fit.json",
    "fitted_params": "fitted.toml",
    "report_html": "report.html",
    "report_pdf": "report.pdf",
}


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` did and found.

    Attributes
    ----------
    out_dir : Path
    files : dict of str to Path
        Every file written (keys of :data:`FILES`).
    truth : EdgeParams
        The simulated plant.
    truth_linear : dict
        The linear model's truth: ``C_w`` plus the Bussgang gain of the Coulomb friction.
    fit : dict
        The fit JSON document.
    frf_summary : dict
        Median SNR and total-over-noise variance per output (``frf.frf_summary``).
    mcap_vs_hdf5 : float
        Largest ``|G_mcap - G_hdf5| / |G_hdf5|`` over lines and outputs (0 when the two
        logs give the same FRF, as they should).
    timings : dict of str to float
        Wall time of each step [s].
    """

    out_dir: Path
    files: dict[str, Path]
    truth: EdgeParams
    truth_linear: dict
    fit: dict
    frf_summary: dict
    mcap_vs_hdf5: float
    timings: dict[str, float] = field(default_factory=dict)

    def comparison(self) -> list[dict]:
        """Rows ``name, truth, linear truth, value, std, error/std`` of the free parameters."""
        rows = []
        for name, p in self.fit["parameters"].items():
            if not p.get("free"):
                continue
            true = getattr(self.truth, name)
            lin = float(self.truth_linear.get(name, true))
            std = p.get("std")
            rows.append({
                "name": name, "unit": p.get("unit", ""), "truth": true, "linear_truth": lin,
                "value": float(p["value"]), "std": std,
                "z": (float(p["value"]) - lin) / std if std else float("nan"),
            })
        return rows


def demo_truth() -> EdgeParams:
    """The true plant of the demo (shipped parameter file)."""
    from cubli_sysid.io.params import read_params

    return read_params(data_path(*TRUTH_FILE))


def run_demo(
    out_dir: str | Path = "cubli-sysid-demo",
    seed: int = 0,
    fast: bool = False,
    force: bool = False,
    pdf: bool = True,
    progress: Callable[[str], None] | None = None,
) -> DemoResult:
    """Run the whole workflow on the simulator and write every artefact into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Output directory (created if missing). Existing demo files in it are refused
        unless ``force``.
    seed : int
        Seed of the design (``seed``) and of the simulation (``seed + 1``).
    fast : bool
        A shorter experiment (0.2 Hz grid, 3 periods) for tests; the defaults are the
        paper's (0.1 to 5 Hz by 0.1 Hz, R = 4, P = 7).
    force : bool
        Replace existing demo files.
    pdf : bool
        Also write the PDF report.
    progress : callable, optional
        Called with the name of each step (:data:`STEPS`) when it starts.

    Returns
    -------
    DemoResult
    """
    from cubli_sysid.edge.simulation import SimSettings, simulate_edge
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.frf.estimator import estimate_frf, frf_summary
    from cubli_sysid.io.hdf5 import SEED_LIMIT, check_seed, write_design, write_experiment
    from cubli_sysid.io.mcap_ros2 import write_ros2_mcap
    from cubli_sysid.workflows.estimate import estimate_logs
    from cubli_sysid.workflows.fit import run_fit
    from cubli_sysid.workflows.report import write_report

    if check_seed(seed) >= SEED_LIMIT - 1:  # the simulation takes seed + 1
        raise CubliError(f"--seed must be at most {SEED_LIMIT - 2} (the simulation uses "
                         f"seed + 1), got {seed}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CubliError(f"demo output {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    files = {k: out / v for k, v in FILES.items() if pdf or k != "report_pdf"}
    for p in files.values():  # refuse before any work is done
        check_output_path(p, force=force)
    timings: dict[str, float] = {}

    def step(name: str) -> float:
        if progress is not None:
            progress(name)
        return time.perf_counter()

    t = step("design")
    opts = dict(df=0.2, f_min=0.2, periods=3) if fast else {}
    design = design_multisine(seed=seed, **opts)
    write_design(files["design"], design, force=force)
    timings["design"] = time.perf_counter() - t

    t = step("simulate")
    truth = demo_truth()
    sim = simulate_edge(design, params=truth, settings=SimSettings(coulomb=None), seed=seed + 1)
    timings["simulate"] = time.perf_counter() - t

    t = step("write logs")
    write_experiment(files["experiment_h5"], sim.experiment, force=force)
    write_ros2_mcap(files["experiment_mcap"], sim, force=force)
    timings["write logs"] = time.perf_counter() - t

    t = step("estimate")
    frf = estimate_logs([files["experiment_mcap"]], output=files["frf"],
                        design=files["design"], force=force)
    from_h5 = estimate_frf(design, sim.experiment.realizations)
    mcap_vs_hdf5 = float(np.max(np.abs(frf.G - from_h5.G) / np.abs(from_h5.G)))
    timings["estimate"] = time.perf_counter() - t

    t = step("fit")
    result = run_fit(files["frf"], files["fit"], params_out=files["fitted_params"],
                     force=force)
    fit_doc = result.to_json_dict()
    timings["fit"] = time.perf_counter() - t

    t = step("report")
    with warnings.catch_warnings():
        # the report repeats the fit's warnings (already in fit.json and in the report)
        warnings.simplefilter("ignore", CubliWarning)
        write_report(files["report_html"], files["frf"], files["fit"],
                     experiment_path=files["experiment_h5"], force=force)
        if pdf:
            write_report(files["report_pdf"], files["frf"], files["fit"],
                         experiment_path=files["experiment_h5"], force=force)
    timings["report"] = time.perf_counter() - t

    return DemoResult(
        out_dir=out, files=files, truth=truth,
        truth_linear=dict(sim.experiment.metadata.get("true_params_linear", {})),
        fit=fit_doc, frf_summary=frf_summary(frf), mcap_vs_hdf5=mcap_vs_hdf5,
        timings=timings,
    )
