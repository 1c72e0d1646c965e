"""`cubli-sysid design` (issue 3): files, exports, C header, errors, determinism."""

from __future__ import annotations

import os
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.io.hdf5 import read_design

FAST = ("--realizations", "2", "--periods", "2")


def _datasets(path):
    """{name: raw bytes} of every dataset of a file."""
    out = {}
    with h5py.File(path, "r") as fh:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = (obj.dtype.str, obj.shape, obj[()].tobytes())
        fh.visititems(visit)
    return out


def test_default_design_file_and_summary(cli, tmp_path):
    out = tmp_path / "design.h5"
    r = cli("design", "-o", out)
    assert r.code == 0, r.stderr
    assert r.stderr == ""
    for text in ("50 (full)", "0.1 to 5 Hz", "N = 500", "10 s", "320 s", "crest factor",
                 "rms [A]", "peak [A]", "0.1500"):
        assert text in r.stdout, text
    d = read_design(out)
    ref = design_multisine()
    assert d.fs == 50 and d.samples_per_period == 500 and d.realizations == 4
    assert d.periods == 7 and d.transient_periods == 1
    np.testing.assert_array_equal(d.lines, ref.lines)
    assert d.phases.tobytes() == ref.phases.tobytes()
    assert d.amplitudes.tobytes() == ref.amplitudes.tobytes()
    with h5py.File(out, "r") as fh:
        g = fh["design"]
        assert fh.attrs["schema"] == "cubli-sysid/design"
        for a in ("fs", "samples_per_period", "periods", "transient_periods", "realizations"):
            assert a in g.attrs
        r_file = g["r"][()]
        assert r_file.shape == (4, 500)
        # r in the file = sum A sin(2 pi k t / N + phi), evaluated here directly
        t = np.arange(500)
        arg = 2 * np.pi * np.outer(g["lines"][()], t)[None] / 500 + g["phases"][()][..., None]
        direct = np.sum(g["amplitudes"][()][None, :, None] * np.sin(arg), axis=1)
        np.testing.assert_allclose(r_file, direct, rtol=0, atol=1e-12)
        assert g["detection_lines"].shape == (0,)
        assert g.attrs["line_type"] == "full" and g.attrs["phase_type"] == "random"
        assert g.attrs["seed"] == 0
        np.testing.assert_allclose(g.attrs["crest_factors"],
                                   np.abs(r_file).max(1) / np.sqrt(np.mean(r_file**2, 1)))


def test_same_seed_identical_datasets(cli, tmp_path):
    args = ("design", "--phases", "minimized", "--lines", "random-odd", "--seed", "7", *FAST)
    assert cli(*args, "-o", tmp_path / "a.h5").code == 0
    assert cli(*args, "-o", tmp_path / "b.h5").code == 0
    a, b = _datasets(tmp_path / "a.h5"), _datasets(tmp_path / "b.h5")
    assert set(a) == {"design/lines", "design/amplitudes", "design/phases", "design/r",
                      "design/detection_lines"}
    assert a == b
    assert cli("design", "--seed", "8", *FAST, "-o", tmp_path / "c.h5").code == 0
    c = _datasets(tmp_path / "c.h5")
    assert c["design/phases"] != a["design/phases"]


def test_existing_output_needs_force(cli, tmp_path):
    out = tmp_path / "d.h5"
    assert cli("design", *FAST, "-o", out).code == 0
    before = out.read_bytes()
    r = cli("design", *FAST, "--seed", "1", "-o", out)
    assert r.code == 2
    assert "--force" in r.stderr and "d.h5" in r.stderr
    assert out.read_bytes() == before
    r = cli("design", *FAST, "--seed", "1", "-o", out, "--force")
    assert r.code == 0
    assert read_design(out).seed == 1


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--f-max", "25"), "--f-max must be below fs/2 = 25 Hz"),
        (("--f-max", "30"), "--f-max"),
        (("--f-min", "0.05"), "--f-min"),
        (("--df", "0.3"), "--df"),
        (("--realizations", "1"), "--realizations"),
        (("--periods", "1"), "--periods"),
        (("--rms", "0"), "--rms"),
        (("--rms", "-1"), "--rms"),
        (("--lines", "even"), "--lines"),
        (("--phases", "flat"), "--phases"),
        (("--export", "pdf"), "--export"),
        (("--rms", "3"), "--max-current 5 A"),
        (("--max-current", "0.2"), "exceeds --max-current 0.2 A"),
        (("--amplitudes", "missing.csv"), "--amplitudes file not found"),
        (("--lines", "random-odd", "--group-size", "1"), "--group-size"),
        (("--realizations", "two"), "--realizations"),
        (("--df", "0.7"), "not an integer"),
    ],
)
def test_bad_arguments_exit_2_and_write_nothing(cli, tmp_path, args, needle):
    out = tmp_path / "design.h5"
    r = cli("design", "-o", out, "--export", "csv", "--export", "c", *args)
    assert r.code == 2
    assert needle in r.stderr
    assert r.stderr.startswith("cubli-sysid: error:")
    assert len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_failure_while_writing_leaves_nothing(cli, tmp_path, monkeypatch):
    import cubli_sysid.io.export as export

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export, "format_c_header", boom)
    r = cli("design", *FAST, "-o", tmp_path / "d.h5", "--export", "csv", "--export", "c")
    assert r.code == 1
    assert list(tmp_path.iterdir()) == []


