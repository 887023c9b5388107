"""The lab's reference force/torque sensor: the Net F/T client (`sf.NetFT`) against the RDT
device emulator (`Emulator.serve_netft`: the device side of ATI's documented protocol over
real UDP sockets on 127.0.0.1, its force the emulated robot's simulated force sensor), and the
serial plant with it as the reference, over a real pty pair with the pump emulator.

Judged against the emulator's bench (`Emulator.force_true_n()`, the simulated true force) and
its own counts of what it dropped and reordered, never against the client's output. Waits are
polls with stated bounds (`waiting.wait_for`)."""

import json
import os
import re
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from waiting import stays, wait_for

import softforce as sf
from softforce import calibration as cal
from softforce.experiments import protocols

LINK_PATIENT = 62  # periods (248 ms, the longest link timeout): not about the pump link
LEVER_M = np.array([0.01, 0.0, 0.02])  # the emulator's default load point (torque = r x F)


@pytest.fixture
def sfa_bench():
    """The emulated SFA on a pty and an emulated Net F/T on its bench: (emu, path, address)."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    path = emu.start_pty()
    address = emu.serve_netft()
    yield emu, path, address
    emu.stop()


def bench_force_is(emu, force):
    """Poll until the emulator's simulated sensor reads `force` (its axes), 2 s at most."""
    n = len(force)
    assert wait_for(lambda: np.array_equal(emu.force_true_n()[:n], force), 2.0) is not None, (
        f"the bench never read {force}: {emu.force_true_n()}"
    )


def sensor_reads(sensor, force, timeout_s=2.0):
    """Poll until the sensor's newest record has `force` (N, x y z); its record."""
    ok = wait_for(
        lambda: (s := sensor.latest()) is not None and np.array_equal(s["force_n"], force),
        timeout_s,
    )
    assert ok is not None, f"the sensor never read {force}: {sensor.latest()}"
    return sensor.latest()


def netft(emu, address, **options):
    """`sf.NetFT` on the emulator's box: its calibration read from its web server."""
    return sf.NetFT(address, http_port=emu.netft_http_port(), **options)


def sfa_controller(path, sensor=None):
    plant = sf.SerialPlant(path, channels=1, link_timeout_periods=LINK_PATIENT, force_sensor=sensor)
    return sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime")


# ------------------------------------------------------------------ the client and the emulator


@pytest.mark.wallclock
def test_values_and_scaling_are_exact_against_the_bench():
    """A SEE under an oblique load: the sensor reads the bench's force exactly at the
    configured counts per N, the torque lever x force to a count, and a client told the
    wrong counts per N reads the counts scaled by it (the scaling is the configuration's)."""
    emu = sf.Emulator(sf.SimPlant.see(seed=2))
    emu.start_pty()
    try:
        address = emu.serve_netft(counts_per_force=1000, counts_per_torque=100_000)
        load = np.array([1.0, -0.5, 3.0])
        emu.sim.set_load(load)
        bench_force_is(emu, load)
        with netft(emu, address, counts_per_force=1000, counts_per_torque=100_000) as sensor:
            rec = sensor_reads(sensor, emu.force_true_n()[:3])
            np.testing.assert_allclose(rec["torque_nm"], np.cross(LEVER_M, load), atol=0.5e-5)
            assert rec["status"] == 0 and rec["rdt_sequence"] >= 1
        with netft(emu, address, counts_per_force=2000, counts_per_torque=100_000) as wrong:
            sensor_reads(wrong, load / 2)
    finally:
        emu.stop()


@pytest.mark.wallclock
def test_an_sfa_reading_is_fz(sfa_bench):
    emu, _, address = sfa_bench
    emu.sim.set_load(2.5)
    bench_force_is(emu, [2.5])
    with netft(emu, address) as sensor:
        rec = sensor_reads(sensor, [0.0, 0.0, 2.5])
        np.testing.assert_allclose(rec["torque_nm"], [0.0, -0.025, 0.0], atol=1e-6)


