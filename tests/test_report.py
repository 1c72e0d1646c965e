"""The report: content, self-contained HTML, PDF pages, CLI behaviour, statistics of the band."""

from __future__ import annotations

import base64
import hashlib
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.signal

from cubli_sysid import report
from cubli_sysid.edge.params import NOMINAL, PARAM_INFO
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.experiment import Experiment
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.frf_file import write_frf
from cubli_sysid.io.hdf5 import write_experiment
from cubli_sysid.workflows.report import write_report

FS, N, R, P = 50.0, 500, 4, 7
LINES = np.arange(1, 51)
F_HZ = LINES * FS / N
OUTS = ("theta_h", "omega_h", "omega_w")
FREE = ("C_w", "Theta", "Theta_w", "l_h")
TRUE = dict(K_m=25.1e-3, C_w=0.06e-3, Theta=6.2e-3, Theta_w=0.6e-3, l_h=0.078)


# --------------------------------------------------------------------------- independent model


def zoh_frf(p: dict, f: np.ndarray, fs: float) -> np.ndarray:
    """Sampled-data FRF from the brief's A, B and scipy's ZOH, plain loop (shape (3, F))."""
    m_h, m_w, l_w, g0 = 0.419, 0.204, 0.085, 9.81
    Th = p["Theta"] - p["Theta_w"]
    mgl = g0 * (m_h * p["l_h"] + m_w * l_w)
    A = np.array([[0, 1, 0], [mgl / Th, 0, p["C_w"] / Th],
                  [-mgl / Th, 0, -p["C_w"] * (1 / Th + 1 / p["Theta_w"])]])
    B = np.array([[0], [-p["K_m"] / Th], [p["K_m"] * (1 / Th + 1 / p["Theta_w"])]])
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(3), np.zeros((3, 1))), 1 / fs, "zoh")
    out = np.empty((3, f.size), complex)
    for k, fk in enumerate(f):
        z = np.exp(2j * np.pi * fk / fs)
        out[:, k] = np.linalg.solve(z * np.eye(3) - Ad, Bd[:, 0])
    return out


def make_frf(G: np.ndarray, seed: int = 0, outputs=OUTS, quality=None) -> FRFData:
    rng = np.random.default_rng(seed)
    vn = (0.05 * np.abs(G)) ** 2
    vt = vn * rng.uniform(0.3, 4.0, vn.shape)
    F, ny = G.shape[1], G.shape[0]
    return FRFData(fs=FS, samples_per_period=N, realizations=R, periods=P, outputs=outputs,
                   lines=LINES[:F], f=F_HZ[:F], G=G[:, None], var_total=vt[:, None],
                   var_noise=vn[:, None], cov_total=np.zeros((F, ny, ny), complex),
                   cov_noise=np.zeros((F, ny, ny), complex), U_R=np.ones((1, 1, F), complex),
                   Y_R=G[:, None],
                   quality=quality if quality is not None else {
                       "realization_starts": [0, 4000, 8000, 12000], "dropped_samples": 0,
                       "transient_warning": "realization 2: first kept period differs"})


def make_design(seed: int = 5) -> Design:
    rng = np.random.default_rng(seed)
    return Design(FS, N, P, 1, LINES, np.full(LINES.size, 0.03),
                  rng.uniform(0, 2 * np.pi, (R, LINES.size)), seed=seed)