def test_csv_export_every_period(cli, tmp_path):
    out = tmp_path / "run" / "exc.h5"
    out.parent.mkdir()
    r = cli("design", "-o", out, "--export", "csv", "--realizations", "3", "--periods", "2",
            "--transient-periods", "2", "--lines", "odd")
    assert r.code == 0, r.stderr
    d = read_design(out)
    names = sorted(p.name for p in out.parent.iterdir())
    assert names == ["exc.h5", "exc_r0.csv", "exc_r1.csv", "exc_r2.csv"]
    for i in range(3):
        path = out.parent / f"exc_r{i}.csv"
        lines = path.read_text().splitlines()
        assert lines[0] == "t,r"
        data = np.loadtxt(path, delimiter=",", skiprows=1)
        assert data.shape == (4 * 500, 2)
        np.testing.assert_array_equal(data[:, 0], np.arange(2000) / 50.0)
        full = np.tile(d.r()[i], 4)
        np.testing.assert_array_equal(data[:, 1], full)  # %.17g reads back bit for bit
        # every period the same (periodic signal, transients included)
        np.testing.assert_array_equal(data[:500, 1], data[1500:, 1])
    # repeated export with the same name needs --force too
    r = cli("design", "-o", tmp_path / "x.h5", "--export", "csv", *FAST)
    assert r.code == 0
    (tmp_path / "x.h5").unlink()
    r = cli("design", "-o", tmp_path / "x.h5", "--export", "csv", *FAST)
    assert r.code == 2 and "x_r0.csv" in r.stderr