@pytest.mark.wallclock
def test_loss_and_reordering_are_counted_exactly_as_the_emulator_did_them(sfa_bench):
    """A finite stream (RDT sample_count) at 2 kHz with 5 % dropped and 5 % swapped: the
    client's lost and reordered equal what the emulator dropped and reordered, and every
    record is accounted for once."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    emu.start_pty()
    try:
        address = emu.serve_netft(rate_hz=2000, loss=0.05, reorder=0.05, seed=7)
        count = 2000
        sensor = netft(emu, address, sample_count=count)
        done = wait_for(lambda: sensor.stats()["last_rdt_sequence"] == count, 10.0)
        assert done is not None, sensor.stats()
        s, e = sensor.stats(), emu.netft_stats()
        assert e["dropped"] > 30 and e["reordered"] > 30, e  # the aids did act
        assert s["lost"] == e["dropped"], (s, e)
        assert s["reordered"] == e["reordered"], (s, e)
        assert s["accepted"] == count - e["dropped"] - e["reordered"]
        assert s["packets"] == e["records_sent"] and s["bad_length"] == 0
        assert not e["streaming"]  # the finite stream ended by itself
        sensor.stop()
    finally:
        emu.stop()


@pytest.mark.wallclock
def test_stop_streaming_stops_it(sfa_bench):
    emu, _, address = sfa_bench
    sensor = netft(emu, address)
    assert emu.netft_stats()["streaming"]
    sensor.stop()
    assert sensor.stopped
    assert wait_for(lambda: not emu.netft_stats()["streaming"], 2.0) is not None
    sent = emu.netft_stats()["records_sent"]
    assert stays(lambda: emu.netft_stats()["records_sent"] == sent, 0.1)


@pytest.mark.wallclock
def test_the_status_word_is_surfaced(sfa_bench):
    emu, _, address = sfa_bench
    with netft(emu, address) as sensor:
        emu.netft_status(0x8000_0001)
        ok = wait_for(lambda: sensor.latest()["status"] == 0x8000_0001, 2.0)
        assert ok is not None, sensor.latest()
        s = sensor.stats()
        assert s["last_status"] == 0x8000_0001 and s["status_errors"] > 0


@pytest.mark.wallclock
def test_bad_addresses_and_a_silent_sensor_are_clear_errors():
    with pytest.raises(sf.ConfigError) as info:
        sf.NetFT("")
    assert info.value.field == "address"
    with pytest.raises(sf.ConfigError) as info:
        sf.NetFT("127.0.0.1:notaport")
    assert info.value.field == "address"
    with pytest.raises(sf.ConfigError) as info:
        sf.NetFT("127.0.0.1", counts_per_force=0)
    assert info.value.field == "counts_per_force"
    # nothing listens there: no record within the start timeout
    with pytest.raises(sf.SensorError, match="no RDT record within 200 ms"):
        sf.NetFT("127.0.0.1:9", 1e6, 1e6, start_timeout_ms=200)


@pytest.mark.wallclock
def test_emulator_options_are_checked(sfa_bench):
    emu, _, _ = sfa_bench
    with pytest.raises(sf.ControllerError, match="already serves"):
        emu.serve_netft()
    fresh = sf.Emulator(sf.SimPlant.sfa(seed=1))
    fresh.start_pty()
    try:
        with pytest.raises(sf.ConfigError) as info:
            fresh.serve_netft(loss=1.0)
        assert info.value.field == "loss"
    finally:
        fresh.stop()


# ------------------------------------------------------------------ the box's configuration

LBF_N = 0.45359237 * 9.80665  # one pound-force (N), exact
INCH_M = 0.0254


class ConfigPage:
    """A web server on 127.0.0.1 that serves `body` as /netftapi2.xml (`status` 200 or not):
    a box whose configuration page is whatever a test makes it. Real sockets, its own thread."""

    def __init__(self, body, status=200):
        import http.server
        import threading

        page = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (the stdlib's name)
                data = page.body.encode()
                self.send_response(page.status)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.body, self.status = body, status
        self.server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        # a short poll: close() waits at most this for the server's loop to see its shutdown
        self.thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self.thread.join()


GOOD_PAGE = (
    "<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000000</cfgcpt>"
    "<scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>"
)


@pytest.mark.wallclock
def test_a_box_in_lbf_reads_in_newtons(tmp_path):
    """A box configured in lbf and lbf-in (netftapi2.xml says so): 2 N on the SFA reads 2 N
    within one count (1e-6 lbf), the torque in N m within one count (1e-3 lbf-in), and
    stats() says the scaling came from the box, with its units."""
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    emu.start_pty()
    try:
        address = emu.serve_netft(
            counts_per_force=1e6, counts_per_torque=1e3, force_unit="lbf", torque_unit="lbf-in"
        )
        emu.sim.set_load(2.0)
        bench_force_is(emu, [2.0])
        with netft(emu, address) as sensor:
            ok = wait_for(lambda: abs(sensor.latest()["force_n"][2] - 2.0) < 1e-3, 2.0)
            assert ok is not None, sensor.latest()
            rec = sensor.latest()
            assert abs(rec["force_n"][2] - 2.0) <= LBF_N * 1e-6, rec
            torque = np.cross(LEVER_M, [0.0, 0.0, 2.0])
            np.testing.assert_allclose(rec["torque_nm"], torque, atol=LBF_N * INCH_M * 1e-3)
            s = sensor.stats()
            assert (s["force_unit"], s["torque_unit"]) == ("lbf", "lbf-in")
            assert s["counts_per_force_source"] == s["counts_per_torque_source"] == "netftapi2.xml"
            assert s["counts_per_n"] == pytest.approx(1e6 / LBF_N, rel=1e-12)
        assert emu.netft_stats()["http_pages"] == 1
    finally:
        emu.stop()


@pytest.mark.wallclock
@pytest.mark.parametrize(
    "body, status, field",
    [
        (GOOD_PAGE.replace("<cfgcpf>1000000</cfgcpf>", ""), 200, "cfgcpf"),
        (GOOD_PAGE.replace("<cfgcpt>1000000", "<cfgcpt>lots"), 200, "cfgcpt"),
        (GOOD_PAGE.replace(">N<", ">furlong<"), 200, "scfgfu"),
        (GOOD_PAGE.replace("N-m", "in-lb"), 200, "scfgtu"),
        ("<html>no such page</html>", 404, "netftapi2.xml"),
    ],
    ids=["no-cfgcpf", "cfgcpt-not-a-number", "unknown-force-unit", "unknown-torque-unit", "404"],
)
def test_a_bad_netftapi2_xml_is_a_sensor_error_naming_the_field(body, status, field):
    """A page that is missing a field, says an unknown unit or is not there: SensorError
    naming the field, before any stream is asked for; counts given as arguments override it."""
    page = ConfigPage(body, status)
    emu = sf.Emulator(sf.SimPlant.sfa(seed=1))
    emu.start_pty()
    try:
        address = emu.serve_netft()
        with pytest.raises(sf.SensorError, match=field):
            sf.NetFT(address, http_port=page.port)
        assert emu.netft_stats()["streams_started"] == 0
        # with both counts given the page is not read; with one, only the other half is
        with sf.NetFT(address, 1e6, 1e6, http_port=page.port) as sensor:
            assert sensor.stats()["counts_per_force_source"] == "argument"
        override = {"cfgcpf": "counts_per_force", "scfgfu": "counts_per_force"}.get(field)
        if override:
            with sf.NetFT(address, http_port=page.port, **{override: 1e6}) as sensor:
                s = sensor.stats()
                assert (s["counts_per_force_source"], s["counts_per_torque_source"]) == (
                    "argument",
                    "netftapi2.xml",
                )
    finally:
        emu.stop()
        page.close()


@pytest.mark.wallclock
def test_nothing_listening_for_http_is_a_sensor_error_saying_how_to_skip_it():
    page = ConfigPage(GOOD_PAGE)
    port = page.port
    page.close()  # nothing listens there now
    with pytest.raises(sf.SensorError, match="netftapi2.xml unreadable.*counts_per_force"):
        sf.NetFT("127.0.0.1:9", http_port=port, start_timeout_ms=200)


@pytest.mark.wallclock
def test_a_box_silent_for_2_s_is_reported_and_recovers_on_its_own(sfa_bench):
    """The box powered off for 2 s and on again (a reboot: it forgets the stream and counts
    from 1 again) under a running loop: `available` goes False within the 100 ms bound (plus
    a receive timeout and a 20 ms loop chunk), the reference is NaN while it is silent and
    never a fault, and within the back-off's 1 s cap of its return the client streams again
    on its own and the reference is the bench's load again."""
    emu, path, address = sfa_bench
    emu.sim.set_load(2.0)
    bench_force_is(emu, [2.0])
    sensor = netft(emu, address)
    with sfa_controller(path, sensor) as ctl:
        ctl.set_volume([3.0])
        ctl.run_for(0.5)
        assert sensor.available and sensor.stats()["silences"] == 0
        emu.netft_power(False)
        t_off = time.monotonic()
        while sensor.available:
            assert time.monotonic() - t_off < 1.0, sensor.stats()
            ctl.run_for(0.02)
        flip_s = time.monotonic() - t_off
        assert flip_s <= 0.1 + 0.02 + 0.02 + 0.1, flip_s  # bound, recv, chunk, a loaded host
        ctl.run_for(max(0.0, 2.0 - (time.monotonic() - t_off)))
        s = sensor.stats()
        assert not sensor.available and s["silent_s"] >= 1.9 and s["silences"] == 1, s
        assert s["restarts"] >= 4, s  # at once, +0.1, +0.3, +0.7, +1.5 s
        tel = ctl.telemetry()
        outage = tel["t_s"] >= tel["t_s"][-1] - 1.5
        assert np.isnan(tel["force_true_n"][outage, 0]).all()
        emu.netft_power(True)
        t_on = time.monotonic()
        while not sensor.available:
            assert time.monotonic() - t_on < 2.5, sensor.stats()
            ctl.run_for(0.02)
        back_s = time.monotonic() - t_on
        assert back_s <= 1.0 + 0.2, back_s  # the back-off's cap, plus a loaded host
        # the rebooted box's first records were taken, not rejected as late behind the
        # ~1500 of the old stream: the client's start request began a new sequence
        assert sensor.latest()["rdt_sequence"] < 200, sensor.latest()
        ctl.run_for(0.5)
        tel = ctl.telemetry()
        after = tel["t_s"] >= tel["t_s"][-1] - 0.3
        valid = np.isfinite(tel["force_true_n"][after, 0])
        assert valid.mean() > 0.9, sensor.stats()
        np.testing.assert_array_equal(tel["force_true_n"][after, 0][valid], 2.0)
        assert ctl.fault is None
    assert emu.netft_stats()["streams_started"] == 2


