"""The codes and field lists Python reads from sfa_core agree with what the loop produces."""

import numpy as np
import pytest

import softforce as sf
from softforce import _core
from softforce import telemetry as T


def test_config_fields_are_the_fields_the_core_converts():
    assert list(sf.config.FIELDS) == list(_core.paper_config("see"))
    for name, kind, shape, _unit, description in _core.CONFIG_FIELDS:
        assert sf.config.FIELDS[name] == (kind, description)
        assert (shape == "") == (kind in ("scalar", "int")), name


def test_telemetry_fields_units_and_scalars_match_a_running_loop(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.run_for(0.02)
        tel = ctl.telemetry()
    assert list(tel.dtype.names) == [name for name, *_ in _core.TELEMETRY_FIELDS]
    assert set(T.UNITS) == set(tel.dtype.names)
    for name in tel.dtype.names:
        assert (tel[name].ndim == 1) == (name in T._SCALARS), name
    assert T.MODES[int(tel["mode"][-1])] == "idle"


def test_flags_are_distinct_bits():
    bits = list(T.FLAGS.values())
    assert bits == [1 << i for i in range(len(bits))]
    assert (T.STALE, T.OVERRUN) == (T.FLAGS["STALE"], T.FLAGS["OVERRUN"])
    assert set(T.FLAG_MEANINGS) == set(T.FLAGS)


def test_h_from_geometry_is_the_core_geometry():
    h = np.asarray(_core.h_from_geometry([0.0, 120.0, 240.0], [30.0], "xyz"))
    np.testing.assert_allclose(h, sf.ControllerConfig.see_paper().h, atol=1e-12)
    with pytest.raises(sf.ConfigError) as info:
        _core.h_from_geometry([0.0], [95.0], "xyz")
    assert info.value.field == "incline_deg"


def test_telemetry_is_a_view_of_the_cores_rows_with_exact_integers(see_cfg):
    """telemetry() lays the record dtype over the rows the core handed over (no per-field
    copy): the array owns no data, its integer fields are exact int64 (the slots hold their
    bits), and t_s == tick / rate_hz holds to the bit."""
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        ctl.set_volume([3.0, 3.0, 3.0])
        ctl.run_for(2.0)
        tel = ctl.telemetry()
    assert not tel.flags.owndata and tel.base is not None
    assert tel.dtype.itemsize == 8 * (7 + 9 * 3 + 3 * 3 + 3)  # + torque_true_nm (x, y, z)
    assert tel["tick"].dtype == np.int64
    np.testing.assert_array_equal(tel["tick"], np.arange(len(tel)))
    np.testing.assert_array_equal(tel["t_s"], tel["tick"] / see_cfg.rate_hz)
    assert set(np.unique(tel["mode"])) <= {0, 1}  # idle, then the volume hold


def test_rows_of_another_width_are_refused():
    from softforce.telemetry import to_structured

    fields = [("t_s", 0, 1, "float"), ("tick", 1, 1, "int")]
    with pytest.raises(ValueError, match="do not fit"):
        to_structured(np.zeros((4, 3)), fields)


def test_every_core_error_survives_pickle_as_a_worker_process_sends_it():
    """A sweep's worker sends its errors back through a pipe: a `_core` exception named as
    module `_core` could not be pickled (`PicklingError`, the error itself lost). Each class
    is now `softforce._core.X`, and a ConfigError keeps its field and rule."""
    import pickle

    names = ["SoftforceError", "ConfigError", "ControllerError", "StoppedError"]
    names += ["RealtimeError", "SerialError", "RecordingError", "SensorError"]
    for name in names:
        cls = getattr(_core, name)
        assert cls.__module__ == "softforce._core", cls
        again = pickle.loads(pickle.dumps(cls("why")))
        assert type(again) is cls and again.args == ("why",)
    with pytest.raises(sf.ConfigError) as refused:
        sf.SimPlant("sfa", seed=0, variation=5.0)
    again = pickle.loads(pickle.dumps(refused.value))
    assert (again.field, again.rule) == (refused.value.field, refused.value.rule)
    assert again.field == "variation" and "0.5" in again.rule
