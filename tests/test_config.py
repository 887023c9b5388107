"""Configuration: fields, TOML round trip, and refusal of bad values before the loop runs."""

import math

import numpy as np
import pytest

import softforce as sf


def test_paper_fields(see_cfg, sfa_cfg):
    assert see_cfg.rate_hz == 250.0 and see_cfg.ema_cutoff_hz == 100.0
    np.testing.assert_allclose(np.asarray(see_cfg.k_v)[1], [0.94, 48.64, 1.39])
    assert sfa_cfg.a == pytest.approx(1 / 48.5)
    assert list(sfa_cfg.g_p) == [1.97] and list(sfa_cfg.g_d) == [0.2]
    assert list(see_cfg.g_i) == [0.02] * 3
    assert see_cfg.n == 3 and see_cfg.m == 3 and sfa_cfg.n == 1


def test_toml_round_trip_is_exact(tmp_path, see_cfg):
    see_cfg.k_v = np.asarray(see_cfg.k_v) * (1 + 1e-13)  # digits that a sloppy writer loses
    see_cfg.a = 1 / 47.3
    path = see_cfg.to_toml(tmp_path / "see.toml")
    back = sf.ControllerConfig.from_toml(path)
    assert back == see_cfg
    assert back.to_dict() == see_cfg.to_dict()


def start(cfg):
    plant = sf.SimPlant.see(seed=1) if cfg.n == 3 else sf.SimPlant.sfa(seed=1)
    sf.Controller(cfg, plant).start().stop()


@pytest.mark.parametrize(
    "field, value, rule",
    [
        ("rate_hz", 0.0, "> 0"),
        ("rate_hz", -250.0, "> 0"),
        ("ema_cutoff_hz", math.nan, "finite"),
        ("k_v", [[1.0, 2.0], [3.0, 4.0]], "shape"),
        ("k_v", [[43.0, 1.0, 1.0], [1.0, math.nan, 1.0], [1.0, 1.0, 44.0]], "finite"),
        ("h", [[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 1.0]], "rank"),
        ("g_i", [0.02, 0.02], "length"),
        ("g_p", [1.97, -1.0, 1.97], ">= 0"),
        ("flow_limit_ml_s", -5.0, "> 0"),
        ("pressure_max_kpa", -1.0, "> 0"),
        ("pressure_min_kpa", -150.0, "vacuum"),
        ("volume_min_ml", -0.5, ">= 0"),
        ("a", 0.0, "> 0"),
    ],
)
def test_bad_config_is_refused_before_the_loop_runs(see_cfg, field, value, rule):
    setattr(see_cfg, field, value)
    plant = sf.SimPlant.see(seed=1)
    with pytest.raises(sf.ConfigError) as info:
        sf.Controller(see_cfg, plant).start()
    assert info.value.field == field
    assert rule in info.value.rule
    assert isinstance(info.value, ValueError)
    # The plant was not consumed: nothing ran.
    assert plant._core.available


def test_ragged_matrix_names_its_field(see_cfg):
    see_cfg.k_v = [[1.0, 2.0, 3.0], [1.0, 2.0]]
    with pytest.raises(sf.ConfigError) as info:
        see_cfg.validate()
    assert info.value.field == "k_v"


def test_unknown_field_is_refused():
    with pytest.raises(sf.ConfigError) as info:
        sf.ControllerConfig(kv=[[1.0]])
    assert info.value.field == "kv"


def test_config_and_plant_must_agree_on_n(sfa_cfg):
    with pytest.raises(sf.ConfigError, match="channels"):
        sf.Controller(sfa_cfg, sf.SimPlant.see(seed=1)).start()


def test_bad_setpoints_name_their_field(see_cfg):
    with sf.Controller(see_cfg, sf.SimPlant.see(seed=1)) as ctl:
        with pytest.raises(sf.ConfigError) as info:
            ctl.set_force([1.0, 2.0])
        assert info.value.field == "force_n"
        with pytest.raises(sf.ConfigError) as info:
            ctl.set_volume([3.0, 3.0, 9.0])
        assert info.value.field == "volume_ml"
        with pytest.raises(sf.ConfigError):
            ctl.run_for(float("nan"))


def test_a_plant_drives_one_controller(sfa_cfg):
    plant = sf.SimPlant.sfa(seed=1)
    with sf.Controller(sfa_cfg, plant):
        with pytest.raises(sf.ControllerError):
            sf.Controller(sfa_cfg, plant).start()


def test_sim_overrides_and_bad_parameters():
    plant = sf.SimPlant.sfa(seed=1, pump_lag_s=0.03)
    assert plant.params()["pump_lag_s"] == pytest.approx(0.03)
    with pytest.raises(sf.ConfigError) as info:
        sf.SimPlant.sfa(seed=1, pump_lag_s=-1.0)
    assert info.value.field == "pump_lag_s"
    with pytest.raises(sf.ConfigError):
        sf.SimPlant.sfa(seed=1, no_such_parameter=1.0)


def test_paper_by_name_is_the_named_preset():
    assert sf.ControllerConfig.paper("see").to_dict() == sf.ControllerConfig.see_paper().to_dict()
    assert sf.ControllerConfig.paper("sfa").n == 1
    with pytest.raises(sf.ConfigError):
        sf.ControllerConfig.paper("xyz")