@pytest.mark.wallclock
def test_a_stream_taken_over_by_another_client_shows_as_silence(sfa_bench):
    """A second client's start request takes the box's stream (as a real box streams to the
    newest requester): the first client sees the silence (`available` False) and takes it
    back with its next start request, which the emulator counts as a takeover too."""
    import socket

    emu, _, address = sfa_bench
    host, port = address.rsplit(":", 1)
    with netft(emu, address) as sensor:
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            other.settimeout(1.0)
            other.sendto(bytes([0x12, 0x34, 0, 2, 0, 0, 0, 0]), (host, int(port)))
            assert len(other.recv(64)) == 36
            assert emu.netft_stats()["takeovers"] == 1
            assert wait_for(lambda: not sensor.available, 1.0) is not None
            assert wait_for(lambda: sensor.available, 2.0) is not None, sensor.stats()
            assert emu.netft_stats()["takeovers"] >= 2
            assert sensor.stats()["silences"] >= 1
        finally:
            other.close()


def serve_on_the_box_ports(emu, **options):
    """Serve the emulated Net F/T on a box's own ports, RDT 49152 and HTTP 80, at a random
    loopback address 127.x.y.z (tests in parallel, and other sessions on this machine, each
    get their own); the address. Port 80 needs root, as the suite runs."""
    rng = np.random.default_rng()
    for _ in range(20):
        host = "127.{}.{}.{}".format(*rng.integers(1, 255, size=3))
        try:
            return emu.serve_netft(49152, http_port=80, host=host, **options)
        except sf.SensorError as e:  # taken there (or not root: then every try fails)
            error = e
    raise AssertionError(f"no loopback address had ports 49152 and 80 free: {error}")