def make_fit(values: dict, frf_sha: str | None = None) -> dict:
    params = {}
    for name, nom in NOMINAL.as_dict().items():
        v = values.get(name, nom)
        free = name in FREE
        params[name] = {"value": v, "std": 0.02 * v if free else None,
                        "unit": PARAM_INFO[name].unit, "free": free, "nominal": nom}
    C = np.array([[1, 0.3, -0.5, 0.1], [0.3, 1, 0.2, 0], [-0.5, 0.2, 1, 0.4], [0.1, 0, 0.4, 1]])
    doc = {"schema": "cubli-sysid/fit", "schema_version": 1, "model": "edge-sampled",
           "parameters": params, "correlation": {"names": list(FREE), "matrix": C.tolist()},
           "cost": 312.0, "expected_cost": 296.0, "cost_std": 24.0, "verdict": "consistent",
           "outputs": list(OUTS), "lines": LINES.tolist(), "f": F_HZ.tolist(), "converged": True,
           "message": "converged", "weight": "noise covariance", "settings": {"seed": 11},
           "tool_version": "0.1.0"}
    if frf_sha is not None:
        doc["frf_sha256"] = frf_sha
        doc["frf_file"] = "frf.h5"
    return doc


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    G = zoh_frf(TRUE, F_HZ, FS)
    frf = make_frf(G)
    design = make_design()
    write_frf(d / "frf.h5", frf, design=design)
    rng = np.random.default_rng(2)
    n = N * (P + 1)
    reals = [{s: rng.standard_normal(n) for s in ("r", "u", "theta_h", "omega_h", "omega_w")}
             for _ in range(R)]
    truth = {**NOMINAL.as_dict(), **TRUE}
    write_experiment(d / "exp.h5", Experiment(design, reals, FS, metadata={
        "seed": 7, "true_params": truth}))
    sha = hashlib.sha256((d / "frf.h5").read_bytes()).hexdigest()
    fit_values = {**TRUE, "Theta": TRUE["Theta"] * 1.01}
    (d / "fit.json").write_text(json.dumps(make_fit(fit_values, sha)))
    # a small one-output FRF (one figure) for the tests that render repeatedly
    write_frf(d / "tiny.h5", make_frf(G[1:2, :8], outputs=("omega_h",), quality={}))
    tiny_fit = make_fit(TRUE)
    tiny_fit.update(outputs=["omega_h"], lines=LINES[:8].tolist(), correlation=None)
    (d / "tiny-fit.json").write_text(json.dumps(tiny_fit))
    return d


@pytest.fixture(scope="module")
def full_html(files):
    out = files / "full.html"
    with pytest.warns(UserWarning):
        write_report(out, files / "frf.h5", files / "fit.json", files / "exp.h5")
    return out.read_text(encoding="utf-8")


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def parse(doc: str) -> _Collector:
    p = _Collector()
    p.feed(doc)
    p.close()
    return p


def assert_offline(doc: str, parsed: _Collector) -> None:
    assert "http://" not in doc and "https://" not in doc
    for tag, attrs in parsed.tags:
        for key in ("src", "href", "data", "action", "poster"):
            v = attrs.get(key)
            if v is None:
                continue
            assert not v.startswith("//"), (tag, v[:40])
            assert v.startswith("#") or v.startswith("data:image/png;base64,"), (tag, v[:40])
        assert tag not in ("script", "link", "iframe", "object", "embed")
    assert "url(" not in doc


# --------------------------------------------------------------------------- model and content


@pytest.mark.parametrize("outputs", [OUTS, ("omega_w", "theta_h")])
def test_model_frf_is_the_sampled_data_model_of_the_fitted_params(outputs):
    G = zoh_frf(TRUE, F_HZ, FS)
    rows = [OUTS.index(o) for o in outputs]
    frf = make_frf(G[rows], outputs=outputs)
    Gm = report.model_frf(make_fit(TRUE), frf)
    assert list(Gm) == list(outputs)
    for i, o in enumerate(outputs):
        np.testing.assert_allclose(Gm[o], frf.G[i, 0], rtol=1e-9, atol=0)
    # and a 2 % change in Theta shows as a visible error
    Gm2 = report.model_frf(make_fit({**TRUE, "Theta": TRUE["Theta"] * 1.02}), frf)
    assert np.max(np.abs(Gm2[outputs[0]] / frf.G[0, 0] - 1)) > 1e-3


def test_model_frf_applies_the_fitted_delay():
    G = zoh_frf(TRUE, F_HZ, FS)
    frf = make_frf(G)
    Gm = report.model_frf(make_fit({**TRUE, "tau": 2 / FS}), frf)
    z = np.exp(2j * np.pi * F_HZ / FS)
    np.testing.assert_allclose(Gm["omega_h"], G[1] * z**-2, rtol=1e-9)


