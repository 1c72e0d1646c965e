"""HDF5 files: round trips, untrusted-file defences, and a mutation fuzz of the readers."""

from __future__ import annotations

import os
import time

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.experiment import SIGNAL_UNITS, Experiment
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.frf_file import read_frf, write_frf
from cubli_sysid.io.hdf5 import read_design, read_experiment, write_design, write_experiment


def _design(R: int = 2, N: int = 40, seed: int = 1) -> Design:
    rng = np.random.default_rng(seed)
    lines = np.array([1, 2, 3, 5, 7])
    return Design(
        fs=50.0, samples_per_period=N, periods=3, transient_periods=1, lines=lines,
        amplitudes=np.full(lines.size, 0.05), phases=rng.uniform(0, 2 * np.pi, (R, lines.size)),
        seed=seed,
    )


def _experiment(design: Design, seed: int = 2) -> Experiment:
    rng = np.random.default_rng(seed)
    n = design.samples_per_realization
    reals = []
    for i in range(design.realizations):
        sig = {s: rng.standard_normal(n) for s in SIGNAL_UNITS}
        sig["r"] = design.r_full(i)
        reals.append(sig)
    return Experiment(design, reals, design.fs, metadata={"seed": seed, "note": "test"})


def _frf(ny: int = 3, F: int = 5, R: int = 2, seed: int = 3) -> FRFData:
    rng = np.random.default_rng(seed)

    def c(*shape):
        return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)

    return FRFData(
        fs=50.0, samples_per_period=40, realizations=R, periods=3,
        outputs=("theta_h", "omega_h", "omega_w")[:ny], lines=np.arange(1, F + 1),
        f=np.arange(1, F + 1) * 50.0 / 40, G=c(ny, 1, F), var_total=rng.random((ny, 1, F)),
        var_noise=rng.random((ny, 1, F)), cov_total=c(F, ny, ny), cov_noise=c(F, ny, ny),
        U_R=c(1, 1, F), Y_R=c(ny, 1, F), G_realizations=c(R, ny, 1, F), quality={"dropped": 0},
        spectra_cov_noise=c(F, 1, ny + 1, ny + 1), spectra_cov_total=c(F, 1, ny + 1, ny + 1),
    )


def test_design_round_trip_is_exact(tmp_path):
    d = _design()
    p = write_design(tmp_path / "d.h5", d)
    d2 = read_design(p)
    for name in ("lines", "amplitudes", "phases", "detection_lines"):
        np.testing.assert_array_equal(getattr(d2, name), getattr(d, name))
    assert (d2.fs, d2.samples_per_period, d2.periods, d2.transient_periods, d2.seed) == (
        d.fs, d.samples_per_period, d.periods, d.transient_periods, d.seed)
    with h5py.File(p) as fh:  # the stored r follows the brief's formula, evaluated directly
        t = np.arange(d.samples_per_period)
        direct = np.array([
            sum(a * np.sin(2 * np.pi * k * t / d.samples_per_period + ph)
                for k, a, ph in zip(d.lines, d.amplitudes, phases, strict=True))
            for phases in d.phases
        ])
        np.testing.assert_allclose(fh["design/r"][()], direct, atol=1e-13)


def test_experiment_and_frf_round_trip(tmp_path):
    d = _design()
    e = _experiment(d)
    read = read_experiment(write_experiment(tmp_path / "e.h5", e))
    assert read.metadata == {"seed": 2, "note": "test"}
    assert read.units == SIGNAL_UNITS
    for a, b in zip(read.realizations, e.realizations, strict=True):
        for s in SIGNAL_UNITS:
            np.testing.assert_array_equal(a[s], b[s])
    frf = _frf()
    back = read_frf(write_frf(tmp_path / "f.h5", frf, design=d))
    for name in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R",
                 "G_realizations", "lines", "f"):
        np.testing.assert_array_equal(getattr(back, name), getattr(frf, name))
    assert back.outputs == frf.outputs and back.quality == frf.quality
    assert read_design(tmp_path / "f.h5").seed == d.seed


def test_existing_output_needs_force_and_nothing_partial_is_left(tmp_path):
    d = _design()
    p = write_design(tmp_path / "d.h5", d)
    before = p.read_bytes()
    with pytest.raises(CubliError, match="exists"):
        write_design(p, _design(seed=9))
    assert p.read_bytes() == before
    write_design(p, _design(seed=9), force=True)
    assert read_design(p).seed == 9
    bad = _experiment(d)
    bad.realizations[0]["u"] = bad.realizations[0]["u"][:-1]
    with pytest.raises(CubliError, match="unequal"):
        write_experiment(tmp_path / "bad.h5", bad)
    assert sorted(os.listdir(tmp_path)) == ["d.h5"]