@pytest.mark.wallclock
def test_pynetft_discovers_streams_tares_and_stops_on_the_emulator():
    """pynetft, an independent client, with its default configuration (only the box's host
    given: HTTP port 80, RDT port 49152) against the emulated box: its discovery reads
    netftapi2.xml (the emulator's calibration and units), it streams the same force as
    sf.NetFT within one count, its tare zeroes the load on the box, and its stop ends the
    stream."""
    import pynetft

    emu = sf.Emulator(sf.SimPlant.see(seed=2))
    emu.start_pty()
    try:
        address = serve_on_the_box_ports(emu, counts_per_force=1000, counts_per_torque=100_000)
        host = address.rsplit(":", 1)[0]
        load = np.array([1.0, -0.5, 3.0])
        emu.sim.set_load(load)
        bench_force_is(emu, load)
        config = pynetft.Config(sensor_host=host)
        assert (config.http_port, config.rdt_port) == (80, 49152)  # its defaults, the box's
        with pynetft.Client(config) as client:
            assert client.wait_for_first_sample(2.0), client.health()
            cal_ = client.health().sensor_configuration.calibration
            assert (cal_.counts_per_force_unit, cal_.counts_per_torque_unit) == (1000, 100_000)
            assert (cal_.force_unit.value, cal_.torque_unit.value) == ("N", "N-m")
            theirs = np.array(client.latest_sample().force)
            np.testing.assert_allclose(theirs, load, atol=1 / 1000)
        assert wait_for(lambda: not emu.netft_stats()["streaming"], 2.0) is not None
        with sf.NetFT(host) as sensor:  # sf.NetFT's defaults are the box's ports too
            ours = sensor_reads(sensor, emu.force_true_n()[:3])["force_n"]
        assert np.abs(theirs - ours).max() <= 1 / 1000  # one count
        with pynetft.Client(config) as client:
            assert client.wait_for_first_sample(2.0)
            client.bias()
            ok = wait_for(lambda: np.allclose(client.latest_sample().force, 0.0), 2.0)
            assert ok is not None, client.latest_sample()
            assert emu.netft_stats()["biases"] == 1
        assert wait_for(lambda: not emu.netft_stats()["streaming"], 2.0) is not None
        assert emu.netft_stats()["http_pages"] == 3
    finally:
        emu.stop()