C_MAIN = r"""
#include <stdio.h>
#include "{header}"

int main(void)
{
    int i, n;
    /* a value check inside C: the pointer table and the tables agree, sizes are right */
    if (sizeof(cubli_multisine_r0) / sizeof(cubli_multisine_r0[0]) != CUBLI_MULTISINE_N)
        return 3;
    if (cubli_multisine_table[CUBLI_MULTISINE_R - 1][7] !=
        cubli_multisine_r{last}[7])
        return 4;
    if (CUBLI_MULTISINE_FS != 50.0f || CUBLI_MULTISINE_P != {P})
        return 5;
    printf("%d %d %d %d %.9g %.9g\n", CUBLI_MULTISINE_N, CUBLI_MULTISINE_R, CUBLI_MULTISINE_P,
           CUBLI_MULTISINE_P_TRANSIENT, (double)CUBLI_MULTISINE_FS,
           (double)CUBLI_MULTISINE_PEAK);
    for (i = 0; i < CUBLI_MULTISINE_R; i++)
        for (n = 0; n < CUBLI_MULTISINE_N; n++)
            printf("%a\n", (double)cubli_multisine_table[i][n]); /* exact, hex */
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
@pytest.mark.parametrize("std", [None, "-std=c99"])
def test_c_header_compiles_and_tables_equal_r(cli, tmp_path, std):
    out = tmp_path / "design.h5"
    r = cli("design", "-o", out, "--export", "c", "--phases", "minimized", "--periods", "3",
            "--realizations", "3")
    assert r.code == 0, r.stderr
    header = tmp_path / "design.h"
    assert header.exists()
    text = header.read_text()
    assert "static const float cubli_multisine_r0[CUBLI_MULTISINE_N]" in text
    assert str(tmp_path) not in text  # no machine paths in the export
    src = tmp_path / "main.c"
    src.write_text(C_MAIN.replace("{header}", "design.h").replace("{last}", "2")
                   .replace("{P}", "3"))
    exe = tmp_path / "main"
    flags = ["-Wall", "-Wextra", "-Werror"] + ([std, "-pedantic"] if std else [])
    cc = subprocess.run(["gcc", *flags, "-o", str(exe), str(src)], capture_output=True,
                        text=True, cwd=tmp_path)
    assert cc.returncode == 0, cc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0
    first, *vals = run.stdout.split("\n")
    N, R, P, Pt, fs, peak = first.split()
    assert (int(N), int(R), int(P), int(Pt), float(fs)) == (500, 3, 3, 1, 50.0)
    table = np.array([float.fromhex(v) for v in vals if v]).reshape(3, 500)
    d = read_design(out)
    rr = d.r()
    np.testing.assert_array_equal(table, rr.astype(np.float32).astype(float))
    np.testing.assert_allclose(table, rr, rtol=0, atol=2**-24 * 0.25)
    assert np.float32(peak) == np.float32(np.abs(rr).max())


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_c_header_alone_compiles_unused(tmp_path):
    """Including the header without using every table must not warn."""
    from cubli_sysid.io.export import format_c_header

    d = design_multisine(realizations=2, periods=2, df=0.25, f_min=0.25, f_max=2.0)
    (tmp_path / "x.h").write_text(format_c_header(d, "x.h5"))
    (tmp_path / "u.c").write_text('#include "x.h"\n#include "x.h"\n'
                                  "int main(void) { return cubli_multisine_r1[0] > 1.0f; }\n")
    cc = subprocess.run(["gcc", "-Wall", "-Wextra", "-Werror", "-c", "u.c", "-o", "u.o"],
                        capture_output=True, text=True, cwd=tmp_path)
    assert cc.returncode == 0, cc.stderr


def test_amplitudes_option(cli, tmp_path):
    from cubli_sysid.io.files import data_path

    csv = data_path("examples", "amplitudes-pole.csv")
    out = tmp_path / "d.h5"
    r = cli("design", "-o", out, "--amplitudes", csv, *FAST, "--rms", "0.2")
    assert r.code == 0, r.stderr
    d = read_design(out)
    assert d.extra["amplitude_source"] == "amplitudes-pole.csv"
    assert np.sqrt(np.sum(d.amplitudes**2) / 2) == pytest.approx(0.2, rel=1e-12)
    # 1.6 Hz carries twice the amplitude of 5 Hz, per the example file
    a = dict(zip(np.round(d.f, 6), d.amplitudes, strict=True))
    assert a[1.6] / a[5.0] == pytest.approx(2.0, rel=1e-9)


def test_random_odd_cli_records_detection_lines(cli, tmp_path):
    out = tmp_path / "d.h5"
    r = cli("design", "-o", out, "--lines", "random-odd", "--group-size", "4", *FAST)
    assert r.code == 0, r.stderr
    assert "detection lines" in r.stdout
    d = read_design(out)
    X = np.abs(np.fft.rfft(d.r(), axis=-1))
    assert np.all(X[:, d.detection_lines] <= 1e-12 * X.max())
    assert d.lines.size == 25 - 6 and d.detection_lines.size == 50 - 19


def test_help_lists_options(cli):
    r = cli("design", "--help")
    assert r.code == 0
    for opt in ("--fs", "--f-min", "--f-max", "--df", "--realizations", "--periods",
                "--transient-periods", "--rms", "--seed", "--lines", "--group-size",
                "--phases", "--amplitudes", "--max-current", "--export", "--force"):
        assert opt in r.stdout, opt


def test_relative_output_written_in_cwd(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = cli("design", "-o", "rel.h5", "--export", "c", *FAST)
    assert r.code == 0, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["rel.h", "rel.h5"]


def test_never_overwrites_the_amplitude_input(cli, tmp_path):
    csv = tmp_path / "d_r1.csv"
    csv.write_text("f,amplitude\n0,1\n25,2\n")
    before = csv.read_bytes()
    for args, why in ((("-o", csv), "a design file must end in .h5 or .hdf5"),
                      (("-o", tmp_path / "d.h5", "--export", "csv"), "is also an input")):
        r = cli("design", *args, "--amplitudes", csv, "--force", *FAST)
        assert r.code == 2
        assert why in r.stderr and "d_r1.csv" in r.stderr
        assert csv.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d_r1.csv"]


def test_export_name_clash_with_output(cli, tmp_path):
    # a design file named like its C header export is refused by its suffix (.h5/.hdf5)
    r = cli("design", "-o", tmp_path / "d.h", "--export", "c", *FAST)
    assert r.code == 2 and "a design file must end in .h5 or .hdf5" in r.stderr
    assert list(tmp_path.iterdir()) == []
    # the library still refuses an export that would land on the design file
    from cubli_sysid.errors import CubliError
    from cubli_sysid.excitation.design import design_multisine
    from cubli_sysid.io.export import write_design_files

    d = design_multisine(fs=50, df=1, f_min=1, f_max=5, realizations=2, periods=2)
    with pytest.raises(CubliError, match="would overwrite the design file"):
        write_design_files(tmp_path / "d.h", d, export=["c"])
    assert list(tmp_path.iterdir()) == []


def test_schroeder_warns_on_one_line(cli, tmp_path):
    r = cli("design", "-o", tmp_path / "s.h5", "--phases", "schroeder", *FAST)
    assert r.code == 0
    assert r.stderr.startswith("warning: --phases schroeder is deterministic")
    assert len(r.stderr.strip().splitlines()) == 1
    assert "1.720" in r.stdout
