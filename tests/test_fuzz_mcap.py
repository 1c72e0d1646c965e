"""Fuzzing the log readers (issue 8): mutated logs may only raise CubliError.

Valid MCAP files of a tiny design (ROS 2 CDR chunked with zstd or lz4 in small chunks, ROS 2
without chunks/summary/index, JSON), and HDF5 logs (an experiment file, a foreign file read
through a channel map; ``tests/test_hdf5_io.py`` fuzzes the HDF5 readers themselves) are
mutated by hypothesis — bytes flipped, the file
truncated, byte ranges duplicated or dropped, whole records duplicated, dropped or swapped —
and fed to :func:`cubli_sysid.io.ingest.load_experiment` and
:func:`cubli_sysid.io.ingest.inspect_log`. Each case must finish within a few seconds, under
an address-space limit (so an absurd allocation fails instead of exhausting the machine), and
nothing but CubliError (or success, with CubliWarning) may come out. The number of cases
tried is counted and asserted (and printed with ``-s``).

The fast test tries 150 cases; ``python -m pytest -m slow tests/test_fuzz_mcap.py`` tries
3000 more.
"""

from __future__ import annotations

import contextlib
import struct
import time
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cubli_sysid.edge.simulation import SimSettings, simulate_edge
from cubli_sysid.errors import CubliError, CubliWarning
from cubli_sysid.excitation.design import design_multisine
from cubli_sysid.io.hdf5 import write_experiment
from cubli_sysid.io.ingest import load_experiment
from cubli_sysid.io.inspect import inspect_log
from cubli_sysid.io.json_mcap import write_signals_json_mcap
from cubli_sysid.io.mcap_ros2 import write_ros2_mcap

#: Seconds one case may take (the valid files take ~10 ms).
CASE_SECONDS = 5.0
#: Extra address space one case may map [bytes].
CASE_MEMORY = 1 << 30

#: The valid files that are mutated.
KINDS = ("chunks.mcap", "lz4.mcap", "plain.mcap", "json.mcap", "experiment.h5", "foreign.h5")
LAYOUT = {
    "r": ("/cubli/excitation", "effort[0]"),
    "u": ("/cubli/wheel", "effort[0]"),
    "omega_w": ("/cubli/wheel", "velocity[0]"),
    "omega_h": ("/cubli/imu", "angular_velocity.x"),
    "theta_h": ("/cubli/tilt", "vector.x"),
}