def test_variance_ratio_band_quantiles_closed_form():
    # R = 2: F(2, d2) has the CDF 1 - (1 + 2 x / d2)^(-d2 / 2), inverted by hand
    P_ = 7
    d2 = 2 * 2 * (P_ - 1)
    lo, hi = report.variance_ratio_band(2, P_, 0.9)
    assert lo == pytest.approx(d2 / 2 * (0.95 ** (-2 / d2) - 1), rel=1e-9)
    assert hi == pytest.approx(d2 / 2 * (0.05 ** (-2 / d2) - 1), rel=1e-9)
    assert report.variance_ratio_band(1, 7) is None
    assert report.variance_ratio_band(4, 1) is None


def _plain_ratio(rng, R, P, trials, sigma_nl=0.0):
    """var_total / var_noise of eqs. (27)-(29) for a noisy line, U known (plain formulas)."""
    U = 0.7 * np.exp(0.3j)
    G0 = 2.0 - 1.0j
    noise = (rng.standard_normal((trials, R, P)) + 1j * rng.standard_normal((trials, R, P)))
    # stochastic nonlinear distortion: one random term per realization, the same each period
    nl = sigma_nl * (rng.standard_normal((trials, R, 1)) + 1j * rng.standard_normal((trials, R, 1)))
    Y = G0 * U + 0.1 * noise + nl
    Yr = Y.mean(axis=2)                                   # period means (26)
    var_r = (np.abs(Y - Yr[..., None]) ** 2).sum(axis=2) / (P * (P - 1))   # (27)
    var_n = var_r.sum(axis=1) / R**2                      # (28)
    YR = Yr.mean(axis=1)
    var_t = (np.abs(Yr - YR[:, None]) ** 2).sum(axis=1) / (R * (R - 1))   # (29)
    return (var_t / abs(U) ** 2) / (var_n / abs(U) ** 2)


@pytest.mark.parametrize(("R_", "P_"), [(4, 7), (2, 3), (8, 4)])
def test_band_covers_90_percent_without_distortion_monte_carlo(R_, P_):
    rng = np.random.default_rng(100 + R_)
    ratio = _plain_ratio(rng, R_, P_, 40000)
    lo, hi = report.variance_ratio_band(R_, P_, 0.9)
    inside = np.mean((ratio >= lo) & (ratio <= hi))
    assert inside == pytest.approx(0.90, abs=0.006)  # MC std 0.0015
    assert np.mean(ratio < lo) == pytest.approx(0.05, abs=0.005)
    # with nonlinear distortion as large as the noise the ratio leaves the band
    dist = _plain_ratio(rng, R_, P_, 4000, sigma_nl=0.1 / np.sqrt(P_))
    assert np.mean(dist > hi) > 0.15


