"""Benchmark: ROS 2 MCAP ingest (vectorised decoder) vs the stock ``mcap_ros2`` decoder.

Run by hand: ``python benchmarks/bench_mcap.py [--samples 250000] [--keep DIR]``; prints
one JSON object.

The log (made here, deterministically, in a temporary directory removed at the end) has
the simulator's layout (``cubli_sysid.io.mcap_ros2``): /cubli/imu (Imu), /cubli/wheel
(JointState), /cubli/tilt (Vector3Stamped), /cubli/excitation (JointState) at 1 kHz,
``--samples`` instants (default 250 000: one million messages), zstd chunks as the
``mcap`` writer makes them. One message per topic is serialised by mcap_ros2's own
encoder and stamps/values are patched in with numpy (the pure-Python encoder would take
~35 s for a million). The excitation is a design of R = 4 realizations (2 transient + 28
periods of N = 2000 samples) with idle stretches between; u and the outputs are cheap
linear filterings of r.

- ``project_read_signals``: :func:`cubli_sysid.io.mcap_read.read_signals` (fast path).
- ``project_estimate``: :func:`cubli_sysid.workflows.estimate.estimate_logs` on the MCAP end to end.
- ``stock_read_signals``: the same function with the fast path switched off (the stock
  mcap_ros2 decoder inside the project's robust scan).
- ``baseline_mcap_ros2``: the bare stock decoder: ``make_reader(...,
  DecoderFactory()).iter_decoded_messages()`` picking the five fields.

Each in a fresh process (best of ``--repeat`` for the fast ones, one run for the slow
stock ones). Target: read_signals >= 10 x faster than the stock decoder.

``whole_processes`` (issue 16): ``cubli-sysid estimate LOG --design D -o FRF`` against a
process that decodes every message with the stock ``mcap_ros2`` decoder
(:data:`STOCK_PROCESS`) and the floor process (:data:`FLOOR_PROCESS`: Python, numpy and
zstandard started, the file mapped, every chunk decompressed and its CRC checked), run in
turn ``--processes`` times (medians of wall and CPU time, peak memory), all with their
modules' bytecode compiled in a warm-up run (:func:`compiled_env`); goal >= 40 x.
``estimate_memory``: the estimate's peak of Python allocations (tracemalloc; the
memory-mapped log is not counted) against the decoded signals (five signals of value and
stamp); goal <= 2 x. ``--keep DIR`` keeps (and reuses) the log.

``--layouts`` instead writes the same log in every layout of :data:`LAYOUTS` (lz4 and
uncompressed chunks, unchunked, without indexes or statistics, without summary, 1 KiB and
256 B chunks (zstd, lz4, uncompressed), two channels per topic, rosbag2 message- and
file-mode zstd, JSON) and reads each with ``read_signals``: wall and CPU time (medians of
``--repeat`` rounds, the layouts run in turn in each round), the reader path, and the
ratio to the chunked (zstd, 1 MiB) read, whose values each must equal (goal: ratio <= 2).
``--only A,B`` picks layouts.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine, run_job  # noqa: E402

FS, N, P, PT, R = 1000.0, 2000, 28, 2, 4
TOPICS = ("/cubli/imu", "/cubli/wheel", "/cubli/tilt", "/cubli/excitation")


def make_design():
    from cubli_sysid.excitation.multisine import Design

    rng = np.random.default_rng(7)
    lines = np.arange(1, 101)
    return Design(fs=FS, samples_per_period=N, periods=P, transient_periods=PT, lines=lines,
                  amplitudes=np.full(lines.size, np.sqrt(2 * 0.3**2 / lines.size)),
                  phases=rng.uniform(0, 2 * np.pi, (R, lines.size)), seed=7)


def _template(name: str, msg: dict, sentinels: dict) -> tuple[bytes, dict]:
    """CDR bytes of ``msg`` and the byte offset of each sentinel value in them."""
    from mcap_ros2._dynamic import serialize_dynamic

    from cubli_sysid.io.mcap_ros2 import MSGDEFS

    data = serialize_dynamic(name, MSGDEFS[name])[name](msg)
    where = {}
    for key, (val, fmt) in sentinels.items():
        b = np.array([val], dtype=fmt).tobytes()
        k = data.find(b)
        assert k >= 0 and data.find(b, k + 1) < 0, key
        where[key] = (k, fmt)
    return data, where


def make_log(path: Path, n: int, seed: int = 0) -> dict:
    from mcap.writer import Writer
    from scipy.signal import lfilter

    from cubli_sysid.io.hdf5 import write_design
    from cubli_sysid.io.mcap_ros2 import MSGDEFS, TOPIC_TYPES

    rng = np.random.default_rng(seed)
    design = make_design()
    L = design.samples_per_realization
    idle = (n - R * L) // (R + 1)
    if idle < 10:
        raise SystemExit(f"--samples must be at least {R * L + 50}")
    r = np.zeros(n)
    for i in range(R):
        a = idle + i * (L + idle)
        r[a:a + L] = design.r_full(i)
    u = lfilter([0.05 * 0.9], [1.0, -0.95], r) + 0.01 * rng.standard_normal(n)
    th = lfilter([1e-3, 1e-3], [1.0, -1.98, 0.9802], u) + 1e-4 * rng.standard_normal(n)
    wh = lfilter([0.05, -0.05], [1.0, -1.98, 0.9802], u) + 1e-3 * rng.standard_normal(n)
    ww = lfilter([0.2], [1.0, -0.995], u) + 1e-3 * rng.standard_normal(n)
    stamp = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 1_000_000
    S1, S2, V1, V2 = 0x7A1B2C3D, 0x6E5F4A3B, 1.234567e-300, 7.654321e-299
    hdr = {"stamp": {"sec": S1, "nanosec": S2}, "frame_id": "cubli_housing"}
    z3 = {"x": 0.0, "y": 0.0, "z": 0.0}
    tmpl = {
        "/cubli/imu": _template("sensor_msgs/msg/Imu", {
            "header": hdr, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": {"x": V1, "y": 0.0, "z": 0.0},
            "angular_velocity_covariance": [1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6],
            "linear_acceleration": z3, "linear_acceleration_covariance": [-1.0] + [0.0] * 8},
            {"sec": (S1, "<i4"), "ns": (S2, "<u4"), "v1": (V1, "<f8")}),
        "/cubli/wheel": _template("sensor_msgs/msg/JointState", {
            "header": hdr, "name": ["wheel"], "position": [], "velocity": [V1],
            "effort": [V2]},
            {"sec": (S1, "<i4"), "ns": (S2, "<u4"), "v1": (V1, "<f8"), "v2": (V2, "<f8")}),
        "/cubli/tilt": _template("geometry_msgs/msg/Vector3Stamped", {
            "header": hdr, "vector": {"x": V1, "y": 0.0, "z": 0.0}},
            {"sec": (S1, "<i4"), "ns": (S2, "<u4"), "v1": (V1, "<f8")}),
        "/cubli/excitation": _template("sensor_msgs/msg/JointState", {
            "header": hdr, "name": ["excitation"], "position": [], "velocity": [],
            "effort": [V1]},
            {"sec": (S1, "<i4"), "ns": (S2, "<u4"), "v1": (V1, "<f8")}),
    }
    values = {"/cubli/imu": {"v1": wh}, "/cubli/wheel": {"v1": ww, "v2": u},
              "/cubli/tilt": {"v1": th}, "/cubli/excitation": {"v1": r}}
    payload = {}
    for topic, (data, where) in tmpl.items():
        arr = np.tile(np.frombuffer(data, np.uint8), (n, 1))
        cols = {"sec": stamp // 10**9, "ns": stamp % 10**9, **values[topic]}
        for key, (off, fmt) in where.items():
            b = np.asarray(cols[key]).astype(fmt).view(np.uint8).reshape(n, -1)
            arr[:, off:off + b.shape[1]] = b
        payload[topic] = arr
    log_time = (stamp + 200_000).tolist()
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="cubli-sysid benchmark")
        sid = {name: w.register_schema(name, "ros2msg", text.encode())
               for name, text in MSGDEFS.items()}
        cid = {t: w.register_channel(t, "cdr", sid[TOPIC_TYPES[t][0]]) for t in TOPICS}
        rows = {t: [bytes(row) for row in payload[t]] for t in TOPICS}
        for k in range(n):
            lt = log_time[k]
            for t in TOPICS:
                w.add_message(cid[t], log_time=lt, data=rows[t][k], publish_time=lt,
                              sequence=k)
        w.finish()
    write_design(path.with_suffix(".design.h5"), design, force=True)
    return {"messages": 4 * n, "samples_per_topic": n, "file_mib":
            round(path.stat().st_size / 2**20, 1), "realizations": R,
            "samples_per_realization": L}


# --------------------------------------------------------------------------- layouts

#: Layouts of the same log (``--layouts``): mcap Writer options, or a rosbag2 compression.
LAYOUTS = {
    "chunked_zstd_1MiB": {},
    "chunked_lz4": {"compression": "lz4"},
    "chunked_none": {"compression": "none"},
    "unchunked": {"use_chunking": False},
    "no_index_no_statistics": {"index_types": "none", "use_statistics": False,
                               "use_summary_offsets": False},
    "unchunked_no_summary": {"use_chunking": False, "cut_summary": True},
    "chunks_1KiB": {"chunk_size": 1024},
    "chunks_256B": {"chunk_size": 256},
    "chunks_1KiB_lz4": {"chunk_size": 1024, "compression": "lz4"},
    "chunks_256B_lz4": {"chunk_size": 256, "compression": "lz4"},
    "chunks_1KiB_none": {"chunk_size": 1024, "compression": "none"},
    "chunks_256B_none": {"chunk_size": 256, "compression": "none"},
    "two_channels_per_topic": {"two_channels": True},
    "rosbag2_message_mode_zstd": {"message_mode": True},
    "rosbag2_file_mode_zstd": {"file_mode": True},
    "json": {"json": True},
    "json_numba_loaded": {"json": True},  # numba and the compiled walk loaded before timing
}

#: Set-up run before the timed read of a layout (outside its time).
LAYOUT_SETUP = {"json_numba_loaded": (
    "import numpy as np\nfrom cubli_sysid.io.mcap_json import decode_json\n"
    "_b = np.frombuffer(bytearray(b'{\"a\":1.5}'), np.uint8)\n"
    "decode_json(_b, np.array([0]), np.array([9]), np.array([0], np.uint64),"
    " lambda d: [((\"a\",), None)])\n")}


def write_layout(src: Path, dst: Path, opts: dict) -> Path:
    """``src`` rewritten with the layout ``opts`` (see :data:`LAYOUTS`); returns the log path
    to read (a file, or a rosbag2 directory)."""
    import zstandard
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    o = dict(opts)
    if o.pop("json", False):
        return _json_layout(src, dst)
    two, mm, fm, cut = (o.pop(k, False) for k in ("two_channels", "message_mode",
                                                  "file_mode", "cut_summary"))
    if "compression" in o:
        o["compression"] = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            o["compression"]]
    if o.get("index_types") == "none":
        o["index_types"] = IndexType.NONE
    cctx = zstandard.ZstdCompressor()
    out = dst.with_suffix("") / "bag_0.mcap" if mm or fm else dst
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fi, open(out, "wb") as fo:
        r = make_reader(fi)
        summ = r.get_summary()
        w = Writer(fo, **o)
        w.start(profile="ros2", library="bench")
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summ.schemas.values()}
        cid = {c.id: [w.register_channel(c.topic, c.message_encoding, sid[c.schema_id])
                      for _ in range(2 if two else 1)] for c in summ.channels.values()}
        for k, (_s, c, m) in enumerate(r.iter_messages(log_time_order=False)):
            data = cctx.compress(m.data) if mm else m.data
            w.add_message(cid[c.id][k % len(cid[c.id])], m.log_time, data, m.publish_time,
                          m.sequence)
        w.finish()
    if cut:  # a recording that stopped before its summary: no DataEnd, no footer
        data = out.read_bytes()
        end = data.rfind(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00")
        out.write_bytes(data[:end if end > 0 else len(data)])
    if mm or fm:
        bag = out.parent
        name = "bag_0.mcap"
        if fm:
            (bag / "bag_0.mcap.zstd").write_bytes(cctx.compress(out.read_bytes()))
            out.unlink()
            name += ".zstd"
        (bag / "metadata.yaml").write_text(
            "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n"
            f"  compression_format: zstd\n  compression_mode: {'message' if mm else 'file'}"
            f"\n  relative_file_paths:\n    - {name}\n")
        return bag
    return out


def _json_layout(src: Path, dst: Path) -> Path:
    """The same signals as JSON messages (one per topic and instant, header stamps)."""
    from cubli_sysid.io.channels import default_channel_map
    from cubli_sysid.io.json_mcap import write_signals_json_mcap
    from cubli_sysid.io.mcap_read import read_signals

    sig = read_signals([src], default_channel_map())
    layout = {s: (v.topic, v.field) for s, v in sig.items()}
    write_signals_json_mcap(dst, sig["r"].t_ns, {s: v.values for s, v in sig.items()},
                            layout, force=True, log_delay_ns=200_000)
    return dst


def bench_layouts(log: Path, tmp: Path, repeat: int, only: str = "") -> dict:
    """Each layout of :data:`LAYOUTS` read by ``read_signals``: wall and CPU time, reader
    path and the ratio to the chunked (zstd, 1 MiB) fast path; values compared with the
    chunked read (sha256 of values and stamps). The layouts run in turn, ``repeat`` rounds
    (each a fresh process), so all see the same machine load; medians."""
    import statistics

    imports = ("import cubli_sysid.io.mcap_read as mr\nimport cubli_sysid.io.ingest\n"
               "from cubli_sysid.io.channels import default_channel_map\n"
               "import mcap.reader, zstandard\n")
    names = ["chunked_zstd_1MiB", *[n for n in only.split(",") if n and n in LAYOUTS
                                     and n != "chunked_zstd_1MiB"]] if only else LAYOUTS
    paths = {name: write_layout(log, tmp / f"{name}.mcap", LAYOUTS[name]) for name in names}
    runs: dict[str, list[dict]] = {name: [] for name in names}
    for _ in range(repeat):
        for name, path in paths.items():
            runs[name].append(run_job(imports + LAYOUT_SETUP.get(name, ""), f"""
                import hashlib, warnings
                reps = []
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    sig = mr.read_signals([{str(path)!r}], default_channel_map(), reports=reps)
                RESULT = {{"reader": sorted({{r.reader for r in reps}}),
                           "chunks_read": sum(r.chunks_read for r in reps),
                           "hash": {{s: hashlib.sha256(v.values.tobytes() + v.t_ns.tobytes())
                                    .hexdigest()[:16] for s, v in sig.items()}}}}
                """, repeat=1))
    out = {}
    for name, rs in runs.items():
        out[name] = {"wall_s": round(statistics.median(r["wall_s"] for r in rs), 4),
                     "cpu_s": round(statistics.median(r["cpu_s"] for r in rs), 4),
                     "job_peak_mib": max(r["job_peak_mib"] for r in rs), "runs": len(rs),
                     **rs[0]["result"],
                     "same_values_every_run": all(r["result"] == rs[0]["result"] for r in rs)}
    base = dict(out["chunked_zstd_1MiB"])
    for r in out.values():
        r["ratio_to_chunked_fast"] = round(r["wall_s"] / base["wall_s"], 2)
        r["cpu_ratio_to_chunked_fast"] = round(r["cpu_s"] / base["cpu_s"], 2)
        r["values_equal_chunked"] = r.pop("hash") == base["hash"]
    return out


#: The stock-decoder process: every message decoded by mcap_ros2's DecoderFactory through
#: ``iter_decoded_messages``, the five fields picked (what a user would write).
#: Every message decoded by the stock decoders, the five fields picked (``path`` given);
#: ``counts`` holds the messages per topic.
STOCK_DECODE = """
from mcap_ros2.decoder import DecoderFactory
vals = {t: [] for t in TOPICS}
with open(path, "rb") as fh:
    rd = mcap.reader.make_reader(fh, decoder_factories=[DecoderFactory()])
    for _s, ch, msg, dec in rd.iter_decoded_messages(log_time_order=False):
        st = dec.header.stamp
        t = st.sec * 1_000_000_000 + st.nanosec
        if ch.topic == "/cubli/imu":
            vals[ch.topic].append((t, dec.angular_velocity.x))
        elif ch.topic == "/cubli/wheel":
            vals[ch.topic].append((t, dec.velocity[0], dec.effort[0]))
        elif ch.topic == "/cubli/tilt":
            vals[ch.topic].append((t, dec.vector.x))
        else:
            vals[ch.topic].append((t, dec.effort[0]))
