"""User-experience fixes of the I/O layer, ``design`` and ``estimate``: wrong output
suffixes, directory-like outputs, message wording, binary parameter files, corner and
design files given where an edge experiment is expected, early refusal of missing MCAP
topics, ``inspect`` output, design size limits, ``--export`` lists and ``--group-size``."""

from __future__ import annotations

import json
import time

import h5py
import numpy as np
import pytest
from conftest import run_cli

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import MAX_REALIZATIONS, design_multisine
from cubli_sysid.io import mcap_read
from cubli_sysid.io.channels import default_channel_map
from cubli_sysid.io.export import export_paths, split_formats
from cubli_sysid.io.files import check_input_file, check_output_path, require_suffix
from cubli_sysid.io.hdf5 import read_design, read_experiment, write_design
from cubli_sysid.io.params import read_params

FAST = ("--fs", "50", "--df", "1", "--f-min", "1", "--f-max", "5", "--realizations", "2",
        "--periods", "2")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small design, its edge experiment and FRF, and a corner experiment with MCAP."""
    tmp = tmp_path_factory.mktemp("ux")
    p = {k: tmp / v for k, v in dict(design="dm.h5", exp="e.h5", frf="frf.h5", corner="c1.h5",
                                      corner_mcap="c1.mcap").items()}
    for args in (("design", "-o", p["design"], *FAST),
                 ("simulate", p["design"], "-o", p["exp"]),
                 ("estimate", p["exp"], "-o", p["frf"]),
                 ("simulate", "--mode", "corner", "-o", p["corner"], "--mcap", p["corner_mcap"],
                  "--duration", "4")):
        r = run_cli(*map(str, args))
        assert r.code == 0, (args, r.stderr)
    return p


# --------------------------------------------------------------------------- 1. suffixes


def test_require_suffix_names_output_what_and_suffixes(tmp_path):
    with pytest.raises(CubliError) as info:
        require_suffix("d.txt", (".h5", ".hdf5"), "a design file")
    assert str(info.value) == "output d.txt: a design file must end in .h5 or .hdf5"
    with pytest.raises(CubliError, match=r"must end in \.json$"):
        require_suffix(tmp_path / "fit.toml", (".json",), "a fit file")
    for ok in ("x.h5", "dir/x.HDF5", tmp_path / "y.hdf5"):
        assert str(require_suffix(ok, (".h5", ".hdf5"), "a design file")).lower().endswith(
            (".h5", ".hdf5"))


def test_design_refuses_non_hdf5_output(cli, tmp_path):
    out = tmp_path / "d.txt"
    r = cli("design", "-o", str(out), *FAST)
    assert r.code == 2
    assert "d.txt: a design file must end in .h5 or .hdf5" in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_estimate_refuses_mcap_named_frf_output(cli, files, tmp_path):
    out = tmp_path / "f7.mcap"
    r = cli("estimate", str(files["exp"]), "-o", str(out))
    assert r.code == 2
    assert "f7.mcap: an FRF file must end in .h5 or .hdf5" in r.stderr
    assert not out.exists()


# --------------------------------------------------------------------------- 2. dir/ output


def test_check_output_path_refuses_trailing_separator(tmp_path):
    target = f"{tmp_path}/somedir/"
    with pytest.raises(CubliError, match="names a directory; give a file name"):
        check_output_path(target)
    assert check_output_path(tmp_path / "somefile.h5") == tmp_path / "somefile.h5"


@pytest.mark.parametrize("cmd", ["design", "estimate"])
def test_cli_output_with_trailing_slash_writes_nothing(cli, files, tmp_path, monkeypatch, cmd):
    monkeypatch.chdir(tmp_path)
    args = ("design", "-o", "somedir/", *FAST) if cmd == "design" else \
        ("estimate", str(files["exp"]), "-o", "somedir/")
    r = cli(*args)
    assert r.code == 2
    assert "output somedir/ names a directory; give a file name" in r.stderr
    assert not (tmp_path / "somedir").exists()
    assert "wrote" not in r.stdout


# --------------------------------------------------------------------------- 3. "file file"


@pytest.mark.parametrize(("what", "noun"), [("FRF file", "FRF file"), ("design", "design file"),
                                            ("--amplitudes", "--amplitudes file")])
def test_check_input_file_says_file_once(tmp_path, what, noun):
    with pytest.raises(CubliError) as info:
        check_input_file(tmp_path / "nothere.h5", what)
    msg = str(info.value)
    assert msg.startswith(f"{noun} not found: ") and "file file" not in msg
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    with pytest.raises(CubliError, match=f"^{noun} is empty: "):
        check_input_file(empty, what)
    with pytest.raises(CubliError, match="is a directory, not a file") as info:
        check_input_file(tmp_path, what)
    assert "file file" not in str(info.value)


def test_fit_missing_frf_message(cli, tmp_path):
    r = cli("fit", str(tmp_path / "nothere.h5"), "-o", str(tmp_path / "x.json"))
    assert r.code == 2
    assert "FRF file not found" in r.stderr and "file file" not in r.stderr


# --------------------------------------------------------------------------- 4. binary TOML


def test_read_params_refuses_binary_file(files):
    with pytest.raises(CubliError) as info:
        read_params(files["exp"])
    assert str(info.value) == f"{files['exp']}: not a text TOML file (binary content)"


def test_read_params_refuses_nul_bytes_in_valid_utf8(tmp_path):
    p = tmp_path / "nul.toml"
    p.write_bytes(b"[parameters]\x00\nK_m = 0.03\n")
    with pytest.raises(CubliError, match="binary content"):
        read_params(p)


def test_simulate_with_binary_params_is_one_clear_line(cli, files, tmp_path):
    r = cli("simulate", str(files["design"]), "-o", str(tmp_path / "z.h5"),
            "--params", str(files["exp"]))
    assert r.code == 2
    assert "not a text TOML file (binary content)" in r.stderr
    assert "codec" not in r.stderr and "Traceback" not in r.stderr


# --------------------------------------------------------------------------- 5. wrong kinds


def test_estimate_corner_experiment_with_an_edge_design_is_refused(cli, files, tmp_path):
    # a corner log is estimated as a MIMO experiment (docs/corner.md); an edge design
    # cannot be its design
    r = cli("estimate", str(files["corner"]), "--design", str(files["design"]), "-o",
            str(tmp_path / "f.h5"))
    assert r.code == 2
    assert "a single-input design" in r.stderr and "/design3d" in r.stderr
    assert "channel map" not in r.stderr


def test_read_experiment_on_design_file_says_design(files):
    with pytest.raises(CubliError) as info:
        read_experiment(files["design"])
    msg = str(info.value)
    assert "it is a design file" in msg and "--channels" not in msg


def test_read_experiment_on_frf_corner_and_foreign(files, tmp_path):
    with pytest.raises(CubliError, match="it is an FRF file"):
        read_experiment(files["frf"])
    with pytest.raises(CubliError, match=r"corner \(3-input\) experiment"):
        read_experiment(files["corner"])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as fh:
        fh["log/r"] = np.zeros(10)
    with pytest.raises(CubliError) as info:
        read_experiment(foreign)
    msg = str(info.value)
    assert "cubli-sysid estimate reads other layouts through a channel map" in msg
    assert "--channels" not in msg
    # a file with a /design group but no realizations and no schema is a design file too
    bare = tmp_path / "bare.h5"
    with h5py.File(bare, "w") as fh:
        fh.create_group("design")
    with pytest.raises(CubliError, match="it is a design file"):
        read_experiment(bare)


def test_report_with_design_as_experiment(cli, files, tmp_path):
    r = cli("report", str(files["frf"]), "--experiment", str(files["design"]), "-o",
            str(tmp_path / "r.html"))
    assert r.code == 2
    assert "it is a design file" in r.stderr and "--channels" not in r.stderr


# --------------------------------------------------------------------------- 6. early topics


def test_missing_topic_refused_from_summary_before_decoding(files, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("decoded messages before checking topics")

    monkeypatch.setattr(mcap_read, "scan_messages", boom)
    monkeypatch.setattr("cubli_sysid.io.mcap_fast.read_signals_fast", boom)
    assert mcap_read.summary_topics([files["corner_mcap"]]) is not None
    with pytest.raises(CubliError) as info:
        mcap_read.read_signals([files["corner_mcap"]], default_channel_map())
    msg = str(info.value)
    assert "is in none of the logs" in msg and "/cubli/excitation" in msg


def test_missing_topic_without_summary_still_found_by_scan(files, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = files["corner_mcap"].read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])  # no footer, no summary
    assert mcap_read.summary_topics([cut]) is None
    with pytest.warns(Warning), pytest.raises(CubliError, match="is in none of the logs"):
        mcap_read.read_signals([cut], default_channel_map())


def test_estimate_corner_mcap_fails_fast(cli, files, tmp_path):
    t0 = time.perf_counter()
    r = cli("estimate", str(files["corner_mcap"]), "--design", str(files["design"]), "-o",
            str(tmp_path / "f.h5"))
    assert r.code == 2 and "is in none of the logs" in r.stderr
    assert time.perf_counter() - t0 < 5.0


# --------------------------------------------------------------------------- 7. inspect


def test_field_paths_array_tail_range_and_count():
    fp = dict(mcap_read.field_paths({"cov": list(range(9)), "two": [1.0, 2.0],
                                     "four": [0, 1, 2, 3]}))
    assert fp["cov[0]"] == "int" and fp["cov[2]"] == "int" and "cov[3]" not in fp
    assert fp["cov[3..8]"] == "6 more elements (of 9: [0..8])"
    assert fp["four[3..3]"] == "1 more element (of 4: [0..3])"
    assert not any(k.startswith("two[") and ".." in k for k in fp)


def test_inspect_json_keeps_numbers(cli, files):
    r = cli("inspect", "--json", str(files["exp"]))
    assert r.code == 0, r.stderr
    attrs = json.loads(r.stdout)["attributes"]
    assert attrs["fs"] == 50.0 and isinstance(attrs["fs"], float)
    assert attrs["schema_version"] == 1 and isinstance(attrs["schema_version"], int)
    assert attrs["schema"] == "cubli-sysid/experiment"


def test_inspect_json_array_and_nonfinite_attributes(cli, tmp_path):
    p = tmp_path / "a.h5"
    with h5py.File(p, "w") as fh:
        fh.attrs["gains"] = np.array([1.5, 2.0])
        fh.attrs["n"] = np.int32(7)
        fh.attrs["bad"] = np.nan
        fh["x"] = np.zeros(3)
    r = cli("inspect", "--json", str(p))
    assert r.code == 0, r.stderr
    attrs = json.loads(r.stdout)["attributes"]
    assert attrs["gains"] == [1.5, 2.0] and attrs["n"] == 7 and attrs["bad"] == "nan"


# --------------------------------------------------------------------------- 8. sizes


def test_design_refuses_huge_realization_count_fast(cli, tmp_path):
    t0 = time.perf_counter()
    r = cli("design", "-o", str(tmp_path / "y.h5"), "--realizations", "100000", "--periods",
            "1000")
    assert r.code == 2, r.stderr
    assert "--realizations 100000" in r.stderr and str(MAX_REALIZATIONS) in r.stderr
    assert time.perf_counter() - t0 < 5.0
    assert list(tmp_path.iterdir()) == []


def test_design_refuses_too_many_samples_naming_options():
    with pytest.raises(CubliError) as info:
        design_multisine(periods=10**6)
    msg = str(info.value)
    for opt in ("--realizations", "--periods", "--transient-periods"):
        assert opt in msg


def test_design_at_the_realization_limit_writes_and_reads_back(tmp_path):
    d = design_multisine(fs=50, df=5, f_min=5, f_max=20, realizations=MAX_REALIZATIONS,
                         periods=2)
    p = write_design(tmp_path / "big.h5", d)
    back = read_design(p)
    assert back.realizations == MAX_REALIZATIONS
    np.testing.assert_array_equal(np.asarray(back.extra["crest_factors"]),
                                  d.extra["crest_factors"])
    with pytest.raises(CubliError, match="--realizations"):
        design_multisine(fs=50, df=5, f_min=5, f_max=20, realizations=MAX_REALIZATIONS + 1,
                         periods=2)


# --------------------------------------------------------------------------- 9. --export


def test_split_formats_and_export_paths_accept_commas(tmp_path):
    assert split_formats(["c,csv"]) == ["c", "csv"]
    assert split_formats(["csv", " c , csv", ""]) == ["csv", "c", "csv"]
    assert export_paths(tmp_path / "d.h5", ["c,csv"], 2) == \
        export_paths(tmp_path / "d.h5", ["c", "csv"], 2)
    with pytest.raises(CubliError, match="got 'txt'"):
        export_paths(tmp_path / "d.h5", ["csv,txt"], 2)


def test_design_export_comma_list(cli, tmp_path):
    out = tmp_path / "d.h5"
    r = cli("design", "-o", str(out), "--export", "c,csv", *FAST)
    assert r.code == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h", "d.h5", "d_r0.csv",
                                                          "d_r1.csv"]


# --------------------------------------------------------------------------- 10. group size


def test_group_size_without_random_odd_is_refused(cli, tmp_path):
    r = cli("design", "-o", str(tmp_path / "d.h5"), "--group-size", "5", *FAST)
    assert r.code == 2
    assert "--group-size only applies to --lines random-odd" in r.stderr
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(CubliError, match="--group-size only applies"):
        design_multisine(lines="odd", group_size=3)


def test_group_size_with_random_odd_and_default(cli, tmp_path):
    r = cli("design", "-o", str(tmp_path / "d.h5"), "--lines", "random-odd", "--group-size",
            "4", "--fs", "50", "--df", "0.1", "--realizations", "2", "--periods", "2")
    assert r.code == 0, r.stderr
    assert read_design(tmp_path / "d.h5").extra["group_size"] == 4
    assert design_multisine(lines="random-odd").extra["group_size"] == 3
    assert "group_size" not in design_multisine(lines="odd").extra


def test_fit_and_report_outputs_need_their_suffix(cli, tmp_path):
    frf = tmp_path / "f.h5"
    frf.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)  # never read: suffixes come first
    r = cli("fit", frf, "-o", tmp_path / "fit.toml")
    assert r.code == 2 and "fit.toml: a fit file must end in .json" in r.stderr
    r = cli("fit", frf, "-o", tmp_path / "fit.json", "--params-out", tmp_path / "p.json")
    assert r.code == 2 and "--params-out" in r.stderr
    r = cli("report", frf, "-o", tmp_path / "r.pdf", "--format", "html")
    assert r.code == 2 and "--format html contradicts" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.h5"]


def test_max_current_hint_suggests_only_what_can_work(cli, tmp_path):
    r = cli("design", "-o", tmp_path / "a.h5", "--max-current", "0.1")
    assert r.code == 2 and "lower --rms to at most" in r.stderr
    assert "minimized" not in r.stderr  # 0.15 A rms needs a peak of at least ~0.2 A
    r = cli("design", "-o", tmp_path / "b.h5", "--max-current", "0.3")
    assert r.code == 2 and "or use --phases minimized" in r.stderr
    r = cli("design", "-o", tmp_path / "c.h5", "--max-current", "0.3", "--phases", "minimized")
    assert r.code == 0, r.stderr
    rms_fit = float(cli("design", "-o", tmp_path / "d.h5", "--max-current", "0.1")
                    .stderr.split("at most ")[1].split(" A")[0])
    r = cli("design", "-o", tmp_path / "d.h5", "--max-current", "0.1", "--rms", str(rms_fit))
    assert r.code == 0, r.stderr  # the suggested rms does fit


def test_report_output_naming_a_directory_is_refused(cli, tmp_path):
    frf = tmp_path / "f.h5"
    frf.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    r = cli("report", frf, "-o", f"{tmp_path}/rr/", "--format", "html")
    assert r.code == 2 and "names a directory" in r.stderr
    assert not (tmp_path / "rr").exists()


def test_report_realization_needs_an_experiment(cli, tmp_path):
    from cubli_sysid.workflows.demo import run_demo

    res = run_demo(tmp_path / "d", fast=True, pdf=False)
    r = cli("report", res.files["frf"], "-o", tmp_path / "r.html", "--realization", "2")
    assert r.code == 2 and "--realization 2 needs --experiment" in r.stderr
    r = cli("report", res.files["frf"], "-o", tmp_path / "r.html", "--realization", "2",
            "--experiment", res.files["experiment_h5"])
    assert r.code == 0, r.stderr


def test_design_with_fewer_periods_than_the_log_is_warned(tmp_path):
    import warnings

    from cubli_sysid.edge.simulation import simulate_edge
    from cubli_sysid.errors import CubliWarning
    from cubli_sysid.io.ingest import load_experiment
    from cubli_sysid.io.mcap_ros2 import write_ros2_mcap

    small = dict(fs=50, f_min=0.5, f_max=5, df=0.5, realizations=2, seed=4)
    played = design_multisine(periods=3, **small)
    shorter = design_multisine(periods=2, **small)
    np.testing.assert_array_equal(played.phases, shorter.phases)
    log = write_ros2_mcap(tmp_path / "e.mcap", simulate_edge(played, seed=1))
    with pytest.warns(CubliWarning, match="one more period .* is it the design of this"):
        load_experiment([log], design=shorter)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CubliWarning)
        load_experiment([log], design=played)  # the right design: no such warning
