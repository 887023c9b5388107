"""The figures and files that docs/calibration.md and the README quote are what the code gives:
the calibration's duration per robot, the two TOML formats, and the README script's numbers."""

import re
from pathlib import Path

import numpy as np
import pytest

import softforce as sf
from softforce import calibration as cal

ROOT = Path(__file__).resolve().parents[1]
CALIBRATION_MD = (ROOT / "docs" / "calibration.md").read_text()
README = (ROOT / "README.md").read_text()


def toml_blocks(text):
    return re.findall(r"```toml\n(.*?)```", text, flags=re.S)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["sfa", "see"])
def test_the_quoted_durations_are_the_procedure_s(robot, calibrated):
    _, elapsed = calibrated.calibration(robot)
    row = re.search(
        rf"`softforce calibrate --plant sim-{robot} [^|]*\| (\d+) s \((\d+) min\)", CALIBRATION_MD
    )
    assert row, f"docs/calibration.md has no duration row for sim-{robot}"
    assert int(row[1]) == round(elapsed), f"sim-{robot} takes {elapsed:.1f} s of robot time"
    assert int(row[2]) == round(elapsed / 60)
    readme = re.search(
        r"A calibration is (\d+) s of robot time on the SEE, (\d+) s on the SFA", README
    )
    assert readme and int(readme[1 if robot == "see" else 2]) == round(elapsed)


def test_the_calibration_example_is_a_real_sfa_calibration(tmp_path, calibrated):
    c, _ = calibrated.calibration("sfa")
    path = tmp_path / "c.toml"
    path.write_text(toml_blocks(CALIBRATION_MD)[1])
    shown = cal.Calibration.from_toml(path)
    for key in ("k_v", "p0", "d_v", "h", "offset_in_kpa", "slope_in", "offset_out_kpa"):
        np.testing.assert_allclose(getattr(shown, key), getattr(c, key), rtol=1e-9, err_msg=key)
    assert shown.a == pytest.approx(c.a, rel=1e-9)
    for key, value in shown.metadata.items():
        assert c.metadata[key] == value, key
    with pytest.raises(sf.ConfigError) as e:
        sf.ControllerConfig.from_toml(path)
    assert e.value.field == "compensation"  # the first of its sections a config lacks


def test_the_configuration_example_is_the_sfa_paper_config(tmp_path):
    path = tmp_path / "sfa.toml"
    path.write_text(toml_blocks(CALIBRATION_MD)[0])
    assert sf.ControllerConfig.from_toml(path) == sf.ControllerConfig.sfa_paper()
    full = sf.ControllerConfig.sfa_paper().to_toml(tmp_path / "full.toml").read_text()
    shown = [line for line in path.read_text().splitlines() if not line.startswith("# ...")]
    assert full.startswith("\n".join(shown)), "the example is not how to_toml starts"
    with pytest.raises(sf.ConfigError) as e:
        cal.Calibration.from_toml(path)
    assert e.value.field == "damping"


def test_the_readme_script_prints_what_the_readme_says():
    script = re.search(r"## A script\n\n```python\n(.*?)```", README, flags=re.S)[1]
    namespace: dict = {"print": lambda *args: None}
    exec(compile(script, "README.md", "exec"), namespace)
    tel = namespace["tel"]
    said = re.search(r"about `(\d\.\d\d)` N estimated against `(\d\.\d\d)` N true", README)
    assert said, "README: What the numbers mean quotes no figures"
    assert f"{tel['force_n'][-1][2]:.2f}" == said[1]
    assert f"{tel['force_true_n'][-1][2]:.2f}" == said[2]
    assert f"z = {said[1]} N" in CALIBRATION_MD and f"z = {said[2]} N" in CALIBRATION_MD