counts = {t: len(v) for t, v in vals.items()}
""".replace("TOPICS", repr(TOPICS))
STOCK_PROCESS = "import sys\nimport mcap.reader\npath = sys.argv[1]\n" + STOCK_DECODE \
    + "print(counts)\n"

#: The floor of any reader of the log (issue 16): a process that starts Python, imports
#: numpy and zstandard, maps the file and decompresses every chunk (top-level records
#: walked by ``struct``), each chunk's CRC checked. It decodes nothing.
FLOOR_PROCESS = """
import mmap, struct, sys, zlib
import numpy  # noqa: F401
import zstandard
with open(sys.argv[1], "rb") as fh:
    m = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
mv, d = memoryview(m), zstandard.ZstdDecompressor()
pos, end, total = 8, len(m) - 8, 0
while pos < end:
    op, n = struct.unpack_from("<BQ", m, pos)
    if op == 0x06:  # chunk: times, uncompressed size and CRC, compression, records
        p = pos + 9
        usize, ucrc, clen = struct.unpack_from("<QII", m, p + 16)
        comp = bytes(m[p + 32:p + 32 + clen])
        (rlen,) = struct.unpack_from("<Q", m, p + 32 + clen)
        data = mv[p + 40 + clen:p + 40 + clen + rlen]
        out = d.decompress(data, max_output_size=usize) if comp == b"zstd" else data
        if len(out) != usize or (ucrc and zlib.crc32(out) != ucrc):
            raise SystemExit("chunk check failed")
        total += len(out)
    pos += 9 + n