def test_content_tables_values(files):
    c = report.collect_report(files / "frf.h5", files / "fit.json", files / "exp.h5")
    keys = [t.key for t in c.tables]
    for k in ("design", "durations", "frf-stats", "quality", "parameters", "cost",
              "reproducibility"):
        assert k in keys
    params = next(t for t in c.tables if t.key == "parameters")
    head = list(params.header)
    row = {r[0]: dict(zip(head, r, strict=True)) for r in params.rows}
    th = TRUE["Theta"] * 1.01
    assert row["Theta"]["value"] == f"{th:.4g}"
    assert row["Theta"]["std"] == f"{0.02 * th:.4g}"
    assert row["Theta"]["rel. std"] == "2.00 %"
    assert row["Theta"]["change"] == f"{100 * (th - NOMINAL.Theta) / NOMINAL.Theta:+.2f} %"
    assert row["Theta"]["truth"] == f"{TRUE['Theta']:.4g}"
    assert row["Theta"]["(value-truth)/std"] == f"{(th - TRUE['Theta']) / (0.02 * th):.3g}"
    assert row["K_m"]["free"] == "fixed" and row["K_m"]["std"] == "fixed"
    assert row["Theta_w"]["unit"] == "kg m^2"
    assert set(row) == set(NOMINAL.as_dict())
    cost = dict(next(t for t in c.tables if t.key == "cost").rows)
    assert cost["verdict"] == "consistent"
    assert cost["(cost - expected) / std"] == f"{(312 - 296) / 24:.3g}"
    # negative nonlinear variance counted honestly
    frf = report.collect_report(files / "frf.h5").section("frf").plots
    stats = next(t for t in c.tables if t.key == "frf-stats")
    for row_, plot in zip(stats.rows, frf, strict=True):
        neg = int(np.sum(plot.data["var_total"] < plot.data["var_noise"]))
        assert row_[5] == f"{neg} of {LINES.size}"
        assert neg > 0
    design = dict(next(t for t in c.tables if t.key == "design").rows)
    r = make_design().r()
    assert design["rms of r"] == f"{np.sqrt(np.mean(r**2)):.4g} A"
    cf = np.max(np.abs(r), axis=1) / np.sqrt(np.mean(r**2, axis=1))
    assert design["crest factor per realization"] == ", ".join(f"{x:.3g}" for x in cf)
    dur = dict(next(t for t in c.tables if t.key == "durations").rows)
    assert dur["whole experiment (R realizations back to back)"] == f"{R * (P + 1) * N / FS:.4g} s"
    quality = dict(next(t for t in c.tables if t.key == "quality").rows)
    assert quality["realization_starts"] == "[0, 4000, 8000, 12000]"
    assert any("transient_warning" in w for w in c.warnings)
    repro = dict(next(t for t in c.tables if t.key == "reproducibility").rows)
    assert repro["FRF SHA-256"] == hashlib.sha256((files / "frf.h5").read_bytes()).hexdigest()
    assert repro["experiment file"] == "exp.h5"
    assert repro["simulation seed"] == "7" and repro["design seed"] == "5"
    assert repro["fit setting seed"] == "11"
    assert not any("another FRF" in w for w in c.warnings)


# --------------------------------------------------------------------------- HTML


def test_html_is_self_contained_with_fig8_and_tables(files, full_html):
    doc = full_html
    parsed = parse(doc)
    assert doc.startswith("<!DOCTYPE html>")
    assert_offline(doc, parsed)
    figs = {a.get("id") for t, a in parsed.tags if t == "figure"}
    assert {"fig8-theta_h", "fig8-omega_h", "fig8-omega_w", "time", "correlation"} <= figs
    imgs = [a for t, a in parsed.tags if t == "img"]
    assert len(imgs) == 5
    for a in imgs:
        png = base64.b64decode(a["src"].split(",", 1)[1], validate=True)
        assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10000
    tables = {a.get("id") for t, a in parsed.tags if t == "table"}
    assert {"design", "durations", "frf-stats", "quality", "parameters", "cost",
            "reproducibility"} <= tables
    text = " ".join(parsed.text)
    sha = hashlib.sha256((files / "fit.json").read_bytes()).hexdigest()
    assert sha in text and "fit.json" in text and "exp.h5" in text
    assert "Cost validation: consistent" in text
    assert "realization 2: first kept period differs" in text
    assert str(files) not in doc  # file names only, no machine paths


def test_frf_only_content(files):
    c = report.collect_report(files / "frf.h5")
    assert [p.key for p in c.plots] == ["fig8-theta_h", "fig8-omega_h", "fig8-omega_w"]
    assert all(p.data["G_model"] is None for p in c.plots)
    assert [s.key for s in c.sections] == ["experiment", "frf", "reproducibility"]
    keys = {t.key for t in c.tables}
    assert "parameters" not in keys and "cost" not in keys and "design" in keys


