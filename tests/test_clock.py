"""The virtual clock's accounting and determinism."""

import numpy as np
import pytest

import softforce as sf


@pytest.mark.parametrize("rate_hz", [250.0, 1000.0])
def test_t_seconds_give_t_times_r_ticks_and_records(see_cfg, rate_hz):
    see_cfg.rate_hz = rate_hz
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([3.0] * 3)
        ctl.run_for(1.5)
        ctl.run_for(2.5)
        tel = ctl.telemetry()
        stats = ctl.stats()
    expected = round(4.0 * rate_hz)
    assert stats["ticks"] == expected
    assert len(tel) == expected
    assert stats["skipped"] == 0 and stats["telemetry_dropped"] == 0
    assert stats["elapsed_s"] * rate_hz == stats["ticks"] + stats["skipped"]
    np.testing.assert_array_equal(tel["tick"], np.arange(expected))
    np.testing.assert_array_equal(tel["t_s"], np.arange(expected) / rate_hz)
    np.testing.assert_allclose(np.diff(tel["t_s"]), 1.0 / rate_hz, rtol=1e-9)


def test_telemetry_is_everything_since_the_last_call(sfa_cfg):
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.run_for(1.0)
        first = ctl.telemetry()
        ctl.run_for(0.5)
        second = ctl.telemetry()
        third = ctl.telemetry()
    assert len(first) == 250 and len(second) == 125 and len(third) == 0
    assert second["tick"][0] == first["tick"][-1] + 1


def run_script(seed):
    with sf.Controller(sf.ControllerConfig.see_paper(), sf.SimPlant.see(seed=seed)) as ctl:
        ctl.set_volume([3.0] * 3)
        ctl.run_for(2.0)
        ctl.sim.clamp()
        ctl.set_force([1.0, 0.0, 5.0])
        ctl.run_for(2.0)
        return ctl.telemetry()


def test_same_seed_same_telemetry_bit_for_bit():
    a, b = run_script(7), run_script(7)
    assert a.tobytes() == b.tobytes()


def test_different_seed_different_noise():
    a, b = run_script(7), run_script(8)
    assert not np.array_equal(a["pressure_raw_kpa"], b["pressure_raw_kpa"])


def test_a_long_run_loses_no_record(sfa_cfg):
    """More records than the ring holds: the virtual clock waits for the reader, never drops."""
    sfa_cfg.telemetry_capacity = 64
    with sf.Controller(sfa_cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.run_for(10.0)
        tel = ctl.telemetry()
        assert ctl.stats()["telemetry_dropped"] == 0
    assert len(tel) == 2500
