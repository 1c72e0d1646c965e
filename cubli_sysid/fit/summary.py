"""The parameter table of a fit, as a :class:`~cubli_sysid.frf.summary.ResultSummary`."""

from __future__ import annotations

from typing import Any

from cubli_sysid.frf.summary import ResultSummary, fmt, names_line


def fit_summary_table(result: Any) -> ResultSummary:
    """Summary of a :class:`~cubli_sysid.fit.result.FitResult`, like statsmodels' results.

    Facts: model, weighting, fitted elements and lines, cost against its expectation for a
    correct model, the verdict, the uncertainty method. Table: every fittable parameter,
    free ones first, with value, std, relative std, the 95 % interval
    ``value +- t95 std`` (``t95`` of the uncertainty method: 1.96, or the t quantile of
    a realization-level std), unit, nominal value and change from it.
    """
    unc = result.uncertainty or {}
    t95 = float(unc.get("t95", 1.96) or 1.96)
    facts = (
        ("model", result.model.fit_description(result.params, result.free, result.fs)),
        ("weighting", result.weighting.description),
        ("fitted", f"{names_line(result.outputs)}; {len(result.lines)} lines, "
                   f"{fmt(result.f[0])} to {fmt(result.f[-1])} Hz"),
        ("cost V_ML", f"{fmt(result.cost, '.1f')} (expected {fmt(result.expected_cost, '.1f')}"
                      f" +- {fmt(result.cost_std, '.1f')} for a correct model, z = "
                      f"{fmt(result.cost_z, '.2f')})"),
        ("verdict", result.verdict),
        ("converged", f"{'yes' if result.converged else 'NO'} ({result.message})"),
        ("uncertainty", f"{unc.get('method', '-')}, 95 % interval = value +- {t95:.3g} std"),
    )
    rows = []
    for r in result.table():
        v, s = r["value"], r["std"]
        free = r["free"]
        interval = (f"[{fmt(v - t95 * s)}, {fmt(v + t95 * s)}]" if free and s is not None
                    else "-")
        rows.append((r["name"], fmt(v), fmt(s) if free else "fixed",
                     fmt(100 * r["rel_std"], ".2g") + " %" if free and r["rel_std"] is not None
                     else "-", interval, r["unit"], fmt(r["nominal"]),
                     fmt(100 * r["change"], "+.1f") + " %" if r["change"] is not None else "-"))
    notes = tuple(f"warning: {w}" for w in result.warnings)
    cost = {"sml": "sample ML", "paper": "paper eq. 31"}.get(result.cost_key, result.cost_key)
    return ResultSummary(f"Parameter fit ({result.model.name} model, {cost})", facts,
                         ("parameter", "value", "std", "rel. std", "95 % interval", "unit",
                          "nominal", "change"), tuple(rows), notes)
