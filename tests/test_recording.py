"""Recording to MCAP: a recorded run read back equals telemetry(), field by field; the recorder is
a second reader (telemetry() keeps every record); a fault or an e-stop leaves a valid file with
everything up to it; a busy Python thread on the real-time clock loses no record; bad paths are
refused naming the field."""

from __future__ import annotations

import json
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from waiting import wait_for

import softforce as sf
from softforce import _core, recording
from softforce import telemetry as T

# What this build's protobuf encoding carries as fixed-point integers: record field -> counts
# per unit (sfa_core's record::proto::PROTO_FIELDS, through _core: not copied here).
FIXED_POINT = {field: per_unit for field, _name, _unit, per_unit in _core.PROTOBUF_FIXED_POINT}


def as_recorded(tel: np.ndarray, encoding: str) -> np.ndarray:
    """``tel`` as a file of ``encoding`` holds it: protobuf carries the vector floats as
    fixed-point counts (the value times ``per_unit``, rounded halves away from zero, as Rust's
    ``f64::round``) and reads back ``count / per_unit``, and the timing integers in whole us
    (``lateness_ns``, ``compute_ns``); ``t_s`` and the other integers exactly.
    JSON keeps every bit."""
    if encoding == "json":
        return tel
    out = tel.copy()
    for name, per_unit in FIXED_POINT.items():
        scaled = tel[name] * per_unit
        rounded = np.sign(scaled) * np.floor(np.abs(scaled) + 0.5)
        if tel.dtype[name].kind == "i":  # a scaled integer (ns carried in us): back in ns
            out[name] = np.round(rounded / per_unit).astype(tel.dtype[name])
        else:
            out[name] = rounded / per_unit
    return out


def assert_same_records(read: np.ndarray, tel: np.ndarray, encoding: str = "protobuf") -> None:
    assert read.dtype == tel.dtype
    assert len(read) == len(tel)
    expected = as_recorded(tel, encoding)
    for name in tel.dtype.names:
        # bit for bit (as recorded): NaN where the true force is unknown is NaN in both
        np.testing.assert_array_equal(read[name], expected[name], err_msg=name, strict=True)


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_a_recorded_run_reads_back_as_its_telemetry(tmp_path, see_cfg, encoding):
    path = tmp_path / "run.mcap"
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        meta = {"lab": {"operator": "test"}}
        with ctl.record(path, metadata=meta, encoding=encoding) as rec:
            ctl.set_volume([3.0, 3.0, 3.0])
            ctl.run_for(2.0)
            first = ctl.telemetry()  # a first reader mid-run takes nothing from the recorder
            ctl.sim.clamp()
            ctl.set_force([0.0, 0.0, 5.0])
            ctl.run_for(3.0)
            tel = T.concat([first, ctl.telemetry()])
        stats = rec.stats()
    assert len(tel) == 1250
    assert stats["records"] == 1250 and stats["dropped"] == 0 and stats["error"] is None
    read, meta = recording.read(path)
    assert_same_records(read, tel, encoding)
    assert (meta["encoding"], meta["compression"]) == (encoding, "zstd")
    # the metadata: layout, version, the configuration's TOML, what the caller added, the end
    assert meta["softforce"]["version"] == sf.__version__
    assert meta["config"]["toml"] == see_cfg.toml_text()
    assert meta["lab"] == {"operator": "test"}
    assert meta["softforce.recording"]["rate_hz"] == "250.0"
    assert meta["softforce.recording_end"]["records"] == "1250"
    # the events: each mode change at the tick the records show it, the commands as queued
    modes = [(e["tick"], e["name"]) for e in meta["modes"]]
    assert modes == [(0, "volume"), (500, "force")]
    assert tel["mode"][499] == 1 and tel["mode"][500] == 2
    commands = [(c["tick"], c["command"], c.get("values")) for c in meta["commands"]]
    assert commands == [
        (0, "set_volume", [3.0, 3.0, 3.0]),
        (500, "sim", []),
        (500, "set_force", [0.0, 0.0, 5.0]),
    ]
    assert [e["name"] for e in meta["faults"]] == [None]