@pytest.mark.wallclock
def test_emulate_netft_options_are_usage_errors(tmp_path):
    """`softforce emulate --netft` with a unit the box does not have: exit 2 naming the
    option (in-process, over a pty pair of this test)."""
    from softforce.cli import main

    master, slave = os.openpty()
    try:
        argv = ["emulate", "--port", os.ttyname(slave), "--plant", "sim-sfa", "--netft"]
        assert main([*argv, "--netft-force-unit", "furlong"]) == 2
        assert main([*argv, "--netft-counts-per-torque", "0"]) == 2
        assert main([*argv, "--netft-host", "somewhere"]) == 2
    finally:
        os.close(master)
        os.close(slave)


# ------------------------------------------------------------------ on the serial plant


@pytest.mark.wallclock
def test_the_serial_plant_carries_the_reference_aligned_to_its_ticks(sfa_bench):
    """The SerialPlant with the Net F/T: force_true_n and torque_true_nm are the bench's load
    on (nearly) every tick, every tick's reference is accounted for once (used, stale or bad
    status), the sensor's stream belongs to the Controller (it stops with it), and a status
    word from the sensor makes the reference NaN, not a fault."""
    emu, path, address = sfa_bench
    emu.sim.set_load(2.0)
    bench_force_is(emu, [2.0])
    sensor = netft(emu, address)
    with sfa_controller(path, sensor) as ctl:
        assert ctl.has_force_sensor
        ctl.set_volume([3.0])
        ctl.run_for(1.0)
        tel = ctl.telemetry()
        valid = np.isfinite(tel["force_true_n"][:, 0])
        assert valid.mean() > 0.9, f"{valid.mean():.0%} valid; {sensor.stats()}"
        np.testing.assert_array_equal(tel["force_true_n"][valid, 0], 2.0)
        torque = tel["torque_true_nm"][valid]
        np.testing.assert_allclose(torque, np.tile([0.0, -0.02, 0.0], (len(torque), 1)), atol=1e-6)
        emu.netft_status(0x4)
        assert wait_for(lambda: sensor.stats()["status_reads"] > 0, 2.0) is not None
        ctl.run_for(0.2)
        assert ctl.fault is None
        assert np.isnan(ctl.telemetry()["force_true_n"][-1, 0])
        emu.netft_status(0)
    assert sensor.stopped and not sensor.available
    assert wait_for(lambda: not emu.netft_stats()["streaming"], 2.0) is not None
    s = sensor.stats()
    ticks = ctl.stats()["ticks"]
    assert s["aligned_reads"] + s["stale_reads"] + s["status_reads"] == ticks, (s, ticks)
    assert s["align_max_us"] <= 1000 * sensor._core.staleness_ms


@pytest.mark.wallclock
def test_calibration_load_steps_on_the_serial_plant_use_the_netft(sfa_bench):
    """Calibration's load steps and force fit (fit_transmission, fit_mapping) on the serial
    SFA with the Net F/T as the reference, loads hung through the emulator's bench: the
    reference of each step is the simulated true load, and a is the plant's own (its
    linearised model) within 15 %."""
    emu, path, address = sfa_bench
    truth = sf.SimPlant.sfa(seed=1).linearised()
    with sfa_controller(path, netft(emu, address)) as ctl:
        steps = cal.load_steps(
            ctl,
            [[3.0], [3.2]],  # one 0.5 ml bin of the transmission fit: four samples in it
            [[1.0], [2.0]],
            settle_s=1.0,
            average_s=0.5,
            approach_s=0.5,
            environment=emu.sim,
        )
    np.testing.assert_allclose(steps.force_ref_n, [[1.0], [2.0], [1.0], [2.0]], atol=1e-6)
    force = cal.fit_force(steps, float(sf.ControllerConfig.sfa_paper().a))
    assert abs(force.a / truth["a"] - 1) < 0.15, f"a {force.a:.5f} vs {truth['a']:.5f} N/kPa"


