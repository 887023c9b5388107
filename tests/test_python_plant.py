"""A robot model written in Python in the loop (``sf.PythonPlant``): its interface, its faults,
its refusals, and the example model calibrated and run through an experiment against its own
true force (docs/models.md)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_for

import softforce as sf
from softforce import _core
from softforce.calibration import Calibration
from softforce.calibration.procedures import calibrate
from softforce.calibration.stages import STAGES
from softforce.cli import main
from softforce.experiments.protocols import sfa_table, static_sensing
from softforce.models import ModelSpec
from softforce.telemetry import FAULTS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ModelSpec(str(ROOT / "examples" / "sfa_model.py"), "SfaModel")
PLANT_ERROR = {name: code for code, name in FAULTS.items()}["plant_error"]


class Spring:
    """The smallest model: a pump into a chamber whose pressure rises 44 kPa per ml, with a
    clamp, a release and a load that change nothing but what the sensor reads."""

    def __init__(self) -> None:
        self.volume_ml = 0.0
        self.force_n = 0.0
        self.writes = 0

    def read(self) -> dict:
        return {
            "pressure_kpa": [44.0 * self.volume_ml],
            "volume_ml": [self.volume_ml],
            "force_true_n": [self.force_n],
        }

    def write(self, flow_ml_s, dt_s) -> None:
        self.writes += 1
        self.volume_ml += flow_ml_s[0] * dt_s

    def clamp(self) -> None:
        pass

    def release(self) -> None:
        self.force_n = 0.0

    def set_load(self, force_n: float) -> None:
        self.force_n = force_n


class NoClamp(Spring):
    clamp = None  # type: ignore[assignment]  # not callable: the model has no clamp()


class Raises(Spring):
    """Raises in its 100th write()."""

    def write(self, flow_ml_s, dt_s) -> None:
        if self.writes == 99:
            self.writes += 1
            raise ZeroDivisionError("the model divided by zero")
        super().write(flow_ml_s, dt_s)


class Reads(Spring):
    """read() returns ``bad`` from its ``after``-th call on."""

    def __init__(self, bad: dict, after: int = 0) -> None:
        super().__init__()
        self.bad, self.after, self.reads = bad, after, 0

    def read(self) -> dict:
        self.reads += 1
        return self.bad if self.reads > self.after else super().read()


# ------------------------------------------------------------------------- the interface


def test_the_loop_drives_a_python_model_and_reports_its_reference_sensor(sfa_cfg):
    model = Spring()
    plant = sf.PythonPlant(model)
    assert (plant.channels, plant.axes, plant.error) == (1, 1, None)
    with sf.Controller(sfa_cfg, plant) as ctl:
        ctl.set_volume([2.0])
        ctl.run_for(4.0)
        ctl.sim.set_load(1.5)
        ctl.run_for(0.1)
        tel = ctl.telemetry()
        assert ctl.fault is None and ctl.has_force_sensor
    assert not plant.available  # consumed by the controller
    # every tick called write() once with the loop's period, and the volume hold reached 2 ml
    assert model.writes == len(tel) == 1025
    assert model.volume_ml == pytest.approx(2.0, abs=0.01)
    assert tel["volume_ml"][-1, 0] == pytest.approx(model.volume_ml, abs=1e-3)
    assert tel["force_true_n"][-1, 0] == 1.5  # the model's load, through set_load's float


def test_a_model_lacking_clamp_is_refused_by_calibration_and_the_experiments(sfa_cfg):
    with sf.Controller(sfa_cfg, sf.PythonPlant(NoClamp())) as ctl:
        with pytest.raises(sf.ConfigError) as e:
            calibrate(ctl)
        assert e.value.field == "model"
        assert str(e.value) == (
            "model: calibration needs the model's clamp(), release(), set_load(); NoClamp has "
            "no clamp()"
        )
        with pytest.raises(sf.ConfigError, match="static_sensing needs .* NoClamp has no clamp"):
            static_sensing(ctl)
        with pytest.raises(sf.ConfigError, match="NoClamp has no clamp"):
            ctl.sim.clamp()
        assert ctl.stats()["ticks"] == 0  # refused before any motion


def test_the_cli_refuses_a_model_lacking_clamp_in_one_line(tmp_path, capsys):
    path = tmp_path / "noclamp.py"
    path.write_text(
        "class NoClamp:\n"
        "    def read(self):\n"
        "        return {'pressure_kpa': [0.0], 'volume_ml': [0.0]}\n"
        "    def write(self, flow_ml_s, dt_s):\n"
        "        pass\n"
        "    def release(self):\n"
        "        pass\n"
        "    def set_load(self, force_n):\n"
        "        pass\n"
    )
    code = main(["calibrate", "--plant", f"python:{path}:NoClamp", "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and not (tmp_path / "c").exists()
    assert err.strip().splitlines() == [
        "softforce calibrate: error: --plant: calibration needs the model's clamp(), release(), "
        "set_load(); NoClamp has no clamp()"
    ]
    code = main(["experiment", "static", "--plant", f"python:{path}:Missing"])
    assert code == 2 and f"{path} has no class Missing" in capsys.readouterr().err
    # with a clamp, its read() still gives no force_true_n: the experiments measure against it
    blind = tmp_path / "blind.py"
    blind.write_text(path.read_text() + "    def clamp(self):\n        pass\n")
    code = main(["experiment", "static", "--plant", f"python:{blind}:NoClamp"])
    assert code == 2 and "read() gives no force_true_n" in capsys.readouterr().err


# ------------------------------------------------------------------------------- faults


def test_an_exception_in_write_faults_the_loop_and_keeps_the_telemetry(sfa_cfg):
    model = Raises()
    plant = sf.PythonPlant(model)
    with sf.Controller(sfa_cfg, plant) as ctl:
        ctl.set_flow([1.0])
        ctl.run_for(1.0)
        tel = ctl.telemetry()
        assert ctl.fault == "plant_error"
        assert ctl.fault_reason == plant.error
        ctl.clear_fault()  # a spent model: it latches again at once
        ctl.run_for(0.1)
        assert ctl.fault == "plant_error"
    assert plant.error == "Raises.write() raised ZeroDivisionError: the model divided by zero"
    assert isinstance(plant.exception, ZeroDivisionError)
    # every tick recorded, the fault from the tick after the exception on, with zero flow;
    # the model is never called again
    assert len(tel) == 250 and model.writes == 100
    assert np.all(tel["fault"][:100] == 0) and np.all(tel["fault"][100:] == PLANT_ERROR)
    assert np.all(tel["flow_cmd_ml_s"][100:] == 0.0)
    assert tel["volume_ml"][-1, 0] == pytest.approx(99 * 0.004, abs=1e-9)


def test_the_real_time_clock_refuses_a_python_plant(sfa_cfg):
    """Through the core's Loop: the fast tier's guard refuses any real-time Controller
    before it would reach the core."""
    plant = sf.PythonPlant(Spring())
    with pytest.raises(sf.ConfigError) as e:
        _core.Loop(sfa_cfg.to_dict(), plant._core, "realtime")
    assert e.value.field == "clock" and "virtual clock only" in e.value.rule
    assert plant.available  # refused before it was taken


@pytest.mark.parametrize("kind", ["PythonPlant", "SimPlant"])
def test_a_plant_drives_one_controller_and_a_second_is_refused_naming_it(sfa_cfg, kind):
    plant = sf.PythonPlant(Spring()) if kind == "PythonPlant" else sf.SimPlant.sfa(seed=1)
    with sf.Controller(sfa_cfg, plant) as ctl:
        ctl.run_for(0.1)
    with pytest.raises(sf.ControllerError, match=f"this {kind} already drives a Controller"):
        sf.Controller(sfa_cfg, plant).start()


GOOD = {"pressure_kpa": [1.0], "volume_ml": [0.0], "force_true_n": [0.0]}


@pytest.mark.parametrize(
    ("bad", "key"),
    [
        ({"volume_ml": [0.0]}, "pressure_kpa"),
        ({"pressure_kpa": [1.0]}, "volume_ml"),
        ({**GOOD, "volume_ml": [0.0, 1.0]}, "volume_ml"),
        ({**GOOD, "pressure_kpa": [math.nan]}, "pressure_kpa"),
        ({**GOOD, "volume_ml": ["a"]}, "volume_ml"),
        ({**GOOD, "force_n": [0.0]}, "force_n"),
        ({**GOOD, "force_true_n": [0.0] * 7}, "force_true_n"),
        ({**GOOD, "extension_true_mm": [math.inf]}, "extension_true_mm"),
    ],
)
def test_a_malformed_read_is_refused_naming_the_key(sfa_cfg, bad, key):
    with pytest.raises(sf.ConfigError) as e:
        sf.PythonPlant(Reads(bad))
    assert e.value.field == key and e.value.rule.startswith("Reads.read(): ")
    # the same reading in the loop, after 10 good ones: the fault, the key in the message
    plant = sf.PythonPlant(Reads(bad, after=10))
    with sf.Controller(sfa_cfg, plant) as ctl:
        ctl.run_for(0.1)
        assert ctl.fault == "plant_error"
        assert len(ctl.telemetry()) == 25
    assert plant.error.startswith(f"Reads.read(): {key}: ")


def test_force_axes_that_are_not_the_configs_are_refused_before_the_plant_is_taken(sfa_cfg):
    plant = sf.PythonPlant(Reads({**GOOD, "force_true_n": [0.0, 0.0, 1.0]}))
    assert plant.axes == 3
    with pytest.raises(sf.ConfigError, match="3 force axes; the configuration has m = 1"):
        sf.Controller(sfa_cfg, plant).start()
    assert plant.available
    # and a model whose reference changes its number of axes mid-run faults
    changing = sf.PythonPlant(Reads({**GOOD, "force_true_n": [0.0, 1.0]}, after=3))
    with sf.Controller(sfa_cfg, changing) as ctl:
        ctl.run_for(0.1)
        assert ctl.fault == "plant_error"
    assert changing.error.startswith("Reads.read(): force_true_n: read() gave 2 values")


def test_a_read_that_is_no_dict_is_refused():
    class NotADict(Spring):
        def read(self):
            return [1.0, 0.0]

    with pytest.raises(sf.ConfigError, match="must return a dict .* got list"):
        sf.PythonPlant(NotADict())
    with pytest.raises(sf.ConfigError, match="has no write"):
        sf.PythonPlant(type("ReadOnly", (), {"read": lambda self: GOOD})())


# --------------------------------------------------------------- the example, calibrated


@pytest.fixture(scope="module")
def example_calibration(tmp_path_factory):
    """The example model calibrated once for the module: stages 1-3 (what the paper's
    estimator uses) with a shorter sweep than the CLI's, about 330 s of robot time."""
    cfg = sf.ControllerConfig.paper("sfa")
    with sf.Controller(cfg, EXAMPLE.build(seed=1)) as ctl:
        cal = calibrate(ctl, sweep_points=10, settle_s=10.0, seed=1, compensation=False)
    path = tmp_path_factory.mktemp("model") / "cal.toml"
    cal.to_toml(path)
    return cal, path


