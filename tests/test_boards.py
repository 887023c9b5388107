"""More than one pump board: one SerialPlant over two emulated boards on two pty pairs.

Channels map to boards in order; each board has its own link supervision; any board's fault
stops every pump. The emulated pumps are the judge (`Emulator.pump_flow_ml_s()`), and waits are
on conditions with stated bounds.
"""

from __future__ import annotations

import numpy as np
import pytest
from waiting import wait_for

import softforce as sf

pytestmark = pytest.mark.wallclock


def two_sfa_config() -> sf.ControllerConfig:
    """The paper's SFA law on two actuators that push one axis together (n = 2, m = 1)."""
    d = sf.ControllerConfig.sfa_paper().to_dict()
    two = lambda v: [v[0], v[0]]  # noqa: E731
    d.update(
        k_v=[[d["k_v"][0][0], 0.0], [0.0, d["k_v"][0][0]]],
        d_v=[[d["d_v"][0][0], 0.0], [0.0, d["d_v"][0][0]]],
        p0=two(d["p0"]),
        h=[[1.0, 1.0]],
        g_p=two(d["g_p"]),
        g_i=two(d["g_i"]),
        g_d=two(d["g_d"]),
    )
    return sf.ControllerConfig(**d)


@pytest.fixture
def boards():
    # two boards, so two serial numbers (one plant refuses two boards that share one)
    emus = [sf.Emulator(sf.SimPlant.sfa(seed=k), serial=f"{k:024X}") for k in (1, 2)]
    paths = [e.start_pty() for e in emus]
    try:
        yield emus, paths
    finally:
        for e in emus:
            e.stop()


def flows(emus) -> list[float]:
    return [float(e.pump_flow_ml_s()[0]) for e in emus]


@pytest.mark.parametrize("clocking", ["host", "free"])
def test_two_boards_one_plant_any_fault_stops_all_and_clear_fault_reconnects_both(boards, clocking):
    emus, paths = boards
    plant = sf.SerialPlant(paths, channels=[1, 1], clocking=clocking)
    assert plant.boards == [(paths[0], 1), (paths[1], 1)]
    assert plant.channels == 2 and plant.clocking == clocking
    assert [h["channels"] for h in plant.hello()["boards"]] == [1, 1]
    with sf.Controller(two_sfa_config(), plant, clock="realtime") as ctl:
        # channel 0 is board 0's pump, channel 1 board 1's
        ctl.set_volume([3.0, 1.0])
        moved = wait_for(lambda: (v := ctl.telemetry()["volume_ml"]).size and v[-1, 0] > 1.5, 3.0)
        assert moved is not None and ctl.fault is None, (ctl.fault, ctl.stats())
        tel = ctl.telemetry()
        # a board's own volume reaches the plant's channel (within the link's delay)
        assert wait_for(lambda: abs(ctl.telemetry()["volume_ml"][-1:, 1].sum() - 1.0) < 0.2, 3.0)
        # board 1 reboots: device_reset, and board 0's pump stops too
        ctl.set_volume([4.5, 2.5])
        assert wait_for(lambda: min(flows(emus)) != 0.0 or max(flows(emus)) > 0.0, 1.0)
        emus[1].reset()
        assert wait_for(lambda: ctl.fault is not None, 1.0) is not None
        assert ctl.fault == "device_reset"
        assert wait_for(lambda: flows(emus) == [0.0, 0.0], 0.5) is not None, flows(emus)
        tel = ctl.telemetry()
        faulted = np.flatnonzero(tel["fault"] != 0)
        assert np.all(tel["flow_cmd_ml_s"][faulted[0] :] == 0.0), "zero flow on both channels"
        # clear_fault reconnects every board; board 1's counters restarted, so volume hold
        # waits for zero_volumes (protocol v3 identity); then both move again
        ctl.clear_fault()
        assert ctl.fault is None
        with pytest.raises(sf.ControllerError, match="untrusted"):
            ctl.set_volume([1.0, 1.0])
        ctl.zero_volumes()  # every board's counters: both fill to 1 ml from their new zero
        ctl.set_volume([1.0, 1.0])
        assert wait_for(lambda: min(flows(emus)) > 0.0, 2.0) is not None, flows(emus)
        # board 0's cable is cut: link_lost from the loop's own age check, both pumps stop
        emus[0].cut(1.0)
        assert wait_for(lambda: ctl.fault is not None, 1.0) is not None
        assert ctl.fault == "link_lost"
        assert wait_for(lambda: flows(emus)[1] == 0.0, 0.5) is not None, flows(emus)
    link = plant.link_stats()
    assert [b["samples"] > 0 for b in link["boards"]] == [True, True]


def test_board_counts_must_match_the_ports(boards):
    _, paths = boards
    with pytest.raises(sf.ConfigError, match="channels.*one channel count per port"):
        sf.SerialPlant(paths, channels=[1])
    with pytest.raises(sf.ConfigError, match="k_v"):
        plant = sf.SerialPlant(paths, channels=[1, 1])
        with sf.Controller(sf.ControllerConfig.sfa_paper(), plant, clock="realtime"):
            pass