def test_refuses_links_virtual_and_external_storage(tmp_path):
    d = _design()
    e = _experiment(d)
    good = write_experiment(tmp_path / "e.h5", e)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as fh:
        fh["x"] = np.zeros(d.samples_per_realization)

    def variant(name, mutate):
        p = tmp_path / name
        p.write_bytes(good.read_bytes())
        with h5py.File(p, "a") as fh:
            del fh["realizations/0/u"]
            mutate(fh["realizations/0"])
        return p

    ext = variant("ext.h5", lambda g: g.__setitem__("u", h5py.ExternalLink(str(other), "x")))
    soft = variant("soft.h5", lambda g: g.__setitem__("u", h5py.SoftLink("/realizations/0/r")))

    def vds(g):
        layout = h5py.VirtualLayout(shape=(d.samples_per_realization,), dtype="f8")
        layout[:] = h5py.VirtualSource(str(other), "x", shape=(d.samples_per_realization,))
        g.create_virtual_dataset("u", layout)

    virt = variant("vds.h5", vds)
    raw = tmp_path / "raw.bin"
    raw.write_bytes(np.zeros(d.samples_per_realization).tobytes())
    extern = variant("extern.h5", lambda g: g.create_dataset(
        "u", shape=(d.samples_per_realization,), dtype="f8",
        external=[(str(raw), 0, h5py.h5f.UNLIMITED)]))
    for p, what in [(ext, "links"), (soft, "links"), (virt, "virtual"), (extern, "external")]:
        with pytest.raises(CubliError, match=what):
            read_experiment(p)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda fh: fh["realizations/0/u"].__setitem__(3, np.nan), "non-finite value at sample 3"),
        (lambda fh: fh.attrs.__setitem__("schema", "other"), "not a cubli-sysid experiment"),
        (lambda fh: fh["design"].attrs.__setitem__("fs", 100.0), "differs from the design"),
        (lambda fh: fh["design"].attrs.__setitem__("realizations", 3), "phases"),
        (lambda fh: fh["design/r"].__setitem__((0, 0), 1.0), "does not match"),
        (lambda fh: fh.__delitem__("realizations/1/r"), "missing signal 'r'"),
    ],
)
def test_bad_experiment_content_names_the_problem(tmp_path, mutate, message):
    p = write_experiment(tmp_path / "e.h5", _experiment(_design()))
    with h5py.File(p, "a") as fh:
        mutate(fh)
    with pytest.raises(CubliError, match=message):
        read_experiment(p)


def test_wrong_shape_and_dtype_are_refused(tmp_path):
    p = write_experiment(tmp_path / "e.h5", _experiment(_design()))
    q = tmp_path / "q.h5"
    q.write_bytes(p.read_bytes())
    with h5py.File(p, "a") as fh:
        x = fh["realizations/0/u"][()]
        del fh["realizations/0/u"]
        fh["realizations/0/u"] = x.reshape(-1, 2)
    with pytest.raises(CubliError, match="expected 1-D"):
        read_experiment(p)
    with h5py.File(q, "a") as fh:
        n = fh["realizations/0/u"].shape[0]
        del fh["realizations/0/u"]
        fh["realizations/0/u"] = np.array([b"x"] * n)
    with pytest.raises(CubliError, match="numeric"):
        read_experiment(q)


def test_not_hdf5_empty_missing(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    with pytest.raises(CubliError, match="not a readable HDF5"):
        read_experiment(junk)
    with pytest.raises(CubliError, match="empty"):
        read_design(empty)
    with pytest.raises(CubliError, match="not found"):
        read_frf(tmp_path / "nope.h5")
    with pytest.raises(CubliError, match="no /frf"):
        read_frf(write_design(tmp_path / "d.h5", _design()))


_SEED_FILES: dict[str, bytes] = {}


def _seed_bytes(kind: str, tmp_root) -> bytes:
    if kind not in _SEED_FILES:
        p = tmp_root / f"seed-{kind}.h5"
        if kind == "experiment":
            write_experiment(p, _experiment(_design(N=16)))
        else:
            write_frf(p, _frf(F=3))
        _SEED_FILES[kind] = p.read_bytes()
    return _SEED_FILES[kind]


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    kind=st.sampled_from(["experiment", "frf"]),
    flips=st.lists(st.tuples(st.integers(0, 10**9), st.integers(1, 255)), max_size=8),
    cut=st.one_of(st.none(), st.integers(0, 10**9)),
    dup=st.one_of(st.none(), st.tuples(st.integers(0, 10**9), st.integers(1, 512))),
)
def test_fuzz_mutated_files_raise_only_cubli_error(tmp_path, kind, flips, cut, dup):
    """Bytes flipped, truncated or duplicated: only CubliError escapes, in bounded time."""
    data = bytearray(_seed_bytes(kind, tmp_path))
    for pos, x in flips:
        data[pos % len(data)] ^= x
    if dup is not None:
        at, n = dup
        at %= len(data)
        data[at:at] = data[at:at + n]
    if cut is not None:
        del data[cut % len(data):]
    p = tmp_path / f"mut-{kind}.h5"
    p.write_bytes(bytes(data))
    t0 = time.perf_counter()
    try:
        (read_experiment if kind == "experiment" else read_frf)(p)
    except CubliError:
        pass
    assert time.perf_counter() - t0 < 10


def test_global_heap_that_would_hang_hdf5_is_refused(tmp_path):
    """One damaged object size in a global heap (where string attributes live) can make
    the HDF5 library loop forever on the attribute; the reader refuses the file first."""
    p = tmp_path / "frf.h5"
    write_frf(p, _frf(F=3))
    data = bytearray(p.read_bytes())
    at = data.find(b"GCOL")
    assert at >= 0 and data[at + 4] == 1
    # the first object's size made to jump the walk onto 16 zero bytes (read as a
    # free-space object of size 0), as in a fuzzed file that hung the library
    q = at + 16
    end = at + int.from_bytes(data[at + 8:at + 16], "little")
    z = next(z for z in range(q + 24, end - 16, 8) if not any(data[z:z + 16]))
    data[q + 8:q + 16] = (z - q - 16).to_bytes(8, "little")
    m = tmp_path / "bad.h5"
    m.write_bytes(bytes(data))
    t0 = time.perf_counter()
    with pytest.raises(CubliError, match="damaged HDF5 global heap"):
        read_frf(m)
    assert time.perf_counter() - t0 < 5
    read_frf(p)  # the intact file reads
    # a size that wraps the library's 64-bit pointer arithmetic to a step of 0
    data = bytearray(p.read_bytes())
    data[q + 8:q + 16] = (2**64 - 16).to_bytes(8, "little")
    m.write_bytes(bytes(data))
    with pytest.raises(CubliError, match="damaged HDF5 global heap"):
        read_frf(m)