def _rewrite(src: Path, dst: Path, **opts) -> None:
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        summ = r.get_summary()
        w = Writer(fo, **opts)
        w.start(profile="ros2", library="fuzz")
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summ.schemas.values()}
        cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id])
               for c in summ.channels.values()}
        for _s, c, m in r.iter_messages(log_time_order=False):
            w.add_message(cid[c.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


def record_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every top-level record after the magic (plain framing walk)."""
    spans, pos = [], 8
    while pos + 9 <= len(data) - 8:
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            break
        spans.append((pos, end))
        pos = end
    return spans


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The tiny design and valid MCAP files of one simulated experiment of it."""
    from mcap.writer import CompressionType, IndexType

    d = tmp_path_factory.mktemp("fuzz")
    design = design_multisine(fs=50, f_min=5, f_max=10, df=5, realizations=2, periods=3,
                              seed=1)
    res = simulate_edge(design, settings=SimSettings(idle_before=0.2, idle_after=0.2), seed=3)
    write_ros2_mcap(d / "sim.mcap", res)
    _rewrite(d / "sim.mcap", d / "chunks.mcap", chunk_size=2048)
    _rewrite(d / "sim.mcap", d / "lz4.mcap", chunk_size=4096, compression=CompressionType.LZ4)
    _rewrite(d / "sim.mcap", d / "plain.mcap", use_chunking=False, index_types=IndexType.NONE,
             repeat_channels=False, repeat_schemas=False, use_statistics=False,
             use_summary_offsets=False)
    exp = res.experiment
    sig = {s: np.concatenate([rz[s] for rz in exp.realizations]) for s in LAYOUT}
    n = sig["r"].size
    stamps = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 20_000_000
    write_signals_json_mcap(d / "json.mcap", stamps, sig, LAYOUT)
    # HDF5 through the ingest paths too: an experiment file and a foreign file + channel map
    write_experiment(d / "experiment.h5", exp)
    with h5py.File(d / "foreign.h5", "w") as fh:
        for s, x in sig.items():
            fh.create_dataset(f"log/{s}", data=x, chunks=(64,), compression="gzip")
    chmap = d / "foreign.toml"
    chmap.write_text("".join(f'[signals.{s}]\ntopic = "/log/{s}"\n' for s in LAYOUT))
    files = {}
    for name in KINDS:
        p = d / name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CubliWarning)
            cm = chmap if name == "foreign.h5" else None
            load_experiment([p], design=design, channels=cm)  # the valid files are read
        files[name] = p.read_bytes()
    return {"dir": d, "design": design, "files": files, "channels": chmap,
            "spans": {k: record_spans(v) if k.endswith(".mcap") else [] for k, v in
                      files.items()}}


@contextlib.contextmanager
def bounded_memory(extra: int = CASE_MEMORY):
    """Limit the address space to its current size plus ``extra`` (Linux), then restore."""
    try:
        import resource

        vm = next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status")
                  if ln.startswith("VmSize:"))
        old = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, StopIteration, ValueError):
        yield
        return
    resource.setrlimit(resource.RLIMIT_AS, (vm + extra, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)


def mutate(data: bytes, spans: list[tuple[int, int]], ops: list[tuple]) -> bytes:
    b = bytearray(data)
    for op in ops:
        kind = op[0]
        n = len(b)
        if n == 0:
            break
        if kind == "flip":
            _, at, mask = op
            b[at % n] ^= mask
        elif kind == "truncate":
            b = b[: op[1] % (n + 1)]
        elif kind == "dup_bytes":
            _, a, ln, at = op
            a %= n
            piece = b[a:a + ln]
            at %= len(b) + 1
            b[at:at] = piece
        elif kind == "drop_bytes":
            _, a, ln = op
            a %= n
            del b[a:a + ln]
        elif kind in ("dup_record", "drop_record", "swap_records") and spans:
            s = spans[op[1] % len(spans)]
            if s[1] > len(b):
                continue
            rec = bytes(b[s[0]:s[1]])
            if kind == "dup_record":
                b[s[1]:s[1]] = rec
            elif kind == "drop_record":
                del b[s[0]:s[1]]
            else:
                t = spans[op[2] % len(spans)]
                if t[0] >= s[1] and t[1] <= len(b):
                    other = bytes(b[t[0]:t[1]])
                    b[t[0]:t[1]] = rec
                    b[s[0]:s[1]] = other
    return bytes(b)


_pos = st.integers(min_value=0, max_value=2**20)
OPS = st.one_of(
    st.tuples(st.just("flip"), _pos, st.integers(1, 255)),
    st.tuples(st.just("truncate"), _pos),
    st.tuples(st.just("dup_bytes"), _pos, st.integers(1, 4096), _pos),
    st.tuples(st.just("drop_bytes"), _pos, st.integers(1, 4096)),
    st.tuples(st.just("dup_record"), _pos),
    st.tuples(st.just("drop_record"), _pos),
    st.tuples(st.just("swap_records"), _pos, _pos),
)
CASE = st.tuples(st.sampled_from(KINDS),
                 st.lists(OPS, min_size=1, max_size=4))


def run_case(corpus, tmp: Path, case, outcome: dict) -> None:
    name, ops = case
    data = mutate(corpus["files"][name], corpus["spans"][name], ops)
    p = tmp / name
    p.write_bytes(data)
    for reader in ("load", "inspect"):
        t = time.perf_counter()
        try:
            with bounded_memory(), warnings.catch_warnings():
                warnings.simplefilter("ignore", CubliWarning)
                if reader == "load":
                    cm = corpus["channels"] if name == "foreign.h5" else None
                    exp = load_experiment([p], design=corpus["design"], channels=cm)
                    assert len(exp.realizations) == corpus["design"].realizations
                else:
                    info = inspect_log(p)
                    assert info["kind"] in ("mcap", "hdf5")
            outcome["ok"] += 1
        except CubliError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg.strip(), msg
            outcome["refused"] += 1
        dt = time.perf_counter() - t
        assert dt < CASE_SECONDS, (name, ops, reader, dt)
    outcome["cases"] += 1


def fuzz(corpus, tmp: Path, n: int) -> dict:
    outcome = {"cases": 0, "ok": 0, "refused": 0}

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(CASE)
    def prop(case):
        run_case(corpus, tmp, case, outcome)

    prop()
    print(f"\nlog fuzz: {outcome['cases']} mutated files, {outcome['ok']} reads succeeded, "
          f"{outcome['refused']} refused with CubliError")
    return outcome


#: Cases hypothesis once found failing (kept as regressions).
REGRESSIONS = [
    ("plain.mcap", [("drop_bytes", 13906, 1), ("drop_bytes", 13906, 1)]),  # log_time >= 2**63
    ("experiment.h5", [("flip", 64, 1)]),  # h5py raised KeyError probing the schema
]


@pytest.mark.parametrize("case", REGRESSIONS)
def test_fuzz_regressions(corpus, tmp_path, case):
    outcome = {"cases": 0, "ok": 0, "refused": 0}
    run_case(corpus, tmp_path, case, outcome)
    assert outcome["cases"] == 1


def test_fuzz_mcap_readers(corpus, tmp_path):
    outcome = fuzz(corpus, tmp_path, 150)
    assert outcome["cases"] >= 150
    assert outcome["refused"] > 0  # the mutations do break files


@pytest.mark.slow
def test_fuzz_mcap_readers_many(corpus, tmp_path):
    outcome = fuzz(corpus, tmp_path, 3000)
    assert outcome["cases"] >= 3000


# --------------------------------------------------------------------------- CRC-valid chunks
#
# Issue 15: arbitrary bytes behind a valid CRC. A chunk's decompressed records are mutated
# (or replaced by random bytes), compressed again (zstd, lz4 or none) with the right size and
# CRC, and spliced back into the file; the reader must refuse with a one-line CubliError or
# read values, never a traceback or a hang, under the limits of tests/hostile.py.

CHUNK_OPS = st.one_of(
    st.tuples(st.just("flip"), _pos, st.integers(1, 255)),
    st.tuples(st.just("truncate"), _pos),
    st.tuples(st.just("dup_bytes"), _pos, st.integers(1, 512), _pos),
    st.tuples(st.just("drop_bytes"), _pos, st.integers(1, 512)),
    st.tuples(st.just("u32"), _pos, st.sampled_from([0, 1, 2**31, 2**32 - 1, 2**16])),
    st.tuples(st.just("random"), st.integers(0, 4096), st.integers(0, 2**32 - 1)),
)
CHUNK_CASE = st.tuples(st.sampled_from(["chunks.mcap", "lz4.mcap", "json.mcap"]),
                       st.integers(0, 50),
                       st.sampled_from(["zstd", "lz4", ""]),
                       st.lists(CHUNK_OPS, min_size=1, max_size=3))


def _chunk_mutate(raw: bytes, ops: list[tuple]) -> bytes:
    b = bytearray(raw)
    for op in ops:
        if op[0] == "u32":  # a length or count field set to an extreme
            if len(b) >= 4:
                at = op[1] % (len(b) - 3)
                b[at:at + 4] = struct.pack("<I", op[2])
        elif op[0] == "random":
            b = bytearray(np.random.default_rng(op[2]).bytes(op[1]))
        else:
            b = bytearray(mutate(bytes(b), [], [op]))
    return bytes(b)


def crc_valid_file(data: bytes, which: int, compression: str, ops: list[tuple]) -> bytes:
    """``data`` with its chunk number ``which`` mutated inside, CRC and sizes set right."""
    import zlib

    import lz4.frame
    import zstandard

    from cubli_sysid.io.mcap_records import chunk_pieces, parse_chunk

    spans = [s for s in record_spans(data) if data[s[0]] == 0x06]
    a, e = spans[which % len(spans)]
    head = parse_chunk(memoryview(data), a, e - a - 9)
    raw = b"".join(chunk_pieces(head, memoryview(data)[head.data_start:head.data_start
                                                       + head.data_length]))
    new = _chunk_mutate(raw, ops)
    comp = {"zstd": lambda x: zstandard.ZstdCompressor().compress(x),
            "lz4": lambda x: lz4.frame.compress(x), "": lambda x: x}[compression](new)
    st0, en0 = struct.unpack_from("<QQ", data, a + 9)
    body = (struct.pack("<QQQI", st0, en0, len(new), zlib.crc32(new))
            + struct.pack("<I", len(compression)) + compression.encode()
            + struct.pack("<Q", len(comp)) + comp)
    return data[:a] + struct.pack("<BQ", 0x06, len(body)) + body + data[e:]


def chunk_job(path: str, design: str) -> None:
    """One CRC-valid fuzz case (a tests/hostile.py job): load, then inspect."""
    from cubli_sysid.io.hdf5 import read_design

    d = read_design(design)
    try:
        exp = load_experiment([path], design=d)
        assert len(exp.realizations) == d.realizations
    finally:
        info = inspect_log(path)
        assert info["kind"] == "mcap"


def fuzz_crc_valid_chunks(corpus, tmp: Path, n: int) -> dict:
    from hostile import run_batch

    from cubli_sysid.io.hdf5 import write_design

    design = tmp / "design.h5"
    write_design(design, corpus["design"], force=True)
    cases: list = []

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(CHUNK_CASE)
    def collect(case):
        cases.append(case)

    collect()
    jobs = []
    for i, (name, which, comp, ops) in enumerate(cases):
        p = tmp / f"crc{i}.mcap"
        p.write_bytes(crc_valid_file(corpus["files"][name], which, comp, ops))
        jobs.append({"call": "test_fuzz_mcap:chunk_job", "args": [str(p), str(design)]})
    res = run_batch(jobs, cwd=str(Path(__file__).parent), job_timeout=20)
    outcome = {"cases": len(res), "ok": 0, "refused": 0}
    for case, r in zip(cases, res, strict=True):
        assert r["status"] in ("ok", "refused"), (case, r)
        if r["status"] == "refused":
            assert r["message"] and "\n" not in r["message"].strip(), (case, r)
        assert r["seconds"] < 10, (case, r)
        outcome[r["status"]] += 1
    print(f"\nCRC-valid chunk fuzz: {outcome}")
    return outcome


def test_fuzz_crc_valid_chunk_payloads(corpus, tmp_path):
    outcome = fuzz_crc_valid_chunks(corpus, tmp_path, 80)
    assert outcome["cases"] >= 80 and outcome["refused"] > 0


@pytest.mark.slow
def test_fuzz_crc_valid_chunk_payloads_many(corpus, tmp_path):
    outcome = fuzz_crc_valid_chunks(corpus, tmp_path, 1500)
    assert outcome["cases"] >= 1500