@pytest.mark.slow
def test_the_example_model_calibrated_controls_force_against_its_own_true_force(
    example_calibration,
):
    cal, _ = example_calibration
    cfg = cal.apply(sf.ControllerConfig.paper("sfa"))
    plant = EXAMPLE.build(seed=2)
    with sf.Controller(cfg, plant) as ctl:
        steps = sfa_table(ctl, inflations_pct=(60, 80), demands_n=(2.0, 6.0))
        # the last step (80 %, 6 N) ends clamped: the model's own contact force, read from the
        # model object itself, is near the demand
        assert plant.model.contact_force_n() == pytest.approx(6.0, abs=1.2)
    errors = [float(r.error_mean_n[0]) for r in steps]
    assert len(errors) == 4 and not any(r.fault for r in steps)
    # judged against the model's true force, not the estimate (paper, Table II: 0.47 N)
    assert max(errors) < 1.2 and np.mean(errors) < 0.9


@pytest.mark.slow
def test_both_estimators_run_on_the_example_model_and_compensated_is_closer_to_its_force():
    """Issue 25: both estimators run on a Python model unchanged. One whole calibration
    (the compensation's tables too, shortened) of the example model, then the same sfa-steps
    cells with the paper's estimator and the compensated one: each judged against the model's
    own true force, the compensated below the paper's (docs/models.md: 0.66 N and 0.14 N)."""
    base = sf.ControllerConfig.paper("sfa")
    with sf.Controller(base, EXAMPLE.build(seed=1)) as ctl:
        cal = calibrate(
            ctl,
            sweep_points=10,
            settle_s=10.0,
            seed=1,
            compensation_points=8,
            compensation_settle_s=10.0,
        )
    means = {}
    for estimator in ("paper", "compensated"):
        cfg = cal.apply(base)
        cfg.estimator = estimator
        with sf.Controller(cfg, EXAMPLE.build(seed=2)) as ctl:
            steps = sfa_table(ctl, inflations_pct=(60, 80), demands_n=(2.0, 6.0))
        assert len(steps) == 4 and not any(r.fault for r in steps), estimator
        means[estimator] = float(np.mean([r.error_mean_n[0] for r in steps]))
    assert means["paper"] < 0.9, means
    assert means["compensated"] < 0.5 and means["compensated"] < 0.6 * means["paper"], means


