"""Recording formats (issue 25): every encoding x compression is written and read back, by
``softforce.recording.read`` and by the independent ``mcap`` reader (protobuf decoded with the
``protobuf`` package and the file's own FileDescriptorSet, not softforce code); log time is
wall-clock Unix time from the loop's start plus ``t_s``; a file made before these formats still
loads, replays and plots; a format that does not exist is refused naming its option; protobuf's
fixed-point values are within their stated resolution of the JSON recording of the same run, and
protobuf in zstd chunks meets issue 25's 60 MB an hour on the bench's SEE run."""

from __future__ import annotations

import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_recording import FIXED_POINT, as_recorded, assert_same_records

import softforce as sf
from softforce import recording
from softforce.cli import main
from softforce.telemetry_proto import Decoder

FORMATS = [(e, c) for e in recording.ENCODINGS for c in recording.COMPRESSIONS]
OLD = Path(__file__).parent / "data" / "recording-json-v0.mcap"
# made by main's code of 2026-12-24 (protobuf with float32 vectors, zstd; before fixed point)
OLD_F32 = Path(__file__).parent / "data" / "recording-protobuf-f32.mcap"
OLD_NS = Path(__file__).parent / "data" / "recording-protobuf-ns.mcap"
BENCH = Path(__file__).parent.parent / "benches" / "recording.py"
PERIOD_NS = 4_000_000  # 250 Hz


def record_run(path: Path, cfg, encoding: str, compression: str) -> np.ndarray:
    """The SFA on the virtual clock: 0.5 s unrecorded, then 2 s recorded (volume, then force
    against a clamp); its telemetry from the recording's start."""
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.set_volume([2.0])
        ctl.run_for(0.5)
        ctl.telemetry()
        with ctl.record(path, encoding=encoding, compression=compression):
            ctl.run_for(1.0)
            ctl.sim.clamp()
            ctl.set_force([1.0])
            ctl.run_for(1.0)
        return ctl.telemetry()


def protobuf_class(schema):
    """The message class the file's schema describes, built by the protobuf package alone."""
    pytest.importorskip("google.protobuf")  # in the [test] extra
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def fixed_point_values(counts: list[int], per_unit: float, length: int) -> list[float]:
    """A fixed-point field as the .proto's comment says to read it: left out = not measured
    (NaN), the counts -2**31, 2**31-1, -(2**31-1) = NaN, +inf, -inf, else count / per_unit."""
    special = {-(2**31): math.nan, 2**31 - 1: math.inf, -(2**31 - 1): -math.inf}
    if not counts:
        return [math.nan] * length
    return [special.get(c, c / per_unit) for c in counts]


def independent_read(path: Path) -> tuple[set[str], list[tuple[int, int, dict]]]:
    """The chunks' compressions and every /telemetry message as (log_time, publish_time,
    {record field: value}), through the mcap package's indexed reader; a protobuf message by
    the protobuf package, each field found by its number in the file's layout and a fixed-point
    one divided by its counts per unit from the file's metadata."""
    from mcap.reader import make_reader

    rows = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        compressions = {c.compression for c in reader.get_summary().chunk_indexes}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        layout = json.loads(meta["softforce.recording"]["fields"])
        fixed = json.loads(meta["softforce.recording"].get("protobuf_fixed_point", "{}"))
        cls = None
        for schema, channel, message in reader.iter_messages(topics=["/telemetry"]):
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf" and schema.name == "softforce.Telemetry"
                cls = cls or protobuf_class(schema)
                decoded = cls.FromString(message.data)
                body = {}
                for field in decoded.DESCRIPTOR.fields:
                    name, _offset, length, kind = layout[field.number - 1]
                    value = getattr(decoded, field.name)
                    if name in fixed and kind == "int":  # a scaled integer: ns carried in us
                        value = round(value / fixed[name])
                    elif name in fixed:
                        value = fixed_point_values(list(value), fixed[name], length)
                    body[name] = value
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                body = json.loads(message.data)
            # MCAP's "not assigned": the tick in every message is the counter
            assert message.sequence == 0, message.sequence
            rows.append((message.log_time, message.publish_time, body))
    return compressions, rows


