"""Outputs never overwrite inputs (issue 23): every path a command writes is checked before any
work against its inputs and its other outputs (symlinks and hard links followed) and tried for
writing (/dev/full, /proc: refused even as root), in one line naming the option, exit 2; and
every file is written whole, so a write that fails after the work leaves the old file as it was
and says so in one line, exit 1."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal

import pytest

import softforce as sf
from softforce.cli import build_parser, main

OLD = "old contents, kept\n"


def refused(capsys, argv: list[str], option: str, *words: str) -> str:
    """``main(argv)`` is a usage error before any work: exit 2, nothing on stdout, one line on
    stderr naming ``option`` (and ``words``)."""
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"error: {option}:" in lines[0], lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert out == "", out  # before any work
    return lines[0]


@pytest.fixture
def old(tmp_path):
    """A file with known contents: what must survive."""
    path = tmp_path / "cal.toml"
    path.write_text(OLD)
    return path


def leftovers(folder) -> list[str]:
    """Temporary or probe files left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ---------------------------------------------------------------- an output is an input


def test_record_onto_the_calibration_is_refused(capsys, old):
    line = refused(
        capsys,
        ["demo", "--calibration", str(old), "--record", str(old)],
        "--record",
        "--calibration",
    )
    assert "is also --calibration's input" in line
    assert old.read_text() == OLD


def test_an_output_through_a_symlink_or_a_hard_link_is_the_input(capsys, old, tmp_path):
    link = tmp_path / "link.mcap"
    link.symlink_to(old)
    hard = tmp_path / "hard.json"
    os.link(old, hard)
    refused(capsys, ["demo", "--calibration", str(old), "--record", str(link)], "--record")
    refused(capsys, ["demo", "--calibration", str(old), "--json", str(hard)], "--json")
    # a symlinked folder on the way is followed too
    (tmp_path / "via").symlink_to(tmp_path, target_is_directory=True)
    refused(
        capsys,
        ["experiment", "sfa-steps", "--calibration", str(old), "--csv", str(tmp_path / "d")]
        + ["--json", str(tmp_path / "via" / "cal.toml")],
        "--json",
        "--calibration",
    )
    assert old.read_text() == OLD


def test_a_later_runs_recording_is_checked_too(capsys, tmp_path):
    """--repeats 2 --record r.mcap also writes r-2.mcap."""
    second = tmp_path / "r-2.mcap"
    second.write_text(OLD)
    argv = ["demo", "--repeats", "2", "--record", str(tmp_path / "r.mcap")]
    refused(capsys, [*argv, "--calibration", str(second)], "--record", "r-2.mcap")
    assert second.read_text() == OLD


def test_plot_onto_its_recording_and_bringup_onto_its_port_are_refused(capsys, tmp_path):
    rec = tmp_path / "run.png"  # a recording named like an image: the plot would replace it
    rec.write_text(OLD)
    refused(capsys, ["plot", str(rec), "--out", str(rec)], "--out", "FILE's input")
    port = tmp_path / "ttyFAKE"
    port.write_text(OLD)
    refused(capsys, ["bringup", str(port), "tare", "--out", str(port)], "--out", "PORT's input")
    assert rec.read_text() == OLD and port.read_text() == OLD


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["demo", "--calibration", "/dev/zero"], "--calibration"),
        (["experiment", "static", "--calibration", "/dev/zero"], "--calibration"),
        (["calibrate", "--plant", "sim-sfa", "--out", "/dev/zero"], "--out"),
        (["bringup", "{tmp}/port", "tare", "--out", "/dev/zero"], "--out"),
    ],
)
def test_a_file_that_is_read_must_be_a_regular_file(capsys, tmp_path, argv, option):
    """--calibration, and an --out whose tare is read and kept: /dev/zero would be read for
    ever (a calibrate --out /dev/zero filled the memory until the kernel killed it)."""
    (tmp_path / "port").write_text("")
    refused(capsys, [a.format(tmp=tmp_path) for a in argv], option, "not a regular file")


# --------------------------------------------------------------- two outputs are one file