@pytest.mark.slow
def test_the_example_model_runs_through_softforce_experiment(example_calibration, tmp_path):
    import json

    _, cal_path = example_calibration
    out = tmp_path / "static.json"
    code = main(
        [
            "experiment",
            "static",
            "--plant",
            EXAMPLE.text,
            "--calibration",
            str(cal_path),
            "--json",
            str(out),
            "--quiet",
        ]
    )
    data = json.loads(out.read_text())
    assert code == 0 and data["faults"] == []
    rows = data["rows"]
    assert len(rows) == 18 and all(r["true_n"] == r["load_n"] for r in rows)
    assert data["overall_error_n"]["mean"] < 1.0


# ------------------------------------------------------------------------------- sweeps


def test_a_sweep_refuses_a_variation_of_a_python_model(capsys):
    from softforce.sweep import run_one

    with pytest.raises(sf.ConfigError) as e:
        run_one("static", 1, variation=0.1, model=EXAMPLE.text)
    assert e.value.field == "variation"
    code = main(["sweep", "static", "--plants", "2", "--variation", "0.1", "--model", EXAMPLE.text])
    assert code == 2 and "--variation: draws the built-in simulator" in capsys.readouterr().err


@pytest.mark.wallclock  # worker processes
def test_no_sweep_output_may_replace_the_model_file(tmp_path, capsys):
    """The model's file is the sweep's input, as --calibration is an experiment's: `--json`
    naming it is refused before any robot runs, and the file is left as it was (it was
    replaced by the sweep's JSON)."""
    model = tmp_path / "model.py"
    model.write_text((ROOT / "examples" / "sfa_model.py").read_text())
    before = model.read_bytes()
    spec = f"python:{model}:SfaModel"
    for option in ("--json",):  # a --plot must end .png, .svg, ...: never a .py
        argv = ["sweep", "static", "--plants", "1", "--variation", "0", "--model", spec]
        code = main([*argv, option, str(model)])
        assert code == 2
        err = capsys.readouterr().err
        assert option in err and "--model" in err and err.count("\n") == 1, err
        assert model.read_bytes() == before