@pytest.mark.parametrize(("encoding", "compression"), FORMATS)
def test_every_format_reads_back_with_softforce_and_with_the_mcap_reader(
    tmp_path, sfa_cfg, encoding, compression
):
    path = tmp_path / f"{encoding}-{compression}.mcap"
    tel = record_run(path, sfa_cfg, encoding, compression)
    assert len(tel) == 500
    read, meta = recording.read(path)
    assert_same_records(read, tel, encoding)
    assert (meta["encoding"], meta["compression"]) == (encoding, compression)
    assert [m["name"] for m in meta["modes"]] == ["volume", "force"]

    compressions, rows = independent_read(path)
    assert compressions == {"" if compression == "none" else compression}
    assert len(rows) == len(tel)
    expected = as_recorded(tel, encoding)
    for name in tel.dtype.names:
        # JSON has no NaN (null); protobuf has it
        column = [np.nan if r[2][name] is None else r[2][name] for r in rows]
        values = np.array([np.asarray(v, dtype=float) for v in column], dtype=float)
        np.testing.assert_array_equal(
            values.reshape(expected[name].shape), expected[name], err_msg=name
        )


def test_log_time_is_wall_clock_from_the_loops_start_plus_t_s(tmp_path, sfa_cfg):
    """Log time was t_s (Foxglove put the file near 1970). Now: the wall-clock time the loop
    started at, plus t_s, for every channel; t_s is kept in the record."""
    path = tmp_path / "wall.mcap"
    before_ns = time.time_ns()
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.run_for(0.5)  # the origin is the loop's start, not the recording's
        with ctl.record(path):
            recording_from_ns = time.time_ns()
            ctl.set_volume([2.0])
            ctl.run_for(1.0)
        tel = ctl.telemetry()[125:]
    _, meta = recording.read(path)
    origin_ns = int(meta["softforce.recording"]["origin_unix_ns"])
    # t_s = 0 is the first slot's deadline: one period after the loop read the clock
    assert before_ns + PERIOD_NS <= origin_ns <= recording_from_ns + PERIOD_NS
    _, rows = independent_read(path)
    log_ns = np.array([r[0] for r in rows])
    assert [r[1] for r in rows] == log_ns.tolist()  # publish time = log time
    np.testing.assert_array_equal(log_ns, origin_ns + np.round(tel["t_s"] * 1e9).astype(np.int64))
    assert log_ns[0] == origin_ns + 125 * PERIOD_NS
    np.testing.assert_array_equal(np.diff(log_ns), PERIOD_NS)
    np.testing.assert_array_equal([r[2]["t_s"] for r in rows], tel["t_s"])
    # the events on the same clock
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(topics=["/mode", "/command"]):
            t_s = json.loads(message.data)["t_s"]
            assert message.log_time == origin_ns + round(t_s * 1e9), channel.topic