print(total)
"""


def compiled_env(tmp: Path) -> dict:
    """The benchmarks' environment with a bytecode cache in ``tmp`` (``PYTHONPYCACHEPREFIX``;
    ``PYTHONDONTWRITEBYTECODE`` dropped): modules are compiled once, in a warm-up run, as
    an installed package's are at installation, not in every measured process."""
    from _measure import ENV

    env = {k: v for k, v in ENV.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(tmp / "pycache")
    return env


def whole_processes(log: Path, design: Path, out: Path, repeat: int, info: dict) -> dict:
    """``cubli-sysid estimate`` of the log against the stock-decoder process, whole
    processes in turn (:func:`_measure.run_processes`), medians; and the in-process peak
    of the estimate's Python allocations (tracemalloc) against the decoded signals.

    Both run with their modules compiled beforehand (:func:`compiled_env`: one warm-up
    estimate, and an import of the stock decoder's modules)."""
    import subprocess

    from _measure import run_processes

    exe = Path(sys.executable).parent / "cubli-sysid"
    exe = str(exe) if exe.exists() else (shutil.which("cubli-sysid") or "cubli-sysid")
    env = compiled_env(out.parent)
    project = [exe, "estimate", str(log), "--design", str(design), "-o", str(out), "--force"]
    for cmd in (project, [sys.executable, "-c", "import mcap.reader, mcap_ros2.decoder"]):
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    res = run_processes({
        "project_estimate": project,
        "stock_decoder": [sys.executable, "-c", STOCK_PROCESS, str(log)],
        "floor": [sys.executable, "-c", FLOOR_PROCESS, str(log)],
    }, repeat=repeat, env=env)
    for name, key in (("project_estimate", "estimate"), ("floor", "floor")):
        res[f"speedup_{key}_over_stock"] = round(
            res["stock_decoder"]["wall_s"] / res[name]["wall_s"], 1)
        res[f"cpu_speedup_{key}_over_stock"] = round(
            res["stock_decoder"]["cpu_s"] / res[name]["cpu_s"], 1)
    res["estimate_over_floor"] = round(
        res["project_estimate"]["wall_s"] / res["floor"]["wall_s"], 2)
    res["cpu_estimate_over_floor"] = round(
        res["project_estimate"]["cpu_s"] / res["floor"]["cpu_s"], 2)
    mem = run_job("import tracemalloc, warnings\n"
                  "from cubli_sysid.workflows.estimate import estimate_logs", f"""
        tracemalloc.start()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            estimate_logs([{str(log)!r}], design={str(design)!r})
        RESULT = {{"tracemalloc_peak_mib": tracemalloc.get_traced_memory()[1] / 2**20}}
        """, repeat=1)
    decoded = 5 * info["samples_per_topic"] * 16 / 2**20  # five signals, value + stamp
    res["estimate_memory"] = {
        "decoded_signals_mib": round(decoded, 1),
        "python_allocations_peak_mib": round(mem["result"]["tracemalloc_peak_mib"], 1),
        "ratio_to_decoded": round(mem["result"]["tracemalloc_peak_mib"] / decoded, 2),
        "job_peak_rss_mib": mem["job_peak_mib"],
        "note": "job_peak_rss counts the memory-mapped log's pages too"}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=250_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keep", type=Path, default=None, help="directory to keep the log in")
    ap.add_argument("--skip-bare", action="store_true", help="skip the bare decoder run")
    ap.add_argument("--processes", type=int, default=5,
                    help="rounds of the whole-process runs (medians; 0: skip them)")
    ap.add_argument("--layouts", action="store_true",
                    help="read the log in every layout of LAYOUTS instead (ratio to the "
                         "chunked fast path; goal <= 2)")
    ap.add_argument("--only", default="", help="with --layouts: these layouts (comma-separated)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cubli-bench-")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    if args.layouts:
        try:
            log = tmp / "large.mcap"
            info = make_log(log, args.samples)
            print(json.dumps({"benchmark": "MCAP layouts", "machine": machine(), "log": info,
                              "layouts": bench_layouts(log, tmp, args.repeat, args.only),
                              "target_ratio": 2}, indent=2))
        finally:
            if args.keep is None:
                shutil.rmtree(tmp, ignore_errors=True)
        return
    try:
        log = tmp / "large.mcap"
        w = time.perf_counter()
        if args.keep is not None and log.exists() and log.with_suffix(".design.h5").exists():
            info = {"messages": 4 * args.samples, "samples_per_topic": args.samples,
                    "file_mib": round(log.stat().st_size / 2**20, 1), "reused": True}
        else:
            info = make_log(log, args.samples)
        info["write_s"] = round(time.perf_counter() - w, 2)
        design = log.with_suffix(".design.h5")
        imports = ("import cubli_sysid.io.mcap_read as mr\nimport cubli_sysid.io.mcap_fast\n"
                   "import cubli_sysid.io.ingest\nimport cubli_sysid.io.hdf5\n"
                   "from cubli_sysid.io.channels import default_channel_map\n"
                   "import mcap.reader, mcap_ros2.decoder, zstandard\n")
        fast = run_job(imports, f"""
            sig = mr.read_signals([{str(log)!r}], default_channel_map())
            import hashlib
            RESULT = {{s: [int(v.values.size), hashlib.sha256(v.values.tobytes()
                       + v.t_ns.tobytes()).hexdigest()[:16]] for s, v in sig.items()}}
            """, repeat=args.repeat)
        est = run_job(imports + "from cubli_sysid.workflows.estimate import estimate_logs\n", f"""
            frf = estimate_logs([{str(log)!r}], design={str(design)!r})
            RESULT = {{"R": frf.realizations, "P": frf.periods, "lines": int(frf.lines.size)}}
            """, repeat=args.repeat)
        stock = run_job(imports, f"""
            from cubli_sysid.io.mcap_signals import read_mcap_signals
            sig = read_mcap_signals([{str(log)!r}], default_channel_map(),
                                    mode="stock").signals
            import hashlib
            RESULT = {{s: [int(v.values.size), hashlib.sha256(v.values.tobytes()
                       + v.t_ns.tobytes()).hexdigest()[:16]] for s, v in sig.items()}}
            """, repeat=1)
        out = {"benchmark": "ROS 2 MCAP ingest", "machine": machine(), "log": info,
               "project_read_signals": fast, "project_estimate": est,
               "stock_read_signals": stock,
               "bit_identical_to_stock": fast["result"] == stock["result"],
               "speedup_read_signals": round(stock["wall_s"] / fast["wall_s"], 1),
               "messages_per_s_fast": round(info["messages"] / fast["wall_s"]),
               "messages_per_s_stock": round(info["messages"] / stock["wall_s"])}
        if not args.skip_bare:
            bare = run_job(imports, f"path = {str(log)!r}\n" + STOCK_DECODE
                           + "RESULT = counts\n", repeat=1)
            out["baseline_bare_mcap_ros2"] = bare
            out["speedup_vs_bare_decoder"] = round(bare["wall_s"] / fast["wall_s"], 1)
        out["target_speedup"] = 10
        if args.processes:
            out["whole_processes"] = whole_processes(log, design, tmp / "frf-cli.h5",
                                                     args.processes, info)
            out["whole_process_goal_speedup"] = 40
        print(json.dumps(out, indent=2))
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