def test_recording_started_mid_run_holds_the_ticks_after_it(tmp_path, sfa_cfg):
    """A second recording on the same controller: the tap is handed back and taken again."""
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=2)) as ctl:
        ctl.set_volume([2.0])
        with ctl.record(tmp_path / "a.mcap"):
            ctl.run_for(1.0)
        ctl.run_for(0.5)  # not recorded
        with ctl.record(tmp_path / "b.mcap"):
            ctl.run_for(1.0)
        tel = ctl.telemetry()
    a, _ = recording.read(tmp_path / "a.mcap")
    b, meta_b = recording.read(tmp_path / "b.mcap")
    assert_same_records(a, tel[:250])
    assert_same_records(b, tel[375:])
    assert meta_b["softforce.recording"]["first_tick"] == "375"


def test_a_fault_leaves_a_valid_file_with_everything_up_to_it(tmp_path, sfa_cfg):
    sfa_cfg.pressure_max_kpa = 100.0  # 3 ml needs ~130 kPa: over_pressure on the way
    path = tmp_path / "fault.mcap"
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        rec = ctl.record(path)
        ctl.set_volume([3.0])
        ctl.run_for(3.0)
        assert ctl.fault == "over_pressure"
        tel = ctl.telemetry()
    # no stop() on the recording: the controller's end finished the file
    assert rec.finished
    read, meta = recording.read(path)
    assert_same_records(read, tel)
    first = int(np.flatnonzero(tel["fault"])[0])
    assert meta["faults"][-1]["name"] == "over_pressure"
    assert meta["faults"][-1]["tick"] == tel["tick"][first]
    assert meta["softforce.recording_end"]["ended_by"] == "fault:over_pressure"


def test_an_estop_is_recorded_and_the_file_stays_valid(tmp_path, see_cfg):
    path = tmp_path / "estop.mcap"
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        with ctl.record(path):
            ctl.set_volume([3.0, 3.0, 3.0])
            ctl.run_for(1.0)
            ctl.estop()
            ctl.run_for(0.2)
        tel = ctl.telemetry()
    read, meta = recording.read(path)
    assert_same_records(read, tel)
    assert [e["name"] for e in meta["faults"]] == [None, "estop"]
    assert meta["faults"][1]["tick"] == 250  # latched at the first tick after the call
    assert np.all(read["flow_cmd_ml_s"][250:] == 0.0)


ESTOP_CODE = next(code for code, name in T.FAULTS.items() if name == "estop")


def replay_in_process(path, capsys) -> tuple[int, str, str]:
    """``softforce replay PATH`` through ``softforce.cli.main``, in this process."""
    from softforce.cli import main

    status = main(["replay", str(path)])
    out = capsys.readouterr()
    return status, out.out, out.err


def test_a_recording_ended_by_an_estop_says_so_and_replay_prints_it(tmp_path, sfa_cfg, capsys):
    """estop() and then the controller's end at once, as a program stopping on a button would:
    the e-stop latches at the loop's next tick, which the old stop never took, so the file said
    no fault and ``ended_by: loop_end``. Now the controller takes that tick before it stops."""
    path = tmp_path / "estop.mcap"
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.record(path)
        ctl.set_volume([2.0])
        ctl.run_for(1.0)
        ctl.estop()
    tel, meta = recording.read(path)
    assert meta["softforce.recording_end"]["ended_by"] == "estop"
    assert [f["name"] for f in meta["faults"]] == [None, "estop"]
    assert tel["fault"][-1] == ESTOP_CODE
    assert np.all(tel["flow_cmd_ml_s"][tel["fault"] != 0] == 0.0)
    status, out, err = replay_in_process(path, capsys)
    assert status == 0, err
    assert "ended by: estop" in out.splitlines()
    assert "faults: estop at 1.000 s (tick 250)" in out


