"""Progress bars: on a terminal every long CLI job shows a tqdm bar that ends at 100 % (its
total is the work the job does), beside the same progress lines; piped output and --quiet get
no bar, and piped output keeps its lines exactly."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import shutil
import struct
import subprocess
import sys
import termios
import time

import pytest

pytestmark = pytest.mark.wallclock

SOFTFORCE = shutil.which("softforce") or "softforce"


def on_a_terminal(*args: str, timeout_s: float = 120.0) -> tuple[int, str]:
    """Run the command with stdout and stderr on one pseudo-terminal of 120 columns; its
    whole output (bounded by ``timeout_s``) and exit status."""
    return on_a_pty([SOFTFORCE, *args], timeout_s)


def on_a_pty(
    argv: list[str], timeout_s: float, answer: tuple[bytes, bytes] | None = None
) -> tuple[int, str]:
    """Run ``argv`` with stdin, stdout and stderr on one pseudo-terminal of 120 columns; its
    whole output (bounded by ``timeout_s``) and exit status. ``answer`` = (when, what): type
    ``what`` once the output shows ``when``, as a person at a prompt would."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], deadline - time.monotonic())
            if not ready:
                break
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            out += chunk
            if answer is not None and answer[0] in out:
                os.write(master, answer[1])
                answer = None
        status = proc.wait(timeout=10)
    finally:
        proc.kill()
        os.close(master)
    return status, out.decode(errors="replace")


@pytest.mark.parametrize(
    ("argv", "done"),
    [
        (["demo", "--plant", "sim-sfa"], "16/16"),
        (["experiment", "repeatability", "--points", "40"], "40/40"),
        (["experiment", "static"], "18/18"),
    ],
)
def test_a_long_job_on_a_terminal_shows_a_bar_to_the_end(argv, done):
    status, out = on_a_terminal(*argv)
    assert status == 0, out
    assert re.search(rf"100%\|[^|]*\| {done} \[", out), out[-2000:]
    assert "<" in out  # tqdm's elapsed<remaining: the ETA


def test_calibrate_bar_total_is_its_work(tmp_path):
    """The calibration's bar counts the robot seconds of every stage (its ETA on pumps is then
    the protocol's time left), ends at its total, and the fits after it print their lines."""
    from softforce.calibration.durations import robot_seconds

    status, out = on_a_terminal("calibrate", "--plant", "sim-sfa", "--out", str(tmp_path / "c"))
    assert status == 0, out
    bars = re.findall(r"calibrate \(robot s\): +(\d+)%\|[^|]*\| (\d+)/(\d+) \[", out)
    assert bars, out[-2000:]
    pct, n, total = bars[-1]
    assert n == total and pct == "100", bars[-3:]
    assert int(total) == round(robot_seconds("sfa"))  # stages 1-5, 3750 s
    assert {int(b[2]) for b in bars} == {int(total)}  # one total from start to end
    assert "  sweep  30/30" in out  # the lines are still there above the bar
    assert "  play operator fit 13/13" in out and "  relaxation fit 5/5" in out


def test_quiet_and_pipes_get_no_bar():
    status, out = on_a_terminal("demo", "--plant", "sim-sfa", "--quiet")
    assert status == 0
    assert "step/s" not in out and "SFA 50 %" not in out
    piped = subprocess.run(
        [SOFTFORCE, "demo", "--plant", "sim-sfa"], capture_output=True, text=True, timeout=120
    )
    assert piped.returncode == 0
    assert "step/s" not in piped.stderr + piped.stdout and "\r" not in piped.stdout
    assert len(re.findall(r"^  SFA \d+ %  f_d .*: error", piped.stdout, re.M)) == 16


def test_sweep_on_a_terminal_shows_a_bar_of_robots():
    status, out = on_a_terminal(
        "sweep",
        "sfa-steps",
        "--plants",
        "2",
        "--variation",
        "0.1",
        "--workers",
        "1",
        "--hold-s",
        "2.5",
    )
    assert status == 0, out[-2000:]
    assert re.search(r"100%\|[^|]*\| 2/2 \[", out), out[-2000:]


def test_a_prompt_for_the_person_is_on_its_own_line_not_the_bars():
    """A load step's prompt on pumps (``Progress.ask``) clears the bar first, so the question
    and the answer are on a line of their own, and the bar comes back below. Before, ``input``
    wrote the question onto the bar's line."""
    script = (
        "from softforce.cli.progress import Progress\n"
        "p = Progress(10, unit='load', desc='calibrate', bar=True)\n"
        "p('  first item')\n"
        "answer = p.ask('hang 1 N on the tip, then press Enter')\n"
        "p('  answered ' + repr(answer))\n"
        "p.close()\n"
    )
    # bound: the import and one prompt
    status, text = on_a_pty([sys.executable, "-c", script], 60.0, (b"press Enter", b"done\n"))
    assert status == 0, text
    assert "answered 'done'" in text, text
    before, _, _ = text.partition("hang 1 N on the tip")
    on_its_line = before.split("\n")[-1].split("\r")[-1]
    assert "%|" not in on_its_line and on_its_line.strip() == "", repr(before[-300:])
    assert "%|" in text.partition("answered 'done'")[2], "the bar is drawn again below"