@pytest.mark.parametrize(
    "argv",
    [
        ["calibrate", "--out", "MODEL"],
        ["calibrate", "--out", "c.toml", "--json", "MODEL"],
        ["calibrate", "--out", "c.toml", "--record", "MODEL"],
        ["experiment", "static", "--json", "MODEL"],
        ["experiment", "static", "--record", "MODEL"],
    ],
    ids=["calibrate-out", "calibrate-json", "calibrate-record", "experiment-json", "record"],
)
def test_no_output_of_calibrate_or_experiment_may_replace_the_model_file(tmp_path, capsys, argv):
    """The model's file is an input of --plant python:...: an output naming it is refused in
    one line before anything runs, and the file is left as it was."""
    model = tmp_path / "model.py"
    model.write_text((ROOT / "examples" / "sfa_model.py").read_text())
    before = model.read_bytes()
    argv = [str(model) if a == "MODEL" else str(tmp_path / a) if a == "c.toml" else a for a in argv]
    code = main([*argv, "--plant", f"python:{model}:SfaModel", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "is also --plant's input" in err, err
    assert model.read_bytes() == before


def test_the_local_pool_sweeps_robots_built_from_a_python_model():
    from softforce.sweep import comparable, run_local, run_one

    with run_local("static", [1, 2], workers=2, model=EXAMPLE.text) as runs:
        records = sorted(runs, key=lambda r: r["seed"])
    assert [r["seed"] for r in records] == [1, 2]
    assert all(r["model"] == EXAMPLE.text and r["error"] is None for r in records)
    assert all(r["faults"] == [] and r["ticks"] > 0 for r in records)
    # a worker process built the same robot as this one does: seeded, deterministic
    assert comparable(records[0]) == comparable(run_one("static", 1, model=EXAMPLE.text))


# -------------------------------------------- what the example found in the calibration


def test_a_damping_offset_fitted_below_zero_is_refitted_through_the_origin():
    """The example model has no friction-like damping offset; its inflating runs fitted one
    a little below zero, which the configuration refuses (offsets are >= 0). Runs whose
    damping pressure is 4 kPa per ml/s less 1 kPa inflating (and plus 2 kPa deflating): the
    inflating piece is the best line with no offset, the deflating one keeps its offset."""
    from softforce.calibration.fits import FlowRun, fit_damping

    runs = []
    for q in (0.5, 1.0, 2.0, 3.0, -0.5, -1.0, -2.0, -3.0):
        v = np.linspace(2.5, 4.0, 50)[:, None]
        shift = -1.0 if q > 0 else -2.0
        p = 44.0 * v + 4.0 * q + shift
        runs.append(FlowRun(np.full((50, 1), q), v, p))
    fit = fit_damping(runs, [[44.0]], [0.0])
    qs = np.array([0.5, 1.0, 2.0, 3.0])
    assert fit.offset_in_kpa[0] == 0.0
    assert fit.slope_in[0] == pytest.approx(qs @ (4.0 * qs - 1.0) / (qs @ qs))
    assert fit.offset_out_kpa[0] == pytest.approx(2.0) and fit.slope_out[0] == pytest.approx(4.0)


def test_softforce_experiment_names_what_the_model_raised(tmp_path, capsys):
    path = tmp_path / "breaks.py"
    path.write_text(
        "class Breaks:\n"
        "    def __init__(self, seed=0):\n"
        "        self.v, self.t = 0.0, 0.0\n"
        "    def read(self):\n"
        "        return {'pressure_kpa': [44.0 * self.v], 'volume_ml': [self.v],\n"
        "                'force_true_n': [0.0]}\n"
        "    def write(self, flow_ml_s, dt_s):\n"
        "        self.t += dt_s\n"
        "        if self.t > 1.0:\n"
        "            raise RuntimeError('the FEM solver diverged')\n"
        "        self.v += flow_ml_s[0] * dt_s\n"
        "    def clamp(self):\n"
        "        pass\n"
        "    def release(self):\n"
        "        pass\n"
        "    def set_load(self, force_n):\n"
        "        pass\n"
    )
    for name in ("static", "sfa-steps"):
        code = main(["experiment", name, "--plant", f"python:{path}:Breaks", "--quiet"])
        err = capsys.readouterr().err
        assert code == 1, name
        assert "plant_error: Breaks.write() raised RuntimeError: the FEM solver diverged" in err


def test_read_may_give_numpy_arrays_and_tuples(sfa_cfg):
    class Arrays(Spring):
        def read(self):
            return {
                "pressure_kpa": np.array([44.0 * self.volume_ml]),
                "volume_ml": (np.float64(self.volume_ml),),
                "force_true_n": np.zeros(1, dtype=np.float32),
            }

    with sf.Controller(sfa_cfg, sf.PythonPlant(Arrays())) as ctl:
        ctl.set_volume([1.0])
        ctl.run_for(2.0)
        assert ctl.fault is None
        assert ctl.telemetry()["volume_ml"][-1, 0] == pytest.approx(1.0, abs=0.01)


@pytest.mark.wallclock  # a Dask cluster's processes and threads
def test_a_dask_cluster_sweeps_robots_built_from_a_python_model():
    distributed = pytest.importorskip("distributed")
    from softforce.sweep import comparable, run_dask, run_one

    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster.scheduler_address) as client,
    ):
        with run_dask(client, "static", [3], model=EXAMPLE.text) as runs:
            (record,) = list(runs)
    assert record["model"] == EXAMPLE.text and record["faults"] == []
    assert comparable(record) == comparable(run_one("static", 3, model=EXAMPLE.text))