@pytest.mark.parametrize(
    ("argv", "option", "other"),
    [
        (["demo", "--json", "{x}", "--record", "{x}"], "--record", "--json"),
        (["experiment", "static", "--json", "{x}.png", "--plot", "{x}.png"], "--plot", "--json"),
        (["sweep", "sfa-steps", "--plants", "1", "--variation", "0"], "--plot", "--json"),
        (
            ["calibrate", "--plant", "sim-sfa", "--out", "{x}", "--record", "{x}"],
            "--record",
            "--out",
        ),
        (["calibrate", "--plant", "sim-sfa", "--out", "{x}", "--json", "{x}"], "--json", "--out"),
    ],
)
def test_two_outputs_on_one_file_are_refused(capsys, old, argv, option, other):
    argv = [a.format(x=old) for a in argv]
    if argv[0] == "sweep":
        argv += ["--json", f"{old}.svg", "--plot", f"{old}.svg"]
    line = refused(capsys, argv, option, other)
    assert f"also {other}'s output" in line
    assert old.read_text() == OLD


# ------------------------------------------------------------------ an unwritable output


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["demo", "--json", "/dev/full"], "--json"),
        (["demo", "--record", "/dev/full"], "--record"),
        (["experiment", "static", "--json", "/dev/full"], "--json"),
        (
            ["sweep", "sfa-steps", "--plants", "1", "--variation", "0", "--json", "/dev/full"],
            "--json",
        ),
        (["calibrate", "--plant", "sim-sfa", "--out", "/dev/full"], "--out"),
        (
            ["calibrate", "--plant", "sim-sfa", "--out", "{tmp}/c.toml", "--json", "/dev/full"],
            "--json",
        ),
        (
            ["calibrate", "--plant", "sim-sfa", "--out", "{tmp}/c.toml", "--record", "/dev/full"],
            "--record",
        ),
        (["bringup", "{tmp}/port", "tare", "--out", "/dev/full"], "--out"),
    ],
)
def test_a_full_device_is_refused_before_any_work(capsys, tmp_path, argv, option):
    (tmp_path / "port").write_text("")
    argv = [a.format(tmp=tmp_path) for a in argv]
    refused(capsys, argv, option, "/dev/full", "No space left on device")
    assert not (tmp_path / "c.toml").exists()


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["demo", "--json", "/proc/softforce-x.json"], "--json"),
        (["demo", "--plot", "/proc/softforce-x.png"], "--plot"),
        (["demo", "--csv", "/proc/softforce-csv"], "--csv"),
        (
            ["sweep", "sfa-steps", "--plants", "1", "--variation", "0", "--json", "/proc/x.json"],
            "--json",
        ),
        (
            ["sweep", "sfa-steps", "--plants", "1", "--variation", "0", "--plot", "/proc/x.png"],
            "--plot",
        ),
        (["plot", "{tmp}/run.mcap", "--out", "/proc/softforce-x.png"], "--out"),
        (["calibrate", "--plant", "sim-sfa", "--out", "/proc/softforce-c.toml"], "--out"),
        (["bringup", "{tmp}/port", "tare", "--out", "/proc/softforce-c.toml"], "--out"),
    ],
)
def test_a_place_where_nothing_can_be_written_is_refused(capsys, tmp_path, argv, option):
    """/proc takes no new file, even from root (whose mode bits pass everything)."""
    (tmp_path / "port").write_text("")
    (tmp_path / "run.mcap").write_text("")
    refused(capsys, [a.format(tmp=tmp_path) for a in argv], option, "/proc/")


# -------------------------------------------------------------- written whole or not at all