@pytest.mark.wallclock
def test_a_whole_calibration_runs_on_the_serial_plant_against_the_netft(sfa_bench):
    """``calibrate`` end to end (stages 1-3, shortened: 6 sweep poses, two flows, four load
    steps) on the serial SFA with the Net F/T as the reference and the loads hung through the
    emulator's bench: K_V and a land within 15 % of the plant's own linearised model, and the
    load steps' references are the true loads. Then stage 5's clamped pushes on the same
    link: the clamped compliance it measures is positive and the fitted c within its range."""
    emu, path, address = sfa_bench
    truth = sf.SimPlant.sfa(seed=1).linearised()
    with sfa_controller(path, netft(emu, address)) as ctl:
        c = cal.calibrate(
            ctl,
            sweep_points=6,
            settle_s=2.0,
            flows_ml_s=(1.0, 2.0),
            flow_volume_ml=(2.5, 3.5),
            load_volumes_ml=[[3.0], [3.2]],
            loads_n=[[1.0], [2.0]],
            compensation=False,
            environment=emu.sim,
        )
        np.testing.assert_allclose(
            c.fits["steps"].force_ref_n, [[1.0], [2.0], [1.0], [2.0]], atol=1e-6
        )
        pushes = cal.procedures.clamped_pushes(
            ctl, levels_ml=(3.0,), settle_s=2.0, hold_s=1.0, average_s=0.5, environment=emu.sim
        )
        fit = cal.fits.fit_play_compliance(pushes, c.apply(sf.ControllerConfig.sfa_paper()))
    k_true = np.asarray(truth["k_v"])[0, 0]
    assert abs(c.k_v[0, 0] / k_true - 1) < 0.15, (c.k_v, k_true)
    assert abs(c.a / truth["a"] - 1) < 0.15, (c.a, truth["a"])
    assert c.d_v[0, 0] > 0
    assert np.all(fit.clamped_ml_kpa > 0)
    c = fit.compliance_ml_kpa
    assert np.all((0 <= c) & (c <= 1.2 * fit.clamped_ml_kpa)), (c, fit.clamped_ml_kpa)


@pytest.mark.wallclock
def test_static_sensing_runs_on_the_serial_plant_with_the_netft(sfa_bench):
    """The static-sensing experiment (paper Sec. III-A), shortened, on hardware's path: true
    force from the Net F/T equals the emulated load, and the estimate follows it."""
    emu, path, address = sfa_bench
    with sfa_controller(path, netft(emu, address)) as ctl:
        sens = protocols.static_sensing(
            ctl,
            inflations_pct=(60,),
            loads_n=(2.0, 4.0),
            settle_s=1.0,
            average_s=0.5,
            environment=emu.sim,
        )
    np.testing.assert_allclose(sens.true_n, [2.0, 4.0], atol=1e-6)
    assert np.all(sens.error_n < 1.5), f"estimates {sens.estimate_n} vs {sens.true_n}"


@pytest.mark.wallclock
def test_an_sfa_force_step_runs_on_the_serial_plant_against_the_netft(sfa_bench):
    """One step of the paper's protocol (Table II), shortened, over the serial link: the clamp
    through the emulator's bench, the error against the Net F/T; its true force at the end is
    the bench's simulated force (time-aligned: the same contact force, settled)."""
    emu, path, address = sfa_bench
    with sfa_controller(path, netft(emu, address)) as ctl:
        r = protocols.step_response(
            ctl, 60, [2.0], settle_s=1.0, hold_s=3.0, window_s=1.0, environment=emu.sim
        )
        bench_now = emu.force_true_n()[0]
    assert r.fault is None
    tail = r.telemetry["force_true_n"][-25:, 0]
    tail = tail[np.isfinite(tail)]
    assert tail.size > 0 and abs(tail[-1] - bench_now) < 0.05, (tail[-5:], bench_now)
    assert np.isfinite(r.error_mean_n[0]) and r.error_mean_n[0] < 1.0, r.error_mean_n


@pytest.mark.wallclock
def test_without_a_sensor_calibration_keeps_the_prompt_path(sfa_bench):
    """No Net F/T: the loads are asked for through `prompt` (answered here by hanging them
    on the emulator's bench) and the reference is the load as given; experiments refuse."""
    emu, path, _ = sfa_bench
    asked = []

    def prompt(text):
        asked.append(text)
        if m := re.match(r"hang ([-\d.]+) N", text):
            emu.sim.set_load(float(m.group(1)))
        elif text.startswith("remove every load"):
            emu.sim.release()
        else:
            raise AssertionError(f"unexpected prompt {text!r}")

    with sfa_controller(path) as ctl:
        assert not ctl.has_force_sensor
        steps = cal.load_steps(
            ctl,
            [[3.0]],
            [[1.0], [2.0]],
            settle_s=0.8,
            average_s=0.4,
            approach_s=0.3,
            prompt=prompt,
        )
        with pytest.raises(NotImplementedError, match="reference force sensor"):
            protocols.static_sensing(ctl, inflations_pct=(60,), loads_n=(2.0,))
        assert np.all(np.isnan(ctl.telemetry()["force_true_n"]))
    np.testing.assert_array_equal(steps.force_ref_n, [[1.0], [2.0]])
    assert [a.split(" N")[0] for a in asked if a.startswith("hang")] == ["hang 1.00", "hang 2.00"]
    assert sum(a.startswith("remove") for a in asked) == 2
    # the loads did act on the robot: the pressure rose under each
    assert np.all(steps.pressure_loaded_kpa > steps.pressure_unloaded_kpa)


# ------------------------------------------------------------------ the command line