def softforce_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`softforce ARGS` (the softforce under test) in a subprocess in ``cwd``."""
    env = {**os.environ, "PYTHONPATH": str(Path(sf.__file__).resolve().parents[1])}
    return subprocess.run(
        [sys.executable, "-m", "softforce", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.wallclock  # a Dask cluster's processes, the console script in two subprocesses
def test_softforce_sweep_on_a_dask_cluster_runs_the_model_the_local_pool_does(
    tmp_path, monkeypatch
):
    """`softforce sweep static --model ... --scheduler ADDR` through the console script: the
    records name the model, hold no fault, and are the records of the same sweep on the
    local pool. The model is named as docs/models.md spells it, relative to the command's
    directory, and the cluster's workers run in another directory (as a lab's do): they
    failed to find the file before the engines resolved its path."""
    distributed = pytest.importorskip("distributed")
    from softforce.sweep import comparable

    argv = ["sweep", "static", "--plants", "2", "--seed", "3", "--variation", "0", "--quiet"]
    relative = f"python:{Path(EXAMPLE.path).relative_to(ROOT)}:{EXAMPLE.class_name}"
    on_dask, on_pool = tmp_path / "dask.json", tmp_path / "pool.json"
    monkeypatch.chdir(tmp_path)  # the workers' directory: not the one the command runs in
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as cluster:
        address = cluster.scheduler_address
        dask = [*argv, "--model", relative, "--scheduler", address, "--json", str(on_dask)]
        proc = softforce_cli(*dask, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert f"engine: Dask cluster at {address}, 1 worker threads" in proc.stdout
    proc = softforce_cli(
        *argv, "--model", EXAMPLE.text, "--workers", "1", "--json", str(on_pool), cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(on_dask.read_text())
    assert data["faults"] == [] and data["errors"] == [] and data["missing_seeds"] == []
    records = data["records"]
    assert [r["seed"] for r in records] == [3, 4]
    # each record names the model's file as the workers loaded it: the absolute path
    assert all(r["model"] == EXAMPLE.text and r["faults"] == [] for r in records)
    assert all(r["ticks"] > 0 and r["headlines"]["mean_error_n"] is not None for r in records)
    pool = json.loads(on_pool.read_text())["records"]
    assert [comparable(r) for r in records] == [comparable(r) for r in pool]


def test_a_model_file_edited_in_the_same_process_is_loaded_again(tmp_path):
    """A process that outlives an edit (a notebook, the resume above run in-process) builds
    the robot the file now describes, not the class it loaded first."""
    from softforce.models import parse

    path = tmp_path / "edited.py"
    source = (
        "class Edited:\n"
        "    gain_kpa_ml = 44.0\n"
        "    def read(self):\n"
        "        return {'pressure_kpa': [self.gain_kpa_ml], 'volume_ml': [1.0]}\n"
        "    def write(self, flow_ml_s, dt_s):\n"
        "        pass\n"
    )
    path.write_text(source)
    spec = parse(f"python:{path}:Edited")
    assert spec.build().model.gain_kpa_ml == 44.0
    path.write_text(source.replace("44.0", "55.0"))
    assert spec.build().model.gain_kpa_ml == 55.0
    assert parse(spec.text).build().model.gain_kpa_ml == 55.0


# ------------------------------------------------------- an interrupted calibration, resumed


@pytest.mark.slow
@pytest.mark.wallclock  # the calibration in a subprocess, SIGTERM once a stage is saved
def test_an_interrupted_model_calibration_resumes_only_on_the_same_model(tmp_path, capsys):
    """`softforce calibrate --plant python:PATH:CLASS --points 3` (the shortest protocol the
    CLI allows, 2076 s of robot time) on a copy of the example model, SIGTERM once stage 3 is
    saved; then `--resume` on another class of that file, on the example itself (another
    path), and on the copy with one parameter changed in place is refused, one line naming
    what differs, the saved stages untouched; on the copy as it was, it measures exactly the
    stages not done and finishes. The edited file was resumed on before the stage identity
    held the file's SHA-256: the saved stages of one robot became another's calibration."""
    model = tmp_path / "model.py"
    model.write_text(
        Path(EXAMPLE.path).read_text() + "\n\nclass Stiffer(SfaModel):\n    k1_n_mm = 0.2\n"
    )
    spec = f"python:{model}:SfaModel"
    out, partial = tmp_path / "c.toml", tmp_path / "c.toml.partial"
    env = {**os.environ, "PYTHONPATH": str(Path(sf.__file__).resolve().parents[1])}
    argv = ["calibrate", "--points", "3", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "softforce", *argv, "--plant", spec, "--json", "c.json"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        stage_3 = partial / "load_steps.npz"
        saved = wait_for(lambda: stage_3.exists() or proc.poll() is not None, 60.0)
        assert saved is not None and proc.poll() is None, "stage 3 was never saved"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert len(err.strip().splitlines()) == 1 and "Kept" in err, err
    status = json.loads((tmp_path / "c.json").read_text())
    done, not_done = status["stages_done"], status["stages_not_done"]
    assert done[:3] == ["sweep", "flow_runs", "load_steps"] and not_done, done
    assert done + not_done == list(STAGES)
    kept = Calibration.from_toml(out)  # the calibration of the stages done
    before = sorted((p.name, p.read_bytes()) for p in partial.iterdir())

    def refused(plant: str) -> str:
        assert main([*argv, "--plant", plant, "--resume"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "--resume: " in err, err
        assert sorted((p.name, p.read_bytes()) for p in partial.iterdir()) == before
        return err

    other_class = f"python:{model}:Stiffer"
    assert f"--plant differs ({spec!r} saved, {other_class!r} now)" in refused(other_class)
    assert f"--plant differs ({spec!r} saved, {EXAMPLE.text!r} now)" in refused(EXAMPLE.text)
    text = model.read_text()
    model.write_text(text.replace("rail_friction_n = 0.3", "rail_friction_n = 0.5", 1))
    assert "the model's file (its SHA-256) differs" in refused(spec)
    model.write_text(text)

    resumed_json = tmp_path / "resumed.json"
    assert main([*argv, "--plant", spec, "--resume", "--json", str(resumed_json)]) == 0
    resumed = json.loads(resumed_json.read_text())
    assert resumed["stages_measured_now"] == not_done, "a stage was measured again, or skipped"
    assert resumed["stages_done"] == list(STAGES) and resumed["calibration_complete"]
    final = Calibration.from_toml(out)
    # stages 1-3 were not measured again: their fits are the kept calibration's, to the bit
    for key in ("k_v", "p0", "d_v", "h", "offset_in_kpa", "slope_in", "offset_out_kpa"):
        np.testing.assert_array_equal(getattr(final, key), getattr(kept, key), err_msg=key)
    assert final.a == kept.a and "stages_not_done" not in final.metadata
    assert final.relaxation_tau_s > 0 and np.all(final.hysteresis_compliance_ml_kpa > 0)
    assert not partial.exists()


DROPPED_UNSTOPPED = """
import os, signal, sys, threading
import softforce as sf
sys.path.insert(0, sys.argv[1])
from sfa_model import SfaModel