def test_a_recording_ended_by_a_fault_names_it_and_replay_prints_it(tmp_path, sfa_cfg, capsys):
    """The run ends with over_pressure latched: ``ended_by`` is ``fault:over_pressure``. A
    fault that was cleared before the end is not what ended it: that file says loop_end."""
    sfa_cfg.pressure_max_kpa = 100.0  # 3 ml needs ~130 kPa
    ended = {}
    for clear in (False, True):
        path = tmp_path / f"fault-{clear}.mcap"
        with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
            ctl.record(path)
            ctl.set_volume([3.0])
            ctl.run_for(2.0)
            assert ctl.fault == "over_pressure"
            if clear:
                ctl.clear_fault()
                ctl.run_for(0.5)
        ended[clear] = recording.read(path)[1]["softforce.recording_end"]["ended_by"]
        status, out, err = replay_in_process(path, capsys)
        assert status == 0, err
        assert f"ended by: {ended[clear]}" in out.splitlines()
    assert ended == {False: "fault:over_pressure", True: "loop_end"}


@pytest.mark.wallclock
def test_a_busy_python_thread_loses_no_record_on_the_realtime_clock(tmp_path, sfa_cfg):
    """The recorder is a Rust thread fed by the loop: a Python thread that holds the GIL in
    long stretches and a caller who never drains telemetry() cost it nothing."""
    sfa_cfg.rate_hz = 1000.0
    path = tmp_path / "rt.mcap"
    stop = threading.Event()

    def busy() -> None:
        while not stop.is_set():
            sum(i * i for i in range(200_000))  # ~10 ms holding the GIL at a time

    worker = threading.Thread(target=busy)
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1), clock="realtime") as ctl:
        worker.start()
        try:
            with ctl.record(path) as rec:
                ctl.set_volume([2.0])
                deadline = time.monotonic() + 10.0  # bound: 2 s of ticks should take 2 s
                while rec.stats()["records"] < 2000 and time.monotonic() < deadline:
                    ctl.run_for(0.1)
            stats = rec.stats()
        finally:
            stop.set()
            worker.join()
        tel = ctl.telemetry()
        loop_dropped = ctl.stats()["telemetry_dropped"]
    read, meta = recording.read(path)
    assert stats["dropped"] == 0 and stats["records"] == len(read) >= 2000
    # consecutive ticks, none missing
    np.testing.assert_array_equal(np.diff(read["tick"]), 1)
    if loop_dropped == 0:  # telemetry() holds them all too: the same records
        first = np.searchsorted(tel["tick"], read["tick"][0])
        assert_same_records(read, tel[first : first + len(read)])


def test_an_unwritable_path_is_refused_naming_it(tmp_path, sfa_cfg):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        with pytest.raises(sf.ConfigError) as e:
            ctl.record(tmp_path / "no" / "such" / "folder" / "x.mcap")
        assert e.value.field == "path" and "existing folder" in e.value.rule
        with pytest.raises(sf.ConfigError) as e:
            ctl.record(tmp_path)
        assert e.value.field == "path"
        with pytest.raises(sf.ConfigError) as e:
            ctl.record("/proc/softforce-test.mcap")  # no file can be created there, even by root
        assert e.value.field == "path" and "writable folder" in e.value.rule
        # the refused calls took nothing: a recording still starts
        with ctl.record(tmp_path / "ok.mcap"):
            ctl.run_for(0.1)
    assert len(recording.read(tmp_path / "ok.mcap")[0]) == 25


def test_one_recording_at_a_time(tmp_path, sfa_cfg):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        with ctl.record(tmp_path / "a.mcap"):
            with pytest.raises(sf.ControllerError, match="already running"):
                ctl.record(tmp_path / "b.mcap")


KILLED = """
import sys, softforce as sf
with sf.Controller(sf.ControllerConfig.sfa_paper(), sf.SimPlant.sfa(seed=1), clock="realtime") as c:
    c.record(sys.argv[1])
    c.set_volume([2.0])
    c.run_for(120)
"""


