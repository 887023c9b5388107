"""The reference pump firmware (firmware/, docs/firmware.md) under QEMU: build it, start it on
`qemu-system-arm -M netduinoplus2` with both USARTs on pseudo-terminals, and talk to its bench
port and to QEMU itself (QMP: system_reset, stop, cont).

`Firmware` is what tests and `softforce firmware run` use::

    with Firmware() as fw:          # builds firmware/build/sim/fw.elf if needed, boots it
        plant = sf.SerialPlant(fw.port, ...)   # the host link, USART1
        fw.bench.read(0)["flow_ml_s"]          # the simulated pump's true flow
        fw.system_reset()                      # the MCU reboots, as on a reset button

Every wait is bounded and raises `SerialError` naming what did not happen in time.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import select
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import tty
from pathlib import Path

from .errors import SerialError, config_error

FIRMWARE_DIR_ENV = "SOFTFORCE_FIRMWARE_DIR"
QEMU = "qemu-system-arm"
MACHINE = "netduinoplus2"
# firmware/boards/stm32f405/board.h: the identity override block QEMU's loader writes.
IDCFG_ADDR = 0x2001FFE0
IDCFG_MAGIC = 0x53464944
SERIAL_LEN = 12
BOOT_TIMEOUT_S = 10.0
BENCH_TIMEOUT_S = 2.0

_PTY_LINE = re.compile(r"char device redirected to (/dev/pts/\d+) \(label (\w+)\)")


def firmware_dir() -> Path:
    """The repository's firmware/ (its sources, where make builds): $SOFTFORCE_FIRMWARE_DIR,
    else the first of this package's checkout (an editable install) and the current directory
    and its parents that holds firmware/core.mk. A wheel installed into site-packages carries
    no C sources, so there it is found from where the command runs (the repository)."""
    env = os.environ.get(FIRMWARE_DIR_ENV)
    if env:
        candidates = [Path(env)]
    else:
        here = Path(__file__).resolve().parents[2]
        cwd = Path.cwd().resolve()
        candidates = [d / "firmware" for d in (here, cwd, *cwd.parents)]
    for candidate in candidates:
        if (candidate / "core.mk").is_file():
            return candidate
    raise SerialError(
        "the firmware's sources (firmware/core.mk) are not here: run from the softforce "
        f"repository, set {FIRMWARE_DIR_ENV}, or give an ELF (--elf)"
    )


def build(target: str = "sim", timeout_s: float = 300.0) -> Path:
    """Run `make -C firmware <target>` (sim or hw); the ELF it leaves. Raises SerialError
    with make's output when the build fails (a missing toolchain says so)."""
    if target not in ("sim", "hw"):
        raise config_error("target", "must be sim or hw")
    if shutil.which("arm-none-eabi-gcc") is None:
        raise SerialError(
            "building the firmware needs arm-none-eabi-gcc: "
            "apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi"
        )
    done = subprocess.run(
        ["make", "-s", "-C", str(firmware_dir()), target],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if done.returncode != 0:
        raise SerialError(f"make -C firmware {target} failed:\n{done.stdout}{done.stderr}")
    return firmware_dir() / "build" / target / "fw.elf"


def serial_loader_args(serial: bytes, nonce_seed: int) -> list[str]:
    """QEMU `-device loader` arguments writing the identity block: magic, the serial number as
    three little-endian words (so the firmware's bytes are `serial` in order), a nonce seed."""
    if len(serial) != SERIAL_LEN:
        raise config_error("serial", f"must be {SERIAL_LEN} bytes")
    words = [IDCFG_MAGIC] + [int.from_bytes(serial[i : i + 4], "little") for i in (0, 4, 8)]
    words.append(nonce_seed & 0xFFFFFFFF)
    args: list[str] = []
    for i, word in enumerate(words):
        args += ["-device", f"loader,addr={IDCFG_ADDR + 4 * i:#x},data={word:#x},data-len=4"]
    return args


# SCHED_FIFO priority for QEMU, as the emulator's serving thread gets by default (its
# `fifo_priority`, 70): pump firmware is hard real-time, and on a loaded 2-core host a QEMU at
# normal priority wakes late (measured: 18 % of 250 Hz periods off by half a period at load 6).
# The guest sleeps in WFI whenever idle, so QEMU at this priority uses little CPU.
FIFO_PRIORITY = 70


def _fifo_prefix() -> list[str]:
    """`chrt -f 70` when this process may use it (best effort, as the emulator's), else []."""
    chrt = shutil.which("chrt")
    if chrt is None:
        return []
    probe = [chrt, "-f", str(FIFO_PRIORITY), "true"]
    ok = subprocess.run(probe, capture_output=True, timeout=10).returncode == 0
    return [chrt, "-f", str(FIFO_PRIORITY)] if ok else []


def qemu_command(elf: Path, qmp_path: str, serial: bytes | None, nonce_seed: int) -> list[str]:
    """The QEMU command line: USART1 (host link) and USART2 (bench) on ptys, in that order."""
    cmd = [*_fifo_prefix(), QEMU, "-M", MACHINE, "-display", "none", "-monitor", "none"]
    cmd += ["-kernel", str(elf), "-serial", "pty", "-serial", "pty"]
    cmd += ["-qmp", f"unix:{qmp_path},server=on,wait=off"]
    if serial is not None:
        cmd += serial_loader_args(serial, nonce_seed)
    return cmd


def parse_ptys(lines: list[str]) -> list[str]:
    """The pty paths QEMU announced, in the order of its -serial options."""
    found = [(m.group(2), m.group(1)) for line in lines if (m := _PTY_LINE.search(line))]
    return [path for _label, path in sorted(found, key=lambda lp: lp[0])]


class Qmp:
    """A minimal QMP client on QEMU's unix socket: one command at a time, events skipped."""

    def __init__(self, path: str, timeout_s: float = BOOT_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                self.sock.connect(path)
                break
            except OSError as err:
                self.sock.close()
                if time.monotonic() > deadline:
                    raise SerialError(
                        f"QEMU's QMP socket {path} did not open in {timeout_s} s"
                    ) from err
                time.sleep(0.01)
        self.sock.settimeout(timeout_s)
        self.file = self.sock.makefile("rwb")
        self._read()  # the greeting
        self.execute("qmp_capabilities")

    def _read(self) -> dict:
        line = self.file.readline()
        if not line:
            raise SerialError("QEMU closed its QMP socket")
        return json.loads(line)

    def execute(self, command: str) -> dict:
        self.file.write(json.dumps({"execute": command}).encode() + b"\n")
        self.file.flush()
        while True:
            reply = self._read()
            if "return" in reply:
                return reply["return"]
            if "error" in reply:
                raise SerialError(f"QMP {command}: {reply['error'].get('desc')}")

    def close(self) -> None:
        self.file.close()
        self.sock.close()


class Bench:
    """The firmware's bench port (USART2, SIM_PLANT builds): one request line, one reply line
    (docs/firmware.md "Bench port"). Thread-safe: a lock serialises the requests."""

    def __init__(self, path: str, timeout_s: float = BENCH_TIMEOUT_S) -> None:
        import serial  # pyserial, as SerialPlant's tests use

        self.port = serial.Serial(path, 115200, timeout=0.02)
        self.timeout_s = timeout_s
        self.lock = threading.Lock()

    def request(self, line: str) -> str:
        """Send one request; its reply after "ok <verb>" (SerialError on "err <verb>: ...").
        Lines that answer another verb (a stale reply to a request that timed out) are
        skipped, within the same bound."""
        verb = line.split()[0]
        deadline = time.monotonic() + self.timeout_s
        with self.lock:
            self.port.reset_input_buffer()
            self.port.write(line.encode() + b"\n")
            pending = bytearray()
            while time.monotonic() < deadline:
                pending += self.port.read(max(1, self.port.in_waiting))
                if b"\n" not in pending:
                    continue
                raw, _, rest = bytes(pending).partition(b"\n")
                pending = bytearray(rest)
                reply = raw.decode(errors="replace").strip()
                word = reply.split(" ", 2)[1:2]
                if reply.startswith("ok ") and word == [verb]:
                    return reply[len("ok ") + len(verb) :].strip()
                if reply.startswith("err ") and word == [verb + ":"]:
                    raise SerialError(f"bench port: {line!r}: {reply}")
        raise SerialError(f"bench port: no reply to {line!r} in {self.timeout_s} s")

    def ping(self) -> bool:
        return self.request("ping") == "pong"

    def clamp(self) -> None:
        self.request("clamp")

    def free(self) -> None:
        self.request("free")

    def load(self, force_n: float) -> None:
        self.request(f"load {force_n:.6f}")

    def set_plunger(self, channel: int, plunger_ml: float) -> None:
        self.request(f"plunger {channel} {plunger_ml:.6f}")

    def set_air(self, channel: int, air_ml: float) -> None:
        """The line's entrapped air (ml at atmospheric pressure, 0..5), which the liquid
        moved through it then washes out (docs/firmware.md "SIM_PLANT")."""
        self.request(f"air {channel} {air_ml:.6f}")

    def read(self, channel: int = 0) -> dict[str, float]:
        """The channel's truth: t_us, flow_ml_s, plunger_ml, line_ml, kpa, steps, stopped_us,
        valve, home, clamped (numbers; flags 0 or 1), air_ml."""
        return _key_values(self.request(f"read {channel}"))

    def device(self) -> dict[str, float | str]:
        """The core's watchdog state and counters: wd (unarmed/armed/tripped), wd_fed_us,
        trips, chunks_ok, chunks_bad, applied, refused, samples, skipped."""
        return _key_values(self.request("dev"))

    def close(self) -> None:
        self.port.close()


def _key_values(text: str) -> dict:
    out: dict = {}
    for item in text.split():
        key, _, value = item.partition("=")
        try:
            out[key] = float(value) if "." in value else int(value)
        except ValueError:
            out[key] = value
    return out


class Firmware:
    """The SIM_PLANT firmware under QEMU, with its host link on `port` and its bench on
    `bench`. A context manager; `close()` kills QEMU (also on errors during start).

    `serial` gives the board's 12-byte serial number (QEMU has no unique ID; the firmware
    otherwise reports "QEMU-F405-FW"). `elf` defaults to firmware/build/sim/fw.elf (see
    `firmware_dir`), built when missing or older than a firmware source."""

    def __init__(
        self,
        elf: str | os.PathLike | None = None,
        *,
        serial: bytes | None = None,
        boot_timeout_s: float = BOOT_TIMEOUT_S,
    ) -> None:
        if shutil.which(QEMU) is None:
            raise SerialError(f"the firmware runs under {QEMU}: apt-get install qemu-system-arm")
        self.elf = Path(elf) if elf is not None else ensure_built()
        if not self.elf.is_file():
            raise config_error("elf", f"must be an existing file ({self.elf} is not)")
        self.serial = serial
        self.boot_timeout_s = boot_timeout_s
        self._dir = tempfile.mkdtemp(prefix="sfa-qemu-")
        self.proc: subprocess.Popen | None = None
        self._keepers: list[int] = []
        self.qmp: Qmp | None = None
        self.bench: Bench | None = None
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        qmp_path = os.path.join(self._dir, "qmp.sock")
        cmd = qemu_command(self.elf, qmp_path, self.serial, secrets.randbits(32))
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            bufsize=0,  # read with os.read under select: nothing may wait in a buffer
        )
        # QEMU prints the ptys before it runs the guest; a QEMU that prints nothing and does
        # not exit must not hold this here past the boot timeout
        said = ""
        deadline = time.monotonic() + self.boot_timeout_s
        while len(parse_ptys(said.splitlines())) < 2:
            left_s = deadline - time.monotonic()
            ready = left_s > 0 and select.select([self.proc.stdout], [], [], left_s)[0]
            chunk = os.read(self.proc.stdout.fileno(), 4096) if ready else b""
            if not chunk:
                why = "exited" if ready else f"said nothing more for {self.boot_timeout_s:g} s"
                raise SerialError(f"QEMU {why} before it announced two ptys: {said[-500:]}")
            said += chunk.decode(errors="replace")
        self.port, bench_path = parse_ptys(said.splitlines())[:2]
        # Drain QEMU's output so it never blocks on a full pipe.
        threading.Thread(target=self._drain, daemon=True).start()
        # QEMU's pty backend drops what the guest sends while no process holds the pty's
        # slave open, and notices a new opener only on a 1 s poll. One raw fd held open on
        # each for QEMU's whole life keeps both "connected", so a host that opens, closes
        # and re-opens the port finds the device's link as a real UART's: always there.
        for path in (self.port, bench_path):
            fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(fd)  # no echo of the device's bytes back to it
            self._keepers.append(fd)
        self.qmp = Qmp(qmp_path, self.boot_timeout_s)
        self.bench = Bench(bench_path)
        self.wait_booted()
        self._wait_link_connected()

    def _wait_link_connected(self) -> None:
        """Send one 0x00 (an empty chunk: nothing to the protocol, docs/protocol.md 2.2) on
        the host link and wait until the firmware counts it received."""
        before = self.bench.device()["link_rx"]
        os.write(self._keepers[0], b"\x00")
        deadline = time.monotonic() + self.boot_timeout_s
        while self.bench.device()["link_rx"] <= before:
            if time.monotonic() > deadline:
                raise SerialError(
                    f"the firmware's host link {self.port} received nothing in "
                    f"{self.boot_timeout_s} s"
                )
            time.sleep(0.01)

    def drain_ptys(self) -> int:
        """Read away what the firmware sent while no host read its ptys; the bytes drained.
        QEMU's UART model writes to its pty until every byte is taken, in QEMU's main loop: a
        pty left full (a test that closed its port with the device still streaming SAMPLEs,
        4 kB in about half a second) froze QEMU, its QMP socket included, and the next
        system_reset timed out (seen once in CI). The keepers are the ptys' only other
        readers, so this takes nothing a host is waiting for, unless a host holds the port
        open meanwhile: call it only between hosts."""
        drained = 0
        for fd in self._keepers:
            while True:
                try:
                    chunk = os.read(fd, 65536)
                except BlockingIOError:
                    break
                if not chunk:
                    break
                drained += len(chunk)
        return drained

    def _drain(self) -> None:
        for _line in self.proc.stdout:
            pass

    def wait_booted(self) -> float:
        """Wait until the bench port answers ping (the main loop runs); seconds it took."""
        start = time.monotonic()
        while True:
            try:
                if self.bench.ping():
                    return time.monotonic() - start
            except SerialError:
                pass
            if time.monotonic() - start > self.boot_timeout_s:
                raise SerialError(
                    f"the firmware did not answer on its bench port in {self.boot_timeout_s} s"
                )

    # ---- the Emulator's test-facing calls, so one test judges either device -------------

    CHANNELS = 1  # firmware/boards/stm32f405/board.h BOARD_CHANNELS of the sim build
    FALLBACK_SERIAL = b"QEMU-F405-FW"

    @property
    def path(self) -> str:
        return self.port

    def start_pty(self) -> str:
        """The host link's pty (the device is already running): as Emulator.start_pty."""
        return self.port

    def stop(self) -> None:
        self.close()

    @property
    def serial_number(self) -> str:
        """The serial number the firmware reports, as hex (Emulator.serial_number)."""
        return (self.serial or self.FALLBACK_SERIAL).hex().upper()

    @property
    def boot_id(self) -> int:
        return int(self.bench.device()["boot"])

    @property
    def protocol_version(self) -> int:
        return 3

    def pump_flow_ml_s(self) -> list[float]:
        """The flow each pump is driven at (ml/s), from the bench: Emulator.pump_flow_ml_s."""
        return [float(self.bench.read(ch)["flow_ml_s"]) for ch in range(self.CHANNELS)]

    def bringup_truth(self) -> dict:
        """Each plunger's true distance from home, each line's volume and each line's air
        (ml), as Emulator.bringup_truth, except that the SIM_PLANT has an air volume per line
        (a list) where the emulator has one for every line (a number)."""
        reads = [self.bench.read(ch) for ch in range(self.CHANNELS)]
        return {
            "air_ml": [float(r["air_ml"]) for r in reads],
            "plunger_ml": [float(r["plunger_ml"]) for r in reads],
            "line_volume_ml": [float(r["line_ml"]) for r in reads],
        }

    def stats(self) -> dict[str, int]:
        """The core's counters (Emulator.stats's names where they mean the same)."""
        d = self.bench.device()
        return {
            "frames_ok": int(d["chunks_ok"]),
            "frames_bad": int(d["chunks_bad"]),
            "commands_applied": int(d["applied"]),
            "commands_refused": int(d["refused"]),
            "samples_sent": int(d["samples"]),
            "watchdog_trips": int(d["trips"]),
            "skipped_periods": int(d["skipped"]),
        }

    def reset(self) -> None:
        """Reboot the MCU; returns once it runs again (Emulator.reset)."""
        self.system_reset()

    def cut(self, seconds: float) -> None:
        """The host link's cable cut for `seconds` (Emulator.cut), done by the firmware's
        board layer on the bench's word: bytes in are discarded, bytes out are lost."""
        if not 0 < seconds <= 600:
            raise config_error("seconds", "must be a number in (0, 600]")
        self.bench.request(f"cut {round(seconds * 1000)}")

    def system_reset(self) -> None:
        """Reset the MCU (QMP system_reset, as the reset button) and wait for it to boot."""
        self.drain_ptys()
        self.qmp.execute("system_reset")
        self.wait_booted()
        self._wait_link_connected()

    def freeze(self) -> None:
        """Stop the emulated CPU and its clocks (QMP stop): the device stands still."""
        self.qmp.execute("stop")

    def thaw(self) -> None:
        self.qmp.execute("cont")

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> None:
        for part in (self.bench, self.qmp):
            if part is not None:
                try:
                    part.close()
                except OSError:
                    pass
        self.bench = self.qmp = None
        for fd in self._keepers:
            os.close(fd)
        self._keepers = []
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Firmware:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _sources(root: Path) -> list[Path]:
    return [
        p
        for sub in ("core", "include", "boards")
        for p in (root / sub).rglob("*")
        if p.suffix in (".c", ".h", ".ld", ".mk")
    ] + [root / "Makefile", root / "core.mk"]


def ensure_built() -> Path:
    """firmware/build/sim/fw.elf, rebuilt by make when a source is newer. A lock file keeps
    parallel test workers from running make in the same build directory at once."""
    import fcntl

    root = firmware_dir()
    elf = root / "build" / "sim" / "fw.elf"
    lock_path = root / "build" / ".build.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if elf.is_file():
            elf_mtime = elf.stat().st_mtime
            if all(p.stat().st_mtime <= elf_mtime for p in _sources(root) if p.exists()):
                return elf
        return build("sim")