cfg = sf.ControllerConfig.sfa_paper()
ctl = sf.Controller(cfg, sf.PythonPlant(SfaModel())).start()
ctl.run_for(0.5)
ctl.estop()
del ctl  # an e-stop pending: the loop's last tick calls the model
print("dropped after an e-stop", flush=True)

ctl = sf.Controller(cfg, sf.PythonPlant(SfaModel())).start()
threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
try:
    ctl.run_for(3600.0)
except KeyboardInterrupt:
    pass
del ctl  # a tick may still be in flight after the cancelled run_for
print("dropped after Ctrl-C", flush=True)
"""


@pytest.mark.wallclock  # a subprocess, and a signal
def test_a_controller_dropped_unstopped_does_not_deadlock_on_its_python_model():
    """A Controller never stopped and then collected (`del ctl`, a notebook cell run again):
    its loop is stopped in the interpreter's dealloc, with the GIL held, while the model's
    loop thread needs the GIL for a last tick. That deadlocked, after an e-stop and after a
    Ctrl-C that cancelled run_for."""
    env = {**os.environ, "PYTHONPATH": str(Path(sf.__file__).resolve().parents[1])}
    proc = subprocess.run(
        [sys.executable, "-c", DROPPED_UNSTOPPED, str(ROOT / "examples")],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,  # bound: each part takes well under a second; a deadlock never ends
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["dropped after an e-stop", "dropped after Ctrl-C"]