def test_html_frf_only(files, tmp_path):
    out = tmp_path / "frf-only.html"
    res = write_report(out, files / "tiny.h5")
    doc = out.read_text(encoding="utf-8")
    parsed = parse(doc)
    assert_offline(doc, parsed)
    figs = [a.get("id") for t, a in parsed.tags if t == "figure"]
    assert figs == ["fig8-omega_h"]
    tables = {a.get("id") for t, a in parsed.tags if t == "table"}
    assert "parameters" not in tables and {"design", "frf-stats", "reproducibility"} <= tables
    assert "No fit was given" in doc and "No time-domain data" in doc
    assert "records no data-quality facts" in doc
    assert "not in the file" in doc  # no /design group: said so, no invented rms
    assert res.figures == 1 and res.format == "html"


def test_time_data_stored_in_the_frf_file_is_shown(files, tmp_path):
    p = tmp_path / "frf-with-time.h5"
    p.write_bytes((files / "frf.h5").read_bytes())
    with h5py.File(p, "a") as fh:
        g = fh.create_group("realizations/0")
        for s in ("r", "u", "omega_h"):
            g.create_dataset(s, data=np.linspace(0, 1, 4000))
    c = report.collect_report(p)
    (plot,) = c.section("time").plots
    assert list(plot.data["signals"]) == ["r", "u", "omega_h"]
    assert plot.data["t"][-1] == pytest.approx(3999 / FS)
    assert plot.data["transient_end"] == pytest.approx(N / FS)


def test_fit_from_another_frf_and_model_error_are_warned(files, tmp_path):
    doc = make_fit(TRUE, frf_sha="0" * 64)
    doc["verdict"] = "model error"
    doc["converged"] = False
    (tmp_path / "fit.json").write_text(json.dumps(doc))
    c = report.collect_report(files / "frf.h5", tmp_path / "fit.json")
    w = " | ".join(c.warnings)
    assert "another FRF file" in w and "model error" in w and "did not converge" in w


def test_fit_with_optional_keys_absent(files, tmp_path):
    doc = make_fit(TRUE)
    for k in ("correlation", "cost_std", "verdict", "settings", "tool_version", "weight",
              "message", "f", "lines"):
        doc.pop(k)
    for p in doc["parameters"].values():
        p.pop("nominal")
        p.pop("unit")
    (tmp_path / "fit.json").write_text(json.dumps(doc))
    c = report.collect_report(files / "frf.h5", tmp_path / "fit.json")
    assert [p.key for p in c.plots] == ["fig8-theta_h", "fig8-omega_h", "fig8-omega_w"]
    cost = dict(c.section("fit").tables[1].rows)
    assert cost["verdict"] == "not stated by the fit"
    params = c.section("fit").tables[0]
    row = {r[0]: r for r in params.rows}
    assert row["Theta"][5] == f"{NOMINAL.Theta:.4g}"  # nominal from the model module


def test_html_is_deterministic(files, tmp_path):
    c = report.collect_report(files / "tiny.h5", files / "tiny-fit.json")
    a = report.render_html(c)
    assert a == report.render_html(c)
    assert len(c.plots) == 1 and c.plots[0].data["G_model"] is not None


# --------------------------------------------------------------------------- PDF


def pdf_pages(data: bytes) -> int:
    return len(re.findall(rb"/Type\s*/Page(?![s\w])", data))


def test_pdf_full_and_frf_only_pages(files, tmp_path):
    full = tmp_path / "full.pdf"
    with pytest.warns(UserWarning):
        res = write_report(full, files / "frf.h5", files / "fit.json", files / "exp.h5")
    data = full.read_bytes()
    assert data.startswith(b"%PDF")
    # summary text, 3 x Fig. 8, time domain, fit tables with the correlation below them,
    # reproducibility
    assert pdf_pages(data) == 7 == res.pages
    kinds = [p.kind if p.kind == "text" else p.plot.key for p in report.pdf_layout(
        report.collect_report(files / "frf.h5", files / "fit.json", files / "exp.h5"))]
    assert kinds == ["text", "fig8-theta_h", "fig8-omega_h", "fig8-omega_w", "time",
                     "correlation", "text"]
    # FRF only: summary text, 3 x Fig. 8, reproducibility
    c = report.collect_report(files / "frf.h5")
    assert [p.kind for p in report.pdf_layout(c)] == ["text", "plot", "plot", "plot", "text"]
    # one output, no fit: summary text, Fig. 8, reproducibility
    only = tmp_path / "only.pdf"
    write_report(only, files / "tiny.h5")
    d2 = only.read_bytes()
    assert d2.startswith(b"%PDF") and pdf_pages(d2) == 3
    assert b"CreationDate" not in d2
    # same inputs, same bytes
    again = tmp_path / "again.pdf"
    write_report(again, files / "tiny.h5")
    assert again.read_bytes() == d2