def placeholder_chunk(record_length: int) -> bytes:
    """The chunk header the mcap writer puts down when a chunk starts, before it seeks back to
    fill in the lengths (mcap's write_placeholder_header): opcode 0x06, a record length
    (all ones until patched), start and end time 0, uncompressed size and CRC all ones, the
    compression's name, and the data length, all ones; then some of the chunk's data."""
    header = struct.pack("<QQQI", 0, 0, 2**64 - 1, 2**32 - 1)
    header += struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", 2**64 - 1)
    return b"\x06" + struct.pack("<Q", record_length) + header + bytes(300)


@pytest.mark.parametrize("patched", [False, True], ids=["unpatched", "length_patched"])
def test_a_writer_killed_while_it_finishes_a_chunk_leaves_a_readable_file(
    tmp_path, see_cfg, patched
):
    """SIGKILL in the instant a chunk is written but its header not yet filled in: the file
    ends in a chunk header whose data length is all ones, and whose record length is too or
    was just patched. read() gives the chunks before it and says truncated (the patched case
    raised OverflowError from inside the mcap reader)."""
    from mcap.reader import make_reader

    path = tmp_path / "whole.mcap"
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        # JSON, uncompressed: ~900 B a record, so 10 s fill three of the writer's 768 KiB chunks
        with ctl.record(path, encoding="json", compression="none"):
            ctl.run_for(10.0)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 3  # the first holds the schemas and channels only
    data = path.read_bytes()
    cut = data[: chunks[-1].chunk_start_offset]  # every chunk but the last, and their indexes
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(cut + placeholder_chunk(333 if patched else 2**64 - 1))
    tel, meta = recording.read(killed)
    assert meta["truncated"] and "softforce.recording_end" not in meta
    whole, _ = recording.read(path)
    assert 0 < len(tel) < len(whole)
    np.testing.assert_array_equal(tel["tick"], whole["tick"][: len(tel)])
    assert recording.summarise(killed)["records"] == len(tel)