def bench_module():
    """benches/recording.py as a module: the size test runs the bench's own run and table."""
    spec = importlib.util.spec_from_file_location("bench_recording", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # 6 x 130 s of the SEE recorded: about 2.5 s of CPU
def test_protobuf_with_zstd_meets_60_mb_an_hour_on_the_benchs_see_run(tmp_path):
    """Issue 25's target: at most 60 MB an hour at 250 Hz on the SEE. The bench's size run
    (`benches/recording.py --sizes-only`: 10 s settling, then force control at 5 N against a
    clamp, 120 s recorded in each format, the whole file over the records). With float32
    vectors protobuf in zstd took 116 B a record, 105 MB an hour; fixed point: 65 B, 58.6;
    with zstd level 14 and 4 s chunks 58 B, 52.2 (the real-time clock's figure, 56.9 MB an
    hour, is the bench's: docs/recording.md)."""
    bench = bench_module()
    rows = bench.record_sizes(tmp_path, 120.0, "virtual")
    per_hour = {(e, c): size / n * 250 * 3600 / 1e6 for e, c, n, size in rows}
    assert all(n == 30_000 for _e, _c, n, _size in rows)
    smallest = per_hour["protobuf", "zstd"]
    assert smallest <= bench.TARGET_MB_PER_HOUR == 60.0, per_hour
    assert smallest == min(per_hour.values())
    assert per_hour["json", "none"] / smallest > 12, per_hour  # the old format: 815 MB/hour


def test_protobuf_is_within_each_fields_resolution_of_the_json_recording_of_the_same_run(
    tmp_path, see_cfg
):
    """The same SEE run (seed 1, virtual clock) recorded twice, JSON (every bit) and protobuf:
    every fixed-point field within half its stated resolution (the file's own
    protobuf_fixed_point, which is sfa_core's table), NaN where JSON has NaN, t_s and the
    integers exact."""

    def run(encoding: str) -> tuple[np.ndarray, dict]:
        path = tmp_path / f"{encoding}.mcap"
        with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
            with ctl.record(path, encoding=encoding):
                ctl.set_volume([3.0, 3.0, 3.0])
                ctl.run_for(2.0)
                ctl.sim.clamp()
                ctl.set_force([0.0, 0.0, 5.0])
                ctl.run_for(3.0)
        return recording.read(path)

    exact, _ = run("json")
    fixed, meta = run("protobuf")
    stated = json.loads(meta["softforce.recording"]["protobuf_fixed_point"])
    assert stated == FIXED_POINT  # the file says what this build's table says
    vectors = {n for n in exact.dtype.names if exact.dtype[n].shape}
    assert set(stated) == vectors | {"lateness_ns", "compute_ns"}
    assert len(exact) == len(fixed) == 1250
    for name in exact.dtype.names:
        if name not in stated:
            np.testing.assert_array_equal(fixed[name], exact[name], err_msg=name, strict=True)
            continue
        a, b = fixed[name], exact[name]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
        measured = ~np.isnan(b)
        error = np.abs(a[measured] - b[measured])
        half_step = 0.5 / stated[name]
        assert error.max(initial=0.0) <= half_step * (1 + 1e-9), (name, error.max(), half_step)
    # the run exercises them: pressures, volumes, flows and forces change, torque is NaN
    for name in ("pressure_raw_kpa", "pressure_kpa", "volume_ml", "flow_ml_s", "force_n"):
        assert np.ptp(exact[name]) > 100 / stated[name], name
    assert np.isnan(exact["torque_true_nm"]).all()


def test_a_fixed_point_nan_or_infinity_beside_finite_values_decodes_as_such():
    """The sentinels the .proto documents (the loop's SEE never makes them; a Python plant's
    reference could): the bytes sfa_core's encoder writes for [NaN, 1.5 kPa, +inf, -inf]."""

    def zigzag_varint(count: int) -> bytes:
        v, out = (count << 1) ^ (count >> 31), bytearray()
        v &= (1 << 32) - 1
        while v >= 0x80:
            out.append(v & 0x7F | 0x80)
            v >>= 7
        return bytes([*out, v])

    fields = [("t_s", 0, 1, "float"), ("pressure_kpa", 1, 4, "float")]
    packed = b"".join(zigzag_varint(c) for c in (-(2**31), 1500, 2**31 - 1, -(2**31 - 1)))
    message = bytes([0x12, len(packed)]) + packed  # field 2, length-delimited
    decoded = Decoder(fields, {"pressure_kpa": 1000.0}).decode(message)
    assert math.isnan(decoded["pressure_kpa"][0])
    assert decoded["pressure_kpa"][1:] == [1.5, math.inf, -math.inf]
    # left out: not measured
    assert all(
        math.isnan(v) for v in Decoder(fields, {"pressure_kpa": 1e3}).decode(b"")["pressure_kpa"]
    )


def test_a_float32_protobuf_file_from_before_fixed_point_still_loads():
    """tests/data/recording-protobuf-f32.mcap: main's code of 2026-12-24 (never released)
    wrote the vectors as float32, with no protobuf_fixed_point metadata; it reads as such."""
    read, meta = recording.read(OLD_F32)
    assert (meta["encoding"], meta["compression"]) == ("protobuf", "zstd")
    assert "protobuf_fixed_point" not in meta["softforce.recording"]
    assert read["tick"].tolist() == list(range(5, 13))
    np.testing.assert_allclose(read["pressure_kpa"][0], [35.316078, 35.184032, 35.021442])
    np.testing.assert_array_equal(read["pressure_kpa"], read["pressure_kpa"].astype(np.float32))
    assert np.isnan(read["torque_true_nm"]).all()
    assert recording.summarise(OLD_F32)["records"] == 8


def test_a_protobuf_file_with_the_timing_in_ns_still_loads_to_the_ns():
    """tests/data/recording-protobuf-ns.mcap: main at 278d0a3 (stop 29) carried lateness_ns and
    compute_ns as int64 ns, with no integer field in protobuf_fixed_point; this build carries
    them in whole us and must read that file's values as ns, exactly as its telemetry() had them
    (the lists below, printed by the script that recorded it on the real-time clock)."""
    read, meta = recording.read(OLD_NS)
    assert "lateness_ns" not in json.loads(meta["softforce.recording"]["protobuf_fixed_point"])
    assert read["tick"].tolist() == list(range(5, 14))
    lateness = [88768, 17828, 28721, 21486, 178696, 28358, 27072, 22962, 20764]
    compute = [2895, 2274, 4476, 4416, 3656, 3585, 4186, 4176, 3385]
    assert read["lateness_ns"].tolist() == lateness
    assert read["compute_ns"].tolist() == compute


def test_a_recording_from_before_these_formats_still_loads_replays_and_plots(tmp_path, capsys):
    """tests/data/recording-json-v0.mcap: recorded by the code before this change (JSON,
    uncompressed chunks, log time = t_s, no origin_unix_ns)."""
    read, meta = recording.read(OLD)
    assert read["tick"].tolist() == list(range(5, 13))
    np.testing.assert_allclose(read["t_s"], 0.02 + 0.004 * np.arange(8))
    assert (meta["encoding"], meta["compression"]) == ("json", "none")
    assert "origin_unix_ns" not in meta["softforce.recording"]
    assert main(["replay", str(OLD)]) == 0
    out = capsys.readouterr().out
    assert "/telemetry encoding json, chunks compressed none; log time = t_s" in out, out
    assert "8 ticks 5..12 (0 missing)" in out, out
    pytest.importorskip("matplotlib")
    assert main(["plot", str(OLD), "--out", str(tmp_path / "old.png")]) == 0
    assert (tmp_path / "old.png").stat().st_size > 0


def test_replay_prints_the_encoding_the_compression_and_the_wall_clock_origin(
    tmp_path, sfa_cfg, capsys
):
    path = tmp_path / "lz4.mcap"
    record_run(path, sfa_cfg, "protobuf", "lz4")
    assert main(["replay", str(path)]) == 0
    line = capsys.readouterr().out.splitlines()[1]
    year = time.gmtime().tm_year
    assert line.startswith("/telemetry encoding protobuf, chunks compressed lz4; log time = ")
    assert f"= {year}-" in line or f"= {year - 1}-" in line, line  # not 1970


@pytest.mark.parametrize(
    ("option", "value", "choices"),
    [
        ("--record-compression", "gzip", "'zstd', 'lz4', 'none'"),
        ("--record-encoding", "cbor", "'protobuf', 'json'"),
    ],
)
def test_a_bad_record_format_is_a_usage_error_naming_the_option(
    tmp_path, capsys, option, value, choices
):
    path = tmp_path / "x.mcap"
    with pytest.raises(SystemExit) as refused:
        main(["demo", "--record", str(path), option, value])
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert f"argument {option}: invalid choice: '{value}' (choose from {choices})" in err, err
    assert not path.exists()


def test_a_format_option_without_record_is_refused_naming_it(capsys):
    assert main(["demo", "--record-compression", "lz4"]) == 2
    err = capsys.readouterr().err
    assert "--record-compression: applies with --record" in err and err.count("\n") == 1, err


def test_the_api_refuses_a_bad_format_naming_the_keyword(tmp_path, sfa_cfg):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        for keyword, value in (("compression", "gzip"), ("encoding", "msgpack"), ("encoding", 1)):
            with pytest.raises(sf.ConfigError, match=rf"^{keyword}: must be one of ") as e:
                ctl.record(tmp_path / "x.mcap", **{keyword: value})
            assert e.value.field == keyword
        assert not (tmp_path / "x.mcap").exists()
        # the loop is untouched: a good recording starts after
        with ctl.record(tmp_path / "ok.mcap", compression="none"):
            ctl.run_for(0.1)


def thread_names() -> list[str]:
    """The names of this process's threads (Linux: /proc/self/task/*/comm)."""
    tasks = Path("/proc/self/task")
    return sorted((t / "comm").read_text().strip() for t in tasks.iterdir())


def test_the_recorder_compresses_on_its_own_thread(tmp_path, see_cfg):
    """The mcap crate's zstd runs a worker per physical CPU by default: unnamed threads beside
    the loop on a 2-core box. A recording adds exactly one thread, ``sfa-recorder``."""
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.run_for(0.1)
        before = thread_names()
        with ctl.record(tmp_path / "z.mcap", compression="zstd") as rec:
            ctl.run_for(20.0)  # several chunks compressed (a chunk holds about 1 MiB)
            during = thread_names()
        assert rec.stats()["records"] == 5000
    assert sorted([*before, "sfa-recorder"]) == during, (before, during)