def test_long_tables_flow_onto_more_pages():
    G = zoh_frf(TRUE, F_HZ, FS)
    quality = {f"item_{i:03d}": i for i in range(150)}
    c = report.build_report(make_frf(G, quality=quality))
    layout = report.pdf_layout(c)
    text_pages = [p for p in layout if p.kind == "text"]
    assert len(text_pages) >= 3
    lines = [ln.text for page in layout for ln in page.lines]
    assert sum(t.startswith("item_") for t in lines) == 150  # nothing lost at page breaks


# --------------------------------------------------------------------------- CLI


def test_cli_writes_html_and_refuses_existing_output(cli, files, tmp_path):
    out = tmp_path / "r.html"
    r = cli("report", files / "tiny.h5", files / "tiny-fit.json", "-o", out)
    assert r.code == 0, r.stderr
    assert "wrote" in r.stdout and out.exists()
    assert "warning: the fit was made on other lines" not in r.stderr
    before = out.read_bytes()
    r = cli("report", files / "tiny.h5", "-o", out)
    assert r.code == 2
    assert "output exists" in r.stderr and "--force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert out.read_bytes() == before
    r = cli("report", files / "tiny.h5", "-o", out, "--force")
    assert r.code == 0, r.stderr
    assert out.read_bytes() != before  # now without the fit
    assert list(tmp_path.glob(".*.part")) == []


@pytest.mark.parametrize("case", ["missing-frf", "missing-fit", "bad-suffix", "input-as-output",
                                  "not-json", "wrong-schema", "bad-param", "invalid-model",
                                  "frf-not-h5",
                                  "experiment-mismatch", "bad-realization"])
def test_cli_errors_exit_2_one_line(cli, files, tmp_path, case):
    frf, fit, out = files / "frf.h5", files / "fit.json", tmp_path / "r.html"
    extra: list = []
    if case == "missing-frf":
        frf = tmp_path / "nope.h5"
    elif case == "missing-fit":
        fit = tmp_path / "nope.json"
    elif case == "bad-suffix":
        out = tmp_path / "r.docx"
    elif case == "input-as-output":
        out = tmp_path / "copy.html"
        out.write_bytes(fit.read_bytes())
        fit = out
        extra = ["--force"]
    elif case == "not-json":
        fit = tmp_path / "f.json"
        fit.write_text("{not json")
    elif case == "wrong-schema":
        fit = tmp_path / "f.json"
        fit.write_text(json.dumps({"schema": "something/else"}))
    elif case == "bad-param":
        doc = make_fit(TRUE)
        doc["parameters"]["Theta"]["value"] = "big"
        fit = tmp_path / "f.json"
        fit.write_text(json.dumps(doc))
    elif case == "invalid-model":
        doc = make_fit(TRUE)
        doc["parameters"]["Theta_w"]["value"] = 1.0  # more than Theta: not an edge model
        fit = tmp_path / "f.json"
        fit.write_text(json.dumps(doc))
    elif case == "frf-not-h5":
        frf = tmp_path / "frf.h5"
        frf.write_text("hello")
    elif case == "experiment-mismatch":
        d = Design(100.0, N, P, 1, LINES, np.full(LINES.size, 0.03), np.zeros((R, LINES.size)))
        reals = [{"r": np.zeros(10), "u": np.zeros(10)}]
        write_experiment(tmp_path / "e.h5", Experiment(d, reals, 100.0))
        extra = ["--experiment", tmp_path / "e.h5"]
    elif case == "bad-realization":
        extra = ["--experiment", files / "exp.h5", "--realization", "9"]
    before = sorted(p.name for p in tmp_path.iterdir())
    r = cli("report", frf, fit, "-o", out, *extra)
    assert r.code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert lines and lines[-1].startswith("cubli-sysid: error:"), r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
    if case == "input-as-output":
        assert "input" in lines[-1]
    if case in ("missing-frf", "missing-fit", "not-json", "wrong-schema", "frf-not-h5"):
        assert Path(frf if "frf" in case else fit).name in lines[-1]
    if case in ("bad-param", "invalid-model"):
        assert "Theta" in lines[-1] and "f.json" in lines[-1]