@contextlib.contextmanager
def files_at_most(size: int):
    """This process may write files of at most ``size`` bytes (RLIMIT_FSIZE; a write past it
    fails with EFBIG instead of killing the process): a disk that fills mid-write."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


def after_the_work_one_line(capsys, option: str) -> None:
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and "Traceback" not in err, err
    assert "faults latched: none" in out  # the work was done and reported


def test_a_json_that_fails_mid_write_leaves_the_old_file(capsys, tmp_path):
    out = tmp_path / "d.json"
    out.write_text(OLD)
    with files_at_most(4096):  # the demo's JSON is about 14 kB
        status = main(["demo", "--plant", "sim-sfa", "--quiet", "--json", str(out)])
    assert status == 1
    after_the_work_one_line(capsys, "--json")
    assert out.read_text() == OLD
    assert leftovers(tmp_path) == []


def test_a_recording_that_fails_mid_write_leaves_the_old_file(capsys, tmp_path):
    out = tmp_path / "d.mcap"
    out.write_text(OLD)
    with files_at_most(1 << 20):  # the demo's recording is about 17 MB
        status = main(["demo", "--plant", "sim-sfa", "--quiet", "--record", str(out)])
    assert status == 1
    _out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "--record" in err, err
    assert out.read_text() == OLD
    # what was recorded before the disk filled is kept at the temporary name the line gives
    (kept,) = leftovers(tmp_path)
    assert kept in err and kept.endswith(".tmp.mcap")


def test_a_csv_and_a_plot_that_fail_mid_write_leave_the_old_files(capsys, tmp_path):
    folder = tmp_path / "csv"
    folder.mkdir()
    csv = folder / "50pct_z_0N_seed1.csv"  # the first step's file
    csv.write_text(OLD)
    png = tmp_path / "steps.png"
    png.write_text(OLD)
    argv = ["demo", "--plant", "sim-sfa", "--quiet", "--csv", str(folder), "--plot", str(png)]
    with files_at_most(4096):  # a step's CSV is about 290 kB, the plot 160 kB
        status = main(argv)
    assert status == 1
    _out, err = capsys.readouterr()
    assert "--plot" in err and "--csv" in err and len(err.strip().splitlines()) == 2, err
    assert csv.read_text() == OLD and png.read_text() == OLD
    assert leftovers(tmp_path) == [] and leftovers(folder) == []


def test_a_plot_of_a_recording_that_fails_mid_write_leaves_the_old_file(capsys, tmp_path):
    rec = tmp_path / "run.mcap"
    with sf.Controller(sf.ControllerConfig.paper("sfa"), sf.SimPlant("sfa", seed=1)) as ctl:
        with ctl.record(rec):
            ctl.set_volume([2.0])
            ctl.run_for(1.0)
    png = tmp_path / "run.png"
    png.write_text(OLD)
    with files_at_most(4096):
        status = main(["plot", str(rec), "--out", str(png)])
    assert status == 1
    _out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "--out" in err, err
    assert png.read_text() == OLD
    assert leftovers(tmp_path) == []


def test_a_toml_that_fails_mid_write_leaves_the_old_file(tmp_path):
    """The calibration and configuration TOML writers (and the tare's) go through
    softforce.files: the same rule."""
    out = tmp_path / "c.toml"
    out.write_text(OLD)
    with files_at_most(64), pytest.raises(OSError):
        sf.ControllerConfig.paper("see").to_toml(out)
    assert out.read_text() == OLD
    assert leftovers(tmp_path) == []


def test_a_successful_run_replaces_its_outputs_whole(capsys, tmp_path):
    """Replaced, not rewritten in place: the old file is renamed over, so a reader that has it
    open (here: a hard link to it) still sees it whole, and no temporary file is left."""
    out, rec = tmp_path / "d.json", tmp_path / "d.mcap"
    out.write_text(OLD)
    rec.write_text(OLD)
    held = tmp_path / "held.json"
    os.link(out, held)
    argv = ["demo", "--plant", "sim-sfa", "--quiet", "--json", str(out), "--record", str(rec)]
    assert main(argv) == 0
    assert json.loads(out.read_text())["command"] == "demo"
    assert held.read_text() == OLD
    tel, _meta = sf.recording.read(rec)
    assert len(tel) > 0
    assert leftovers(tmp_path) == []
    assert f"to {rec} " in capsys.readouterr().out  # the recording is said at its own name


def test_the_help_says_an_existing_output_is_replaced():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    for command, options in {
        "demo": ("--json", "--plot", "--csv", "--record"),
        "experiment": ("--json", "--plot", "--csv", "--record"),
        "sweep": ("--json", "--plot"),
        "calibrate": ("--out", "--json", "--record"),
        "plot": ("--out",),
    }.items():
        helps = {o: a.help for a in sub[command]._actions for o in a.option_strings}
        for option in options:
            assert "replaced" in helps[option], (command, option)
    assert (
        "the rest is kept"
        in {o: a.help for a in sub["bringup"]._actions for o in a.option_strings}["--out"]
    )


def test_a_device_is_written_in_place_not_replaced(tmp_path):
    """A rename would put a regular file where /dev/null is: devices are written where they
    are (and /dev/null takes anything)."""
    from softforce import files

    assert files.in_place("/dev/null") and not files.in_place(tmp_path / "x")
    files.write_text("/dev/null", "anything")
    assert not os.path.isfile("/dev/null")
