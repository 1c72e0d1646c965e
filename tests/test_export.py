"""`cubli-sysid export`: MAT-files (v5, v7.3), CSV, state-space models, C and ROS 2 gains."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess

import h5py
import numpy as np
import pytest
import scipy.io
import scipy.linalg
from scipy.io.matlab import matfile_version

from cubli_sysid.edge.control import lqr_edge
from cubli_sysid.edge.params import NOMINAL
from cubli_sysid.edge.statespace import edge_statespace
from cubli_sysid.fit import fit_frf
from cubli_sysid.fit.statespace import fit_statespace, to_statespace
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.files import data_path
from cubli_sysid.io.fit_json import write_fit_json
from cubli_sysid.io.frf_file import write_frf
from cubli_sysid.io.statespace import model_from_document

FS, N = 50.0, 500
LINES = np.arange(2, 250, 8)
F_HZ = LINES * FS / N
OUTS = ("theta_h", "omega_h", "omega_w")


def edge_ab(p) -> tuple[np.ndarray, np.ndarray]:
    """A, B of the linearised edge model from the brief (written out again here)."""
    Th = p.Theta - p.Theta_w
    mgl = p.g0 * (p.m_h * p.l_h + p.m_w * p.l_w)
    A = np.array([[0, 1, 0], [mgl / Th, 0, p.C_w / Th],
                  [-mgl / Th, 0, -p.C_w * (1 / Th + 1 / p.Theta_w)]])
    B = np.array([0, -p.K_m / Th, p.K_m * (1 / Th + 1 / p.Theta_w)])
    return A, B


def make_frf(params, seed: int = 0) -> FRFData:
    """A 3-output FRF of the sampled-data model of ``params`` with 1 % noise, covariances
    with cross terms (so that the vec(G) layout is tested)."""
    from cubli_sysid.edge.model import frf_sampled

    rng = np.random.default_rng(seed)
    G = frf_sampled(params, F_HZ, FS)[:, None, :]
    F = F_HZ.size
    var = (0.01 * np.abs(G)) ** 2
    G = G + np.sqrt(var / 2) * (rng.standard_normal(G.shape) + 1j * rng.standard_normal(G.shape))
    L = rng.standard_normal((F, 3, 3)) + 1j * rng.standard_normal((F, 3, 3))
    C0 = L @ np.conj(np.swapaxes(L, 1, 2)) + np.eye(3)  # positive definite
    d = np.sqrt(np.real(np.einsum("fii->fi", C0)))
    s = np.sqrt(var[:, 0, :].T)  # (F, 3)
    cov = C0 / (d[:, :, None] * d[:, None, :]) * (s[:, :, None] * s[:, None, :])
    return FRFData(fs=FS, samples_per_period=N, realizations=4, periods=7, outputs=OUTS,
                   lines=LINES, f=F_HZ, G=G, var_total=var * 1.3, var_noise=var,
                   cov_total=cov * 1.3, cov_noise=cov, U_R=np.full((1, 1, F), 0.1 + 0j),
                   Y_R=0.1 * G)


@pytest.fixture(scope="module")
def frf_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    frf = make_frf(NOMINAL.replace(C_w=0.3e-3))
    write_frf(d / "frf.h5", frf)
    return d / "frf.h5", frf


@pytest.fixture(scope="module")
def delay_fit(tmp_path_factory):
    """A fit with a fitted fractional input delay (1.35 samples)."""
    d = tmp_path_factory.mktemp("export-fit")
    truth = NOMINAL.replace(C_w=0.3e-3, tau=0.027)
    result = fit_frf(make_frf(truth, seed=1), start=NOMINAL.replace(tau=0.02), delay=True,
                     n_starts=1, n_boot=200)
    write_fit_json(d / "fit.json", result)
    return d / "fit.json", result


# --------------------------------------------------------------------------- FRF


def test_frf_to_mat_v5_reads_back_equal(cli, frf_file, tmp_path):
    path, frf = frf_file
    r = cli("export", path, "-o", tmp_path / "frf.mat")
    assert r.code == 0, r.stderr
    assert matfile_version(tmp_path / "frf.mat") == (1, 0)
    m = scipy.io.loadmat(tmp_path / "frf.mat")
    np.testing.assert_array_equal(m["G"], frf.G)
    assert m["G"].shape == (3, 1, F_HZ.size)  # ny x nu x F, as idfrd takes it
    np.testing.assert_array_equal(m["f"][:, 0], frf.f)
    np.testing.assert_array_equal(m["w"][:, 0], 2 * np.pi * frf.f)
    assert m["fs"][0, 0] == FS and m["Ts"][0, 0] == 1 / FS
    np.testing.assert_array_equal(m["var_total"], frf.var_total)
    np.testing.assert_array_equal(m["var_noise"], frf.var_noise)
    for k in (0, 7, F_HZ.size - 1):  # cov_total(:, :, k) is the covariance of G(:, :, k)(:)
        np.testing.assert_array_equal(m["cov_total"][:, :, k], frf.cov_total[k])
        np.testing.assert_array_equal(m["cov_noise"][:, :, k], frf.cov_noise[k])
    cd = m["CovarianceData"]
    assert cd.shape == (3, 1, F_HZ.size, 2, 2)
    np.testing.assert_allclose(cd[..., 0, 0] + cd[..., 1, 1], frf.var_total, rtol=1e-15)
    assert not cd[..., 0, 1].any()
    assert [str(x[0][0]) for x in m["OutputName"]] == list(OUTS)
    assert [str(x[0][0]) for x in m["InputName"]] == ["u"]
    assert [str(x[0][0]) for x in m["ResponseUnit"]] == ["rad/A", "(rad/s)/A", "(rad/s)/A"]


def test_frf_to_mat_v73_has_matlab_layout_and_reads_back_equal(cli, frf_file, tmp_path):
    path, frf = frf_file
    out = tmp_path / "frf.mat"
    r = cli("export", path, "-o", out, "--to", "mat73")
    assert r.code == 0, r.stderr
    raw = out.read_bytes()
    assert raw.startswith(b"MATLAB 7.3 MAT-file") and raw[124:128] == b"\x00\x02IM"
    assert matfile_version(out) == (2, 0)  # scipy reads MATLAB's header the same way
    with h5py.File(out, "r") as fh:
        assert fh.userblock_size == 512
        g = fh["G"]
        assert g.attrs["MATLAB_class"] == b"double"
        assert g.shape == (F_HZ.size, 1, 3)  # MATLAB dimensions reversed
        assert g.dtype.names == ("real", "imag")
        G = g["real"][()] + 1j * g["imag"][()]
        np.testing.assert_array_equal(G.T, frf.G)
        np.testing.assert_array_equal(fh["f"][()].T[:, 0], frf.f)
        assert fh["OutputName"].attrs["MATLAB_class"] == b"cell"
        names = ["".join(map(chr, fh[ref][()].ravel())) for ref in fh["OutputName"][()].ravel()]
        assert names == list(OUTS)
        assert fh[fh["OutputName"][0, 0]].attrs["MATLAB_int_decode"] == 2
        np.testing.assert_array_equal(np.moveaxis(
            fh["cov_total"]["real"][()].T + 1j * fh["cov_total"]["imag"][()].T, -1, 0),
            frf.cov_total)
    mat73 = pytest.importorskip("mat73", reason="mat73 (test extra) reads v7.3 files as "
                                "MATLAB does; not installed")
    d = mat73.loadmat(str(out))
    np.testing.assert_array_equal(d["G"], frf.G)
    np.testing.assert_array_equal(d["var_noise"], frf.var_noise)
    assert [n[0] if isinstance(n, list) else n for n in d["OutputName"]] == list(OUTS)
    assert d["fs"] == FS


def test_frf_to_csv(cli, frf_file, tmp_path):
    path, frf = frf_file
    r = cli("export", path, "-o", tmp_path / "frf.csv")
    assert r.code == 0, r.stderr
    rows = list(csv.DictReader((tmp_path / "frf.csv").open()))
    assert len(rows) == 3 * F_HZ.size
    for row in rows[::7]:
        i, k = OUTS.index(row["output"]), list(LINES).index(int(row["line"]))
        g = frf.G[i, 0, k]
        assert complex(float(row["re"]), float(row["im"])) == g  # 17 digits: exact
        assert float(row["f_Hz"]) == frf.f[k]
        assert float(row["mag_dB"]) == pytest.approx(20 * np.log10(abs(g)), abs=1e-12)
        assert float(row["phase_deg"]) == pytest.approx(np.degrees(np.angle(g)), abs=1e-12)
        assert float(row["std_total"]) ** 2 == pytest.approx(frf.var_total[i, 0, k], rel=1e-14)
        assert float(row["std_noise"]) ** 2 == pytest.approx(frf.var_noise[i, 0, k], rel=1e-14)


# --------------------------------------------------------------------------- state space


@pytest.mark.parametrize("tau", [0.0, 0.012, 0.02, 0.047])
def test_discrete_statespace_step_response_is_the_exact_delayed_zoh_one(tau):
    """The held step u = 1 from t = 0 reaches the plant at tau, so the output at t = k T is
    s(kT - tau), s(t) = int_0^t expm(A s) ds B (block exponential, no project code)."""
    p = NOMINAL.replace(tau=tau)
    m = edge_statespace(p, FS)
    A, B = edge_ab(p)
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, B
    x = np.zeros(m.A.shape[0])
    for k in range(12):
        y = m.C @ x
        t = k / FS - tau
        expect = scipy.linalg.expm(M * t)[:3, 3] if t > 0 else np.zeros(3)
        np.testing.assert_allclose(y, expect, rtol=1e-10, atol=1e-13)
        x = m.A @ x + m.B[:, 0]
    assert m.A.shape[0] == 3 + int(np.ceil(tau * FS - 1e-9))


def test_continuous_statespace_is_eq23_with_the_delay_apart():
    p = NOMINAL.replace(tau=0.013)
    m = edge_statespace(p, discrete=False)
    A, B = edge_ab(p)
    np.testing.assert_allclose(m.A, A, rtol=1e-14)
    np.testing.assert_allclose(m.B[:, 0], B, rtol=1e-14)
    assert m.input_delay == 0.013 and m.dt == 0
    s = 2j * np.pi * 1.3
    G = np.linalg.solve(s * np.eye(3) - A, B) * np.exp(-s * 0.013)
    np.testing.assert_allclose(m.frequency_response([1.3])[:, 0, 0], G, rtol=1e-13)


@pytest.mark.parametrize("fmt", ["mat", "mat73", "json"])
def test_fit_statespace_round_trip_equals_the_fit_model_frf(cli, delay_fit, tmp_path, fmt):
    path, result = delay_fit
    assert 0.02 < result.params.tau < 0.04  # a fractional delay: two delay states
    out = tmp_path / ("model.json" if fmt == "json" else "model.mat")
    r = cli("export", path, "-o", out, *(["--to", fmt] if fmt == "mat73" else []))
    assert r.code == 0, r.stderr
    if fmt == "json":
        doc = json.loads(out.read_text())
        assert doc["schema"] == "cubli-sysid/statespace"
        sd, sc = model_from_document(doc, "discrete"), model_from_document(doc, "continuous")
    else:
        if fmt == "mat":
            v = {k: val for k, val in scipy.io.loadmat(out).items() if not k.startswith("_")}
        else:
            v = pytest.importorskip("mat73", reason="mat73 not installed").loadmat(str(out))
        sd = _ss(v, "_d", v["Ts"])
        sc = _ss(v, "_c", 0.0, float(np.squeeze(v["InputDelay_c"])))
        assert float(np.squeeze(v["InputDelay_c"])) == result.params.tau
    assert sd.dt == 1 / FS and sd.A.shape == (5, 5)
    Gd = sd.frequency_response(result.f)[:, 0, :]
    np.testing.assert_allclose(Gd, result.G_model, rtol=1e-12, atol=0)
    from cubli_sysid.edge.model import frf_continuous

    Gc = sc.frequency_response(result.f)[:, 0, :]
    np.testing.assert_allclose(Gc, frf_continuous(result.params, result.f), rtol=1e-12)


def _ss(v: dict, sfx: str, dt, delay: float = 0.0) -> object:
    from cubli_sysid.edge.statespace import StateSpaceModel

    def names(x):
        return tuple(str(np.squeeze(n)) if not isinstance(n, list) else n[0]
                     for n in (x.ravel() if isinstance(x, np.ndarray) else x))

    A = np.atleast_2d(v[f"A{sfx}"])
    return StateSpaceModel(A, np.reshape(v[f"B{sfx}"], (A.shape[0], 1)),
                           np.atleast_2d(v[f"C{sfx}"]), np.reshape(v[f"D{sfx}"], (3, 1)),
                           float(np.squeeze(dt)), names(v[f"StateName{sfx}"]),
                           names(v["InputName"]), names(v["OutputName"]),
                           names(v[f"StateUnit{sfx}"]), names(v["InputUnit"]),
                           names(v["OutputUnit"]), delay)


def test_python_control_statespace_frequency_response_equals_the_fit(delay_fit):
    control = pytest.importorskip(
        "control", reason="python-control not installed (pip install 'cubli-sysid[control]')")
    path, result = delay_fit
    doc = json.loads(path.read_text())
    for fit in (result, doc):
        sys = to_statespace(fit, discrete=True)
        assert sys.dt == 1 / FS and list(sys.output_labels) == list(OUTS)
        resp = control.frequency_response(sys, 2 * np.pi * result.f)
        H = np.asarray(resp.frdata if hasattr(resp, "frdata") else resp.fresp)
        np.testing.assert_allclose(H[:, 0, :], result.G_model, rtol=1e-12, atol=0)
    from cubli_sysid.errors import CubliError

    with pytest.raises(CubliError, match="input delay"):
        to_statespace(result, discrete=False)
    doc["parameters"]["tau"]["value"] = 0.0  # without a delay the continuous model converts
    sysc = to_statespace(doc, discrete=False)
    assert fit_statespace(doc, discrete=False).input_delay == 0.0
    assert sysc.dt == 0 and sysc.nstates == 3


# --------------------------------------------------------------------------- gains


C_MAIN = r"""
#include <stdio.h>
#include "%s"
int main(void) {
    int r, c;
    printf("%%.9g\n", (double)CUBLI_LQR_FS);
%s    return 0;
}
"""


def _c_values(header, names: list[str], tmp_path) -> list[float]:
    """Compile a program that includes ``header`` and prints every gain (gcc -Werror)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not found")
    loops = "".join(
        f"    for (r = 0; r < CUBLI_LQR_{n.upper()}_ROWS; r++)\n"
        f"        for (c = 0; c < CUBLI_LQR_{n.upper()}_COLS; c++)\n"
        f"            printf(\"%.9g\\n\", (double)cubli_lqr_{n}[r][c]);\n" for n in names)
    src = tmp_path / "main.c"
    src.write_text(C_MAIN % (header.name, loops))
    exe = tmp_path / "main"
    r = subprocess.run([gcc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic",
                        f"-I{header.parent}", str(src), "-o", str(exe)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    return [float(x) for x in out.split()]


@pytest.mark.parametrize("model", ["edge", "corner"])
def test_gains_header_compiles_and_ros2_yaml_holds_the_same_gains(cli, tmp_path, model):
    yaml = pytest.importorskip("yaml", reason="PyYAML (test extra) not installed")
    src = data_path("params", "cubli-edge-nominal.toml" if model == "edge"
                    else "cubli-3d-nominal.toml")
    extra = ["--integrator"] if model == "corner" else []
    assert cli("export", src, "-o", tmp_path / "lqr.h", *extra).code == 0
    r = cli("export", src, "-o", tmp_path / "lqr.yaml", "--fs", "50", *extra)
    assert r.code == 0, r.stderr
    doc = yaml.safe_load((tmp_path / "lqr.yaml").read_text())
    assert list(doc) == ["/**"]
    params = doc["/**"]["ros__parameters"]
    names = ["K"] + (["K_i", "phi0"] if model == "corner" else [])
    c_vals = _c_values(tmp_path / "lqr.h", names, tmp_path)
    y_vals = [params["rate_hz"]]
    for n in names:
        vals = params[n]
        assert all(isinstance(v, float) for v in vals)
        assert len(vals) == params[f"{n}_rows"] * params[f"{n}_cols"]
        assert len(params[f"{n}_col_names"]) == params[f"{n}_cols"]
        y_vals += vals
    assert len(c_vals) == len(y_vals)
    np.testing.assert_array_equal(np.float32(y_vals), np.float32(c_vals))
    if model == "edge":  # and they are the nominal LQR, row-major
        assert params["K_col_names"] == list(OUTS)
        np.testing.assert_array_equal(params["K"], lqr_edge(NOMINAL, 50.0).K)


def test_ros2_node_name_and_corner_only_options(cli, tmp_path):
    edge = data_path("params", "cubli-edge-nominal.toml")
    r = cli("export", edge, "-o", tmp_path / "a.yaml", "--node", "/cubli/balance_controller")
    assert r.code == 0 and (tmp_path / "a.yaml").read_text().count(
        "/cubli/balance_controller:\n  ros__parameters:") == 1
    r = cli("export", edge, "-o", tmp_path / "b.yaml", "--node", "bad node!")
    assert r.code == 2 and "node" in r.stderr
    r = cli("export", edge, "-o", tmp_path / "c.h", "--integrator")
    assert r.code == 2 and "corner" in r.stderr


# --------------------------------------------------------------------------- CLI behaviour


def test_export_refuses_wrong_formats_existing_outputs_and_inputs(cli, frf_file, tmp_path):
    path, _ = frf_file
    r = cli("export", path, "-o", tmp_path / "x.yaml")
    assert r.code == 2 and "mat, mat73, csv" in r.stderr and "Traceback" not in r.stderr
    r = cli("export", path, "-o", tmp_path / "x.csv", "--to", "mat")
    assert r.code == 2 and ".mat" in r.stderr
    r = cli("export", path, "-o", tmp_path / "x.txt")
    assert r.code == 2 and "--to" in r.stderr
    assert cli("export", path, "-o", tmp_path / "x.mat").code == 0
    r = cli("export", path, "-o", tmp_path / "x.mat")
    assert r.code == 2 and "--force" in r.stderr
    assert cli("export", path, "-o", tmp_path / "x.mat", "--force").code == 0
    same = tmp_path / "in.mat"  # an HDF5 FRF file named .mat: input and output at once
    shutil.copy(path, same)
    before = same.read_bytes()
    r = cli("export", same, "-o", same, "--force")
    assert r.code == 2 and "input" in r.stderr and same.read_bytes() == before
    same.unlink()
    bad = tmp_path / "notes.json"
    bad.write_text("{}")
    r = cli("export", bad, "-o", tmp_path / "m.mat")
    assert r.code == 2 and "fit" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.json", "x.mat"]


def test_version_states_the_library_versions(cli):
    from importlib.metadata import version

    r = cli("--version")
    assert r.code == 0
    for lib in ("numpy", "scipy", "h5py", "mcap"):
        assert f"{lib} {version(lib)}" in r.stdout


@pytest.mark.parametrize("version", ["5", "7.3"])
def test_multi_input_frf_keeps_matlab_index_order(tmp_path, version):
    """G(i, j, k) in MATLAB is G[i-1, j-1, k-1]; cov_total(:, :, k) follows vec(G(:, :, k))."""
    from cubli_sysid.io.matlab import write_frf_mat

    rng = np.random.default_rng(3)
    ny, nu, F = 3, 2, 5
    G = rng.standard_normal((ny, nu, F)) + 1j * rng.standard_normal((ny, nu, F))
    cov = rng.standard_normal((F, ny * nu, ny * nu)) + 0j
    frf = FRFData(fs=FS, samples_per_period=N, realizations=4, periods=7, outputs=OUTS,
                  inputs=("u1", "u2"), lines=LINES[:F], f=F_HZ[:F], G=G,
                  var_total=np.abs(G), var_noise=np.abs(G) / 2, cov_total=cov, cov_noise=cov,
                  U_R=np.ones((nu, nu, F), complex), Y_R=G)
    out = tmp_path / "m.mat"
    write_frf_mat(out, frf, version)
    if version == "5":
        m = scipy.io.loadmat(out)
        units = [str(x[0][0]) for x in m["ResponseUnit"]]
    else:
        m = pytest.importorskip("mat73", reason="mat73 not installed").loadmat(str(out))
        units = [u[0] if isinstance(u, list) else u for u in m["ResponseUnit"]]
    assert m["G"].shape == (3, 2, 5) and m["G"][2, 1, 4] == G[2, 1, 4]
    np.testing.assert_array_equal(m["G"], G)
    np.testing.assert_array_equal(np.moveaxis(m["cov_total"], -1, 0), cov)
    assert units[:3] == ["rad/A", "(rad/s)/A", "(rad/s)/A"] and len(units) == 6