def test_failed_render_leaves_no_file(files, tmp_path, monkeypatch):
    def boom(content, dpi=100):
        raise RuntimeError("render failed")

    import cubli_sysid.workflows.report as report_workflow

    monkeypatch.setattr(report_workflow, "render_html", boom)
    out = tmp_path / "r.html"
    with pytest.raises(RuntimeError):
        write_report(out, files / "frf.h5")
    assert list(tmp_path.iterdir()) == []


def test_html_escapes_text_from_the_input_files():
    t = report.Table("t", "T <b>", ("a&b",), (("<script>alert(1)</script>",),))
    c = report.ReportContent("title <i>", (report.Section("s", "S", ('"quoted" <p>',), (t,)),),
                             warnings=("<img src=x>",))
    doc = report.render_html(c)
    parsed = parse(doc)
    assert [tag for tag, _ in parsed.tags if tag in ("script", "img", "b", "i")] == []
    assert "&lt;script&gt;" in doc and "&lt;img src=x&gt;" in doc


@pytest.mark.slow
def test_end_to_end_report_model_overlay_matches_the_data(cli, tmp_path):
    """design -> simulate -> estimate -> fit -> report: the model drawn agrees with G_hat."""
    d = tmp_path
    for args in (("design", "-o", d / "design.h5"),
                 ("simulate", d / "design.h5", "-o", d / "exp.h5"),
                 ("estimate", d / "exp.h5", "-o", d / "frf.h5"),
                 ("fit", d / "frf.h5", "-o", d / "fit.json"),
                 ("report", d / "frf.h5", d / "fit.json", "--experiment", d / "exp.h5",
                  "-o", d / "report.pdf")):
        r = cli(*args)
        assert r.code == 0, (args[0], r.stderr)
    assert pdf_pages((d / "report.pdf").read_bytes()) == 7
    c = report.collect_report(d / "frf.h5", d / "fit.json", d / "exp.h5")
    for p in c.section("frf").plots:
        e2 = np.abs(p.data["G"] - p.data["G_model"]) ** 2 / p.data["var_total"]
        assert 0.3 < np.median(e2) < 3.0, (p.key, np.median(e2))
    repro = dict(c.section("reproducibility").tables[0].rows)
    assert "simulation seed" in repro
    assert not any("another FRF" in w for w in c.warnings)


def test_fit_warnings_and_t_intervals_reach_the_report(files, tmp_path):
    doc = make_fit(TRUE)
    doc["warnings"] = ["C_w, Theta_w poorly determined from omega_h"]
    doc["uncertainty"] = {"method": "realizations", "dof": 3, "t95": 3.182446305284263}
    (tmp_path / "fit.json").write_text(json.dumps(doc))
    c = report.collect_report(files / "frf.h5", tmp_path / "fit.json")
    assert any(w == "fit: C_w, Theta_w poorly determined from omega_h" for w in c.warnings)
    table = next(t for s in c.sections for t in s.tables if t.key == "parameters")
    col = table.header.index("95 % +-")
    row = next(r for r in table.rows if r[0] == "Theta")
    std = doc["parameters"]["Theta"]["std"]
    assert float(row[col]) == pytest.approx(3.182446305284263 * std, rel=1e-3)
