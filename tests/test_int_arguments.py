"""Every integer a user passes (a seed, a baudrate, a watchdog, a CPU) is checked in one place in
the binding: a bad one is a ConfigError naming the argument and its range, never pyo3's
OverflowError or TypeError, and it consumes nothing (the plant stays available)."""

import numpy as np
import pytest

import softforce as sf

U64 = "must be an integer in [0, 2^64)"
U32 = "must be an integer in [0, 2^32)"
U16 = "must be an integer in [0, 2^16)"

# (value, why it is refused)
BAD_SEEDS = [
    (-1, "negative"),
    (2**64, "past u64"),
    (10**40, "past i128 too"),
    (1.5, "a float"),
    (3.0, "a whole float is still a float"),
    ("3", "a string"),
    (None, "None is not the default"),
    (True, "a bool is a slip, not 1"),
    (np.float64(2.0), "a numpy float"),
]


def check(excinfo, field, rule):
    err = excinfo.value
    assert isinstance(err, sf.ConfigError), type(err)
    assert err.field == field, err
    assert err.rule.startswith(rule), err.rule
    assert "got " in err.rule, err.rule


@pytest.mark.parametrize(("seed", "why"), BAD_SEEDS, ids=[w for _, w in BAD_SEEDS])
@pytest.mark.parametrize(
    "make",
    [
        lambda s: sf.SimPlant.see(seed=s),
        lambda s: sf.SimPlant.sfa(seed=s),
        lambda s: sf.SimPlant("see", seed=s),
        lambda s: sf.SimPlant("sfa", s, 0.1),
    ],
    ids=["see", "sfa", "init", "positional"],
)
def test_a_bad_seed_is_a_config_error(make, seed, why):
    with pytest.raises(sf.ConfigError) as e:
        make(seed)
    check(e, "seed", U64)


@pytest.mark.parametrize(
    "seed", [0, 1, 2**64 - 1, np.uint64(2**64 - 1), np.int64(7), np.uint8(3)], ids=repr
)
def test_every_integer_in_range_is_a_seed(seed):
    plant = sf.SimPlant.see(seed=seed)
    assert plant.seed == int(seed) and type(plant.seed) is int


def test_equal_seeds_of_different_types_draw_the_same_plant():
    a = sf.SimPlant.see(seed=np.int64(5), variation=0.2).params()
    assert a == sf.SimPlant.see(seed=5, variation=0.2).params()
    assert a != sf.SimPlant.see(seed=6, variation=0.2).params()


# (keyword, value, rule): the serial plant's options, checked before the port is opened
BAD_SERIAL = [
    ("baudrate", -1, U32),
    ("baudrate", 2**32, U32),
    ("baudrate", 115200.0, U32),
    ("channels", -1, U64),
    ("channels", 2**64, U64),
    ("channels", "3", U64),
    ("watchdog_ms", -100, U16),
    ("watchdog_ms", 2**16, U16),
    ("watchdog_ms", True, U16),
    ("link_timeout_periods", -1, U32),
    ("link_timeout_periods", 2**32, U32),
]


@pytest.mark.wallclock
@pytest.mark.parametrize(("field", "value", "rule"), BAD_SERIAL, ids=lambda x: repr(x)[:12])
def test_a_bad_serial_option_is_a_config_error(field, value, rule):
    with pytest.raises(sf.ConfigError) as e:
        sf.SerialPlant("/dev/softforce-no-such-port", **{field: value})
    check(e, field, rule)


BAD_EMULATOR = [
    ("sample_rate_hz", -250, U16),
    ("sample_rate_hz", 2**16, U16),
    ("sample_rate_hz", 250.0, U16),
    ("watchdog_ms", -1, U16),
    ("watchdog_ms", 10**6, U16),
    ("corrupt_every_n_frames", -1, U32),
    ("corrupt_every_n_frames", 2**32, U32),
    ("corrupt_every_n_frames", "7", U32),
]


@pytest.mark.wallclock
@pytest.mark.parametrize(("field", "value", "rule"), BAD_EMULATOR, ids=lambda x: repr(x)[:12])
def test_a_bad_emulator_option_is_a_config_error_and_keeps_the_plant(field, value, rule):
    plant = sf.SimPlant.see(seed=1)
    with pytest.raises(sf.ConfigError) as e:
        sf.Emulator(plant, **{field: value})
    check(e, field, rule)
    assert plant._core.available, "a refused option consumed the plant"


@pytest.mark.wallclock
@pytest.mark.parametrize("baudrate", [-1, 2**32, 9600.5])
def test_a_bad_emulator_baudrate_is_a_config_error(baudrate):
    emulator = sf.Emulator(sf.SimPlant.see(seed=1))
    with pytest.raises(sf.ConfigError) as e:
        emulator.start("/dev/softforce-no-such-port", baudrate)
    check(e, "baudrate", U32)
    assert not emulator.running


@pytest.mark.wallclock
@pytest.mark.parametrize(
    ("channel", "rule"),
    [
        (1.0, "must be an integer in [-2^63, 2^63)"),
        (2**63, "must be an integer in [-2^63, 2^63)"),
        (-1, "must be in 0..3"),  # an integer out of the robot's range: the bench says which
        (3, "must be in 0..3"),
    ],
)
def test_a_bad_stall_channel_is_a_config_error(channel, rule):
    with sf.Emulator(sf.SimPlant.see(seed=1)) as emulator:
        emulator.start_pty()
        with pytest.raises(sf.ConfigError) as e:
            emulator.stall(channel)
        assert e.value.field == "channel" and e.value.rule.startswith(rule), e.value.rule


BAD_REALTIME = [
    ("fifo_priority", -1, "must be an integer in [0, 99]"),
    ("fifo_priority", 100, "must be an integer in [0, 99]"),
    ("fifo_priority", 80.5, "must be an integer in [0, 99]"),
    ("cpu", -1, U64),
    ("cpu", 2**64, U64),
    ("cpu", 0.0, U64),
]


@pytest.mark.wallclock
@pytest.mark.parametrize(("field", "value", "rule"), BAD_REALTIME, ids=lambda x: repr(x)[:12])
def test_a_bad_realtime_option_is_a_config_error_and_keeps_the_plant(field, value, rule):
    plant = sf.SimPlant.see(seed=1)
    ctl = sf.Controller(sf.ControllerConfig.see_paper(), plant, clock="realtime", **{field: value})
    with pytest.raises(sf.ConfigError) as e:
        ctl.start()
    check(e, field, rule)
    assert plant._core.available, "a refused option consumed the plant"