@pytest.mark.wallclock
@pytest.mark.parametrize(
    "argv, option",
    [
        (["calibrate", "--plant", "sim-sfa", "--out", "x.toml", "--netft", "127.0.0.1"], "--netft"),
        (["experiment", "static", "--netft", "127.0.0.1"], "--netft"),
        (["experiment", "static", "--plant", "{pty}"], "--netft"),
        (["experiment", "sfa-steps", "--plant", "{pty}"], "--netft"),
        (
            [
                "experiment",
                "sfa-steps",
                "--plant",
                "{pty}",
                "--netft",
                "127.0.0.1",
                "--repeats",
                "2",
            ],
            "--repeats",
        ),
        (["experiment", "static", "--link-timeout-periods", "50"], "--link-timeout-periods"),
        (
            ["experiment", "sfa-steps", "--plant", "{pty}", "--netft", "127.0.0.1"]
            + ["--allow-faults"],
            "--allow-faults",
        ),
    ],
)
def test_the_cli_checks_netft_before_any_work(sfa_bench, capsys, tmp_path, argv, option):
    from softforce.cli import main

    _, path, _ = sfa_bench
    argv = [a.replace("{pty}", path).replace("x.toml", str(tmp_path / "x.toml")) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert option in err, err
    assert not (tmp_path / "x.toml").exists()


def answer_at_the_terminal(argv, answer, *, until=None, timeout_s=90.0):
    """Run `softforce ARGV` with its stdin and stdout on pipes: each prompt it prints (up to
    "press Enter") goes to `answer(prompt)`, which does it on the emulator's bench, then Enter
    is sent. With `until(stdout so far)` true, Ctrl-C is sent once and the run ends. Killed
    after `timeout_s`. Returns (exit status, stdout, stderr)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "softforce", *argv],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    seen, answered = b"", 0
    deadline = time.monotonic() + timeout_s
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if select.select([proc.stdout], [], [], 0.1)[0]:
                seen += os.read(proc.stdout.fileno(), 4096)
            text = seen.decode(errors="replace")
            if until is not None and until(text):
                proc.send_signal(signal.SIGINT)
                break
            for prompt in text.split("press Enter")[:-1][answered:]:
                answer(prompt)
                proc.stdin.write(b"\n")
                proc.stdin.flush()
                answered += 1
        rest, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, (seen + rest).decode(errors="replace"), err.decode()


@pytest.mark.wallclock
def test_the_quasi_static_experiment_runs_from_the_cli_on_a_serial_plant(sfa_bench, tmp_path):
    """`softforce experiment quasi-static --plant PTY --netft ADDRESS`: the loads are asked for
    at the terminal (answered here by hanging them on the emulator's bench), the true force of
    each pose is the Net F/T's, and it equals the load hung (the simulated true force)."""
    emu, path, address = sfa_bench
    out = tmp_path / "qs.json"
    argv = ["experiment", "quasi-static", "--plant", path, "--netft", address]
    argv += ["--netft-http-port", str(emu.netft_http_port())]
    # a patient link (as in every serial test not about the link: the emulator is a thread)
    argv += ["--points", "2", "--json", str(out), "--link-timeout-periods", str(LINK_PATIENT)]
    hung = []

    def answer(prompt):
        if m := re.search(r"hang ([-\d.]+) N on the tip, then $", prompt):
            hung.append(float(m.group(1)))
            emu.sim.set_load(hung[-1])
        elif re.search(r"remove every load from the tip, then $", prompt):
            emu.sim.release()
        else:
            raise AssertionError(f"unexpected prompt {prompt!r}")

    # bound: 2 poses x 2 holds of 3 s, with room for a loaded host
    status, text, err = answer_at_the_terminal(argv, answer)
    assert status == 0, (text[-3000:], err)
    rows = json.loads(out.read_text())["rows"]
    assert [r["load_n"] for r in rows] == hung and len(rows) == 2
    for r in rows:
        assert abs(r["true_n"] - r["load_n"]) < 1e-6, r


@pytest.mark.wallclock
def test_the_step_table_runs_from_the_cli_on_a_serial_plant_and_ctrl_c_keeps_its_steps(
    sfa_bench, tmp_path
):
    """`softforce experiment sfa-steps --plant PTY --netft ADDRESS`: each step asks for the tip
    to be released, then clamped (done here on the emulator's bench); the loop plays the
    demand and the error is against the Net F/T, whose force is the emulated robot's true
    force. Ctrl-C during the third step e-stops the pumps (exit 130) and keeps the two steps
    finished, each within 0.05 N of the same step on the same simulated robot run in-process
    (the wire adds its quantisation and a sample's delay; the robot and the law are the same)."""
    emu, path, address = sfa_bench
    out = tmp_path / "steps.json"
    argv = ["experiment", "sfa-steps", "--plant", path, "--netft", address, "--hold-s", "2.5"]
    argv += ["--netft-http-port", str(emu.netft_http_port())]
    argv += ["--json", str(out), "--link-timeout-periods", str(LINK_PATIENT)]
    asked = []

    def answer(prompt):
        if prompt.endswith("remove every load from the tip, then "):
            asked.append("release")
            emu.sim.release()
        elif prompt.endswith("clamp the tip where it is (through the force sensor), then "):
            asked.append("clamp")
            emu.sim.clamp()
        else:
            raise AssertionError(f"unexpected prompt {prompt!r}")

    def two_steps_done(text):
        return len(re.findall(r"SFA 50 %  f_d .* N: error", text)) == 2

    # bound: 2 steps of 2 s settle and 2.5 s hold, with room for a loaded host
    status, text, err = answer_at_the_terminal(argv, answer, until=two_steps_done)
    assert status == 130, (text[-3000:], err)
    assert asked[:4] == ["release", "clamp", "release", "clamp"], asked
    assert wait_for(lambda: not np.any(emu.pump_flow_ml_s()), 2.0) is not None
    result = json.loads(out.read_text())
    assert result["interrupted"] and result["faults"] == []
    done = [c for c in result["cells"] if c["trials_ok"]]
    assert [(c["inflation_pct"], c["demand_n"]) for c in done] == [(50, 0.0), (50, 2.0)], done
    ctl = sf.Controller(sf.ControllerConfig.sfa_paper(), sf.SimPlant.sfa(seed=1))
    with ctl:
        in_process = [protocols.step_response(ctl, 50, [f], hold_s=2.5) for f in (0.0, 2.0)]
    for c, r in zip(done, in_process, strict=True):
        assert abs(c["mean_error_n"] - r.error_mean_n[0]) < 0.05, (c, r.error_mean_n)


@pytest.mark.wallclock
def test_a_fault_on_real_pumps_stops_the_step_table_for_a_person(sfa_bench, tmp_path):
    """`softforce experiment sfa-steps` on a serial plant, the pump motor stalling when the
    second step clamps (STALL: device_fault): every fault on real pumps is a person's, so the
    table stops in that step with the fault latched, the pumps stopped, and exit 1 naming the
    fault and the step; the JSON keeps the first step and the faulted one. (The table used to
    clear the fault and ask for the next step's clamp.)"""
    emu, path, address = sfa_bench
    out = tmp_path / "steps.json"
    argv = ["experiment", "sfa-steps", "--plant", path, "--netft", address, "--hold-s", "2.5"]
    argv += ["--netft-http-port", str(emu.netft_http_port())]
    argv += ["--json", str(out), "--link-timeout-periods", str(LINK_PATIENT)]
    asked = []

    def answer(prompt):
        if prompt.endswith("remove every load from the tip, then "):
            asked.append("release")
            emu.sim.release()
        elif prompt.endswith("clamp the tip where it is (through the force sensor), then "):
            asked.append("clamp")
            emu.sim.clamp()
            if asked.count("clamp") == 2:
                emu.stall(0)
        else:
            raise AssertionError(f"unexpected prompt {prompt!r}")

    # bound: 2 steps of 2 s settle and 2.5 s hold, with room for a loaded host
    status, text, err = answer_at_the_terminal(argv, answer, timeout_s=60.0)
    assert status == 1, (text[-3000:], err)
    assert asked == ["release", "clamp", "release", "clamp"], asked
    assert "stopped: device_fault latched in the step SFA 50 % f_d 2 N" in err, err
    assert not np.any(emu.pump_flow_ml_s())
    result = json.loads(out.read_text())
    assert result["stopped_by_fault"] == {"fault": "device_fault", "step": "SFA 50 % f_d 2 N"}
    run = [(c["demand_n"], c["trials_faulted"]) for c in result["cells"]]
    assert run == [(0.0, 0), (2.0, 1)], run


@pytest.mark.parametrize(
    ("command", "said"),
    [
        ("experiment static --plant sim-sfa --netft-http-port 81", "needs a serial --plant"),
        ("calibrate --plant /dev/ttyS0 --out PORT --netft-http-port 81", "applies with --netft"),
        ("emulate --port PORT --netft-force-unit lbf", "applies with --netft"),
        ("emulate --port PORT --netft-http-port 8080", "applies with --netft"),
    ],
)
def test_a_netft_option_without_its_box_is_refused_naming_it(tmp_path, capsys, command, said):
    """--netft-http-port and the emulated box's --netft-* options do nothing without --netft:
    refused in one line naming the option (they were silently ignored)."""
    argv = [str(tmp_path / "link") if a == "PORT" else a for a in command.split()]
    from softforce.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    option = next(a for a in argv if a.startswith("--netft-"))
    assert f"error: {option}: " in err and said in err and err.count("\n") == 1, err
    assert not (tmp_path / "link").exists()