@pytest.mark.wallclock
def test_a_killed_writer_leaves_a_file_readable_up_to_its_last_flush(tmp_path):
    """SIGKILL: no summary, no footer, an unfinished chunk at the end; read() gives every tick
    from the first up to the last flush (every 4 s: the recorder's FLUSH_INTERVAL)."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED, str(path)])

    def flushed_records() -> int:
        """The records a reader finds in the file so far (it is being written)."""
        try:
            return len(recording.read(path)[0])
        except (OSError, sf.RecordingError):
            return 0

    try:
        # The header and metadata land at once, then a chunk every 4 s: kill the writer once
        # a reader finds a second of records in it.
        landed = wait_for(lambda: flushed_records() >= 250, 60.0)  # bound: one chunk, ~4 s
        assert landed is not None, "no chunk flushed within 60 s"
    finally:
        proc.kill()
        proc.wait(timeout=30)
    tel, meta = recording.read(path)
    assert meta["truncated"] and "softforce.recording_end" not in meta
    assert len(tel) >= 250
    # every tick from the first recorded one: the real-time loop starts ticking before
    # record() attaches, so on a loaded machine the first may be tick 1 or later
    first = tel["tick"][0]
    assert first < 250, f"the recording starts {first} ticks (over a second) into the run"
    np.testing.assert_array_equal(tel["tick"], first + np.arange(len(tel)))
    proc = subprocess.run([SOFTFORCE, "replay", str(path)], capture_output=True, text=True)
    assert proc.returncode == 0 and "not finished" in proc.stdout, proc.stderr


# ------------------------------------------------------------------------------- the CLI

SOFTFORCE = shutil.which("softforce") or "softforce"


@pytest.mark.wallclock
def test_ctrl_c_of_a_recording_cli_run_leaves_a_readable_file(tmp_path):
    """SIGINT during the second step of a real-time demo with --record: exit 130, and the file
    is finished and holds every tick the loop ran, up to its end after the e-stop (at least
    the count the command's --json reports)."""
    path = tmp_path / "interrupted.mcap"
    out = tmp_path / "partial.json"
    argv = [SOFTFORCE, "demo", "--realtime", "--plant", "sim-sfa", "--hold-s", "2.5"]
    argv += ["--json", str(out)]
    proc = subprocess.Popen(
        [*argv, "--record", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # bound: the first step line comes after 4.5 s of wall time; kill the run after 60 s
    watchdog = threading.Timer(60.0, proc.kill)
    watchdog.start()
    try:
        for line in proc.stdout:
            if "SFA 50 %" in line:
                break
        proc.send_signal(signal.SIGINT)
        _rest, err = proc.communicate(timeout=30)
    finally:
        watchdog.cancel()
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    tel, meta = recording.read(path)
    assert meta["softforce.recording_end"]["records"] == str(len(tel))
    # at least the settle and the first step, in loop time: a loaded machine skips slots (the
    # loop's clock counts them; the record count does not), so bound t_s, not the record count
    assert tel["t_s"][-1] >= 4.5 - 1 / 250
    first = tel["tick"][0]
    np.testing.assert_array_equal(tel["tick"], first + np.arange(len(tel)))
    ticks = json.loads(out.read_text())["stats"][0]["ticks"]
    # every tick from the first recorded one: the real-time loop ticks from the Controller's
    # start and record() attaches after it, so on a loaded machine the first may be tick 1 or
    # later (within the run's first second). The command took its stats just before it
    # stopped the loop, which may tick a few times more meanwhile (bound: 1 s of ticks).
    assert first < 250, f"the recording starts {first} ticks (over a second) into the run"
    assert ticks - first <= len(tel) <= ticks - first + 250
    assert meta["softforce.recording_end"]["ended_by"] == "SIGINT"
    # the e-stop latches at the next tick: the controller takes it before it stops the loop
    assert [f["name"] for f in meta["faults"]] == [None, "estop"]
    assert "--hold-s 2.5" in meta["cli"]["argv"]


@pytest.mark.wallclock
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_that_ends_a_recorded_cli_run_is_named_in_the_file(tmp_path, sig, status):
    """Ctrl-C (or SIGTERM) in ``softforce demo --realtime --record``, once the file shows
    records: the old file said ``ended_by: loop_end`` and, as the e-stop never reached a tick,
    "faults: none". Now it names the signal, holds the e-stop it caused, and replay prints
    both."""
    path = tmp_path / "interrupted.mcap"
    argv = [SOFTFORCE, "demo", "--realtime", "--plant", "sim-sfa", "--quiet"]
    proc = subprocess.Popen(
        [*argv, "--record", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def shows_records() -> bool:
        # the CLI records to a hidden temporary file beside FILE until the run ends
        for part in tmp_path.glob(".interrupted.*.tmp.mcap"):
            try:
                if len(recording.read(part)[0]) > 0:
                    return True
            except Exception:  # the header still being written
                pass
        return False

    try:
        # bound: the recorder flushes about every second of a run that starts at once
        assert wait_for(shows_records, timeout_s=60.0) is not None, "no records within 60 s"
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == status, err
    assert "Traceback" not in err, err
    assert not list(tmp_path.glob(".interrupted.*")), "renamed to FILE when it ended"
    tel, meta = recording.read(path)
    name = signal.Signals(sig).name
    assert meta["softforce.recording_end"]["ended_by"] == name
    assert [f["name"] for f in meta["faults"]] == [None, "estop"]
    assert tel["fault"][-1] == ESTOP_CODE
    replay = subprocess.run([SOFTFORCE, "replay", str(path)], capture_output=True, text=True)
    assert replay.returncode == 0, replay.stderr
    assert f"ended by: {name}" in replay.stdout.splitlines()
    assert "faults: estop at" in replay.stdout


@pytest.mark.wallclock
@pytest.mark.parametrize(
    "target", ["/nonexistent/folder/run.mcap", "/proc/softforce-run.mcap", "{tmp}"]
)
def test_record_where_it_cannot_be_written_is_refused_in_one_line(tmp_path, target):
    target = target.format(tmp=tmp_path)
    for argv in (
        ["demo", "--plant", "sim-sfa"],
        ["experiment", "static"],
        ["calibrate", "--plant", "sim-sfa", "--out", str(tmp_path / "c.toml")],
    ):
        proc = subprocess.run(
            [SOFTFORCE, *argv, "--record", target], capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 2, (argv, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "--record" in lines[0], proc.stderr
        assert proc.stdout == ""  # before any work
    assert not (tmp_path / "c.toml").exists()


@pytest.mark.wallclock
def test_replay_and_plot_a_recording(tmp_path):
    path = tmp_path / "demo.mcap"
    proc = subprocess.run(
        [SOFTFORCE, "demo", "--plant", "sim-sfa", "--quiet", "--record", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    tel, _meta = recording.read(path)
    assert f"recorded {len(tel)} ticks" in proc.stdout and "(0 dropped)" in proc.stdout
    assert len(tel) == 32000  # 16 steps of 2 + 6 s at 250 Hz
    proc = subprocess.run([SOFTFORCE, "replay", str(path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "32000 ticks 0..31999 (0 missing)" in proc.stdout
    assert "faults: none" in proc.stdout
    assert "force control: 24000 ticks" in proc.stdout
    png = tmp_path / "demo.png"
    proc = subprocess.run(
        [SOFTFORCE, "plot", str(path), "--out", str(png)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    bad = subprocess.run([SOFTFORCE, "replay", str(png)], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.wallclock
def test_record_with_repeats_writes_one_file_per_robot(tmp_path):
    path = tmp_path / "steps.mcap"
    argv = ["experiment", "sfa-steps", "--repeats", "2", "--hold-s", "2.5", "--quiet"]
    proc = subprocess.run(
        [SOFTFORCE, *argv, "--record", str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    first, _ = recording.read(path)
    second, meta = recording.read(tmp_path / "steps-2.mcap")
    assert len(first) == len(second) == 16 * (2 + 2.5) * 250  # 16 steps of settle + hold
    assert "--repeats 2" in meta["cli"]["argv"]
    assert not np.array_equal(first["pressure_raw_kpa"], second["pressure_raw_kpa"])  # seeds 1, 2


@pytest.mark.slow
def test_every_message_fits_its_channels_schema_and_fields_keep_their_units(tmp_path, see_cfg):
    """What Foxglove and PlotJuggler read: JSON Schemas whose telemetry fields carry the units of
    the core's one field table, and messages that validate against them."""
    jsonschema = pytest.importorskip("jsonschema")  # in the [test] extra
    from mcap.reader import make_reader

    path = tmp_path / "schema.mcap"
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        with ctl.record(path, encoding="json"):
            ctl.set_volume([3.0, 3.0, 3.0])
            ctl.run_for(0.5)
            ctl.sim.set_load([0.0, 0.0, 1.0])
            ctl.set_gains(g_p=[1.0, 1.0, 1.0])
            ctl.set_force([0.0, 0.0, 2.0])
            ctl.run_for(0.5)
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name: json.loads(s.data) for s in reader.get_summary().schemas.values()}
        telemetry = schemas["softforce.Telemetry"]["properties"]
        assert {name: p["unit"] for name, p in telemetry.items()} == T.UNITS
        seen = set()
        for schema, channel, message in reader.iter_messages():
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen.add(channel.topic)
    assert seen == {"/telemetry", "/mode", "/fault", "/command"}
    _, meta = recording.read(path)
    assert [c["command"] for c in meta["commands"]] == [
        "set_volume",
        "sim",
        "set_gains",
        "set_force",
    ]
