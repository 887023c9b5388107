"""Robustness sweeps (`softforce sweep`, `softforce.sweep`): a record is a function of its seed,
the local pool and a Dask cluster give the records of a plain loop, the summary names the worst
seed, and the command keeps the CLI's rules (user errors, faults, Ctrl-C)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from softforce.sweep import (
    Sweep,
    comparable,
    headlines,
    run_dask,
    run_local,
    run_one,
    summarise,
)

SOFTFORCE = shutil.which("softforce") or "softforce"
FAST = {  # the cheapest run of each experiment that still measures what it names
    "sfa-steps": {"hold_s": 2.5},
    "see-steps": {"hold_s": 2.5},
    "repeatability": {"points": 16},
    "static": {},
    "quasi-static": {"points": 4},
}
SWEEP = ["sweep", "sfa-steps", "--plants", "3", "--variation", "0.25", "--hold-s", "2.5"]


def sweep_cli(*args: str, timeout: float = 120.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SOFTFORCE, *args], capture_output=True, text=True, timeout=timeout, check=False, **kw
    )


def loop(seeds, experiment="sfa-steps", **options):
    return [comparable(run_one(experiment, s, **options)) for s in seeds]


# ------------------------------------------------------------------------------ records


@pytest.mark.slow
@pytest.mark.parametrize("experiment", list(FAST))
def test_a_record_is_a_function_of_its_seed_and_differs_across_seeds(experiment):
    first = run_one(experiment, 5, variation=0.25, **FAST[experiment])
    again = run_one(experiment, 5, variation=0.25, **FAST[experiment])
    other = run_one(experiment, 6, variation=0.25, **FAST[experiment])
    assert comparable(first) == comparable(again)
    assert first["headlines"] != other["headlines"]  # another robot, other errors
    # plain values only: JSON gives the record back equal, with every headline and the seed
    assert json.loads(json.dumps(first)) == first
    assert set(first["headlines"]) == {h.key for h in headlines(experiment)}
    assert first["seed"] == 5 and first["experiment"] == experiment and first["error"] is None
    assert first["headlines"]["fault_count"] == len(first["faults"])
    assert first["ticks"] > 0 and first["simulated_s"] == pytest.approx(first["ticks"] / 250)


@pytest.mark.slow
def test_a_calibrated_record_carries_its_fit_and_is_as_deterministic():
    cal = run_one("sfa-steps", 2, variation=0.25, calibrate=True, hold_s=2.5)
    assert comparable(cal) == comparable(
        run_one("sfa-steps", 2, variation=0.25, calibrate=True, hold_s=2.5)
    )
    paper = run_one("sfa-steps", 2, variation=0.25, hold_s=2.5)
    assert cal["calibrated"] and paper["calibration"] is None
    assert set(cal["calibration"]) == {"k_v", "p0", "d_v", "a", "h"}
    # the fit is of this robot, not the paper's: K_V differs from the paper's configuration
    assert cal["calibration"]["k_v"] != paper["calibration"]
    assert cal["headlines"] != paper["headlines"]
    assert cal["ticks"] > paper["ticks"]  # calibration's ticks are counted too


def test_summary_statistics_name_the_worst_seed():
    records = [run_one("static", s, variation=0.25) for s in (3, 4, 5, 6)]
    head = headlines("static")
    stats = summarise(records, head)["mean_error_n"]
    values = np.array([r["headlines"]["mean_error_n"] for r in records])
    assert stats["robots"] == 4
    assert stats["mean"] == pytest.approx(values.mean())
    assert stats["median"] == pytest.approx(np.median(values))
    assert stats["p95"] == pytest.approx(np.percentile(values, 95))
    assert stats["worst"] == pytest.approx(values.max())
    assert stats["worst_seed"] == records[int(np.argmax(values))]["seed"]
    # a headline no robot has is reported empty, not as zero
    for r in records:
        r["headlines"]["std_error_n"] = None
    assert summarise(records, head)["std_error_n"]["mean"] is None


# ------------------------------------------------------------------------------ engines


@pytest.mark.wallclock
def test_the_local_pool_gives_the_records_of_a_loop():
    seeds = [1, 2, 3, 4]
    with run_local("sfa-steps", seeds, workers=2, variation=0.25, hold_s=2.5) as runs:
        records = sorted((comparable(r) for r in runs), key=lambda r: r["seed"])
    assert records == loop(seeds, variation=0.25, hold_s=2.5)


@pytest.fixture(scope="module")
def cluster():
    """A real Dask cluster of two worker processes on this machine (started after the local
    pool tests: a pool forks, and forking a process with the cluster's threads is unsafe)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as c:
        yield c


@pytest.mark.wallclock
def test_a_dask_cluster_gives_the_records_of_the_local_pool(cluster, tmp_path):
    """The console script, in a subprocess, on the cluster's scheduler address and on the
    local pool: the same records; and the Python entry (a Client) the same again."""
    from distributed import Client

    on_dask, on_pool = tmp_path / "dask.json", tmp_path / "pool.json"
    proc = sweep_cli(*SWEEP, "--scheduler", cluster.scheduler_address, "--json", str(on_dask))
    assert proc.returncode == 0, proc.stderr
    assert f"Dask cluster at {cluster.scheduler_address}, 2 worker threads" in proc.stdout
    proc = sweep_cli(*SWEEP, "--workers", "2", "--json", str(on_pool))
    assert proc.returncode == 0, proc.stderr
    assert "local process pool, 2 workers" in proc.stdout
    dask_records = [comparable(r) for r in json.loads(on_dask.read_text())["records"]]
    pool_records = [comparable(r) for r in json.loads(on_pool.read_text())["records"]]
    assert [r["seed"] for r in dask_records] == [1, 2, 3]
    assert dask_records == pool_records
    with Client(cluster.scheduler_address) as client:
        with run_dask(client, "sfa-steps", [1, 2, 3], variation=0.25, hold_s=2.5) as runs:
            records = sorted((comparable(r) for r in runs), key=lambda r: r["seed"])
    assert records == pool_records


# ---------------------------------------------------------------------------------- CLI


@pytest.mark.wallclock
def test_the_summary_names_the_worst_seed_and_the_json_holds_every_record(tmp_path):
    out, plot = tmp_path / "sweep.json", tmp_path / "sweep.png"
    proc = sweep_cli(*SWEEP, "--seed", "7", "--json", str(out), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["command"] == "sweep sfa-steps" and data["interrupted"] is False
    assert [r["seed"] for r in data["records"]] == [7, 8, 9]
    assert data["missing_seeds"] == [] and data["errors"] == []
    assert [h["key"] for h in data["headlines"]] == list(data["summary"])
    lines = proc.stdout.splitlines()
    for h in data["headlines"]:
        s = data["summary"][h["key"]]
        values = [r["headlines"][h["key"]] for r in data["records"]]
        assert s["worst"] == max(values)
        assert s["worst_seed"] == data["records"][values.index(max(values))]["seed"]
        # the printed row: label, robots, mean, median, p95, worst, the worst seed, the paper
        row = next(line for line in lines if line.startswith(h["label"]))
        cells = row[len(h["label"]) :].split()
        assert cells[-6:-1] == [f"{s[k]:.2f}" for k in ("mean", "median", "p95", "worst")] + [
            str(s["worst_seed"])
        ]
    assert "3/3 robots" in proc.stdout
    assert plot.stat().st_size > 10_000 and f"plot saved to {plot}" in proc.stdout


@pytest.mark.wallclock
def test_faults_set_the_exit_status_unless_allowed(tmp_path):
    """Whatever faults these robots latch (the SEE's default robots latch some at x -5 N
    today), the status says so: 1 with any, 0 with none or with --allow-faults."""
    out = tmp_path / "see.json"
    args = ["sweep", "see-steps", "--plants", "2", "--variation", "0.25", "--hold-s", "2.5"]
    proc = sweep_cli(*args, "--json", str(out))
    data = json.loads(out.read_text())
    faults = [f"seed {r['seed']}: {f}" for r in data["records"] for f in r["faults"]]
    assert data["faults"] == faults
    assert proc.returncode == (1 if faults else 0), proc.stderr
    if faults:
        assert f"faults latched: {len(faults)} in" in proc.stdout and faults[0] in proc.stdout
        assert sweep_cli(*args, "--allow-faults", "--quiet").returncode == 0
    else:
        assert "faults latched: none" in proc.stdout


WRONG = [
    (["sfa-steps", "--plants", "0", "--variation", "0.2"], "--plants"),
    (["sfa-steps", "--plants", "2"], "--variation"),
    (["sfa-steps", "--plants", "2", "--variation", "1"], "--variation"),
    (["sfa-steps", "--plants", "2", "--variation", "0.2", "--hold-s", "1.5"], "--hold-s"),
    (["static", "--plants", "2", "--variation", "0.2", "--hold-s", "3"], "--hold-s"),
    (["static", "--plants", "2", "--variation", "0.2", "--points", "3"], "--points"),
    (["repeatability", "--plants", "2", "--variation", "0.2", "--points", "5"], "--points"),
    (["static", "--plants", "2", "--variation", "0.2", "--workers", "0"], "--workers"),
    (
        ["static", "--plants", "2", "--variation", "0.2", "--workers", "2", "--scheduler", "x:1"],
        "--workers",
    ),
    (["static", "--plants", "2", "--variation", "0.2", "--json", "/nonexistent/s.json"], "--json"),
    (["static", "--plants", "2", "--variation", "0.2", "--plot", "s.bogus"], "--plot"),
]


@pytest.mark.wallclock
@pytest.mark.parametrize(("argv", "option"), WRONG, ids=[" ".join(a) for a, _ in WRONG])
def test_a_user_error_is_one_line_naming_the_option_with_status_2(argv, option, tmp_path):
    proc = sweep_cli("sweep", *argv, cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and "Traceback" not in proc.stderr
    assert proc.stdout == "" and list(tmp_path.iterdir()) == []


@pytest.mark.wallclock
def test_scheduler_without_dask_names_the_extra(tmp_path):
    """With dask.distributed not importable (hidden here by a sitecustomize), --scheduler is a
    user error that says how to install it, before any robot runs."""
    (tmp_path / "sitecustomize.py").write_text("import sys\nsys.modules['distributed'] = None\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    argv = ["-m", "softforce", *SWEEP, "--scheduler", "tcp://127.0.0.1:8786"]
    proc = subprocess.run(
        [sys.executable, *argv], capture_output=True, text=True, timeout=60, env=env
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == (
        "softforce sweep: error: --scheduler: running on a Dask cluster needs distributed, an "
        'optional extra: pip install ".[sweep]"'
    )
    assert proc.stdout == ""


@pytest.mark.wallclock
def test_ctrl_c_cancels_the_rest_and_keeps_what_finished(tmp_path):
    """Ctrl-C as a terminal sends it, to the whole process group (the pool's workers too): the
    sweep stops within seconds, prints and writes what finished, exits 130, and no worker
    prints a traceback (idle workers ignore SIGINT, busy ones e-stop their robot)."""
    out = tmp_path / "partial.json"
    argv = ["sweep", "see-steps", "--plants", "60", "--variation", "0.2", "--allow-faults"]
    proc = subprocess.Popen(
        [SOFTFORCE, *argv, "--workers", "2", "--json", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        for line in proc.stdout:
            if line.startswith("3/60 robots") or line.startswith("6/60 robots"):
                break
        os.killpg(proc.pid, signal.SIGINT)
        rest, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted:" in err and "Traceback" not in err, err
    data = json.loads(out.read_text())
    done = [r["seed"] for r in data["records"]]
    assert data["interrupted"] is True and 3 <= len(done) < 60
    assert sorted(done + data["missing_seeds"]) == list(range(1, 61))
    assert all(r["error"] is None for r in data["records"])
    assert f"{len(done)} robots in" in rest


def test_the_figure_has_a_histogram_per_headline_with_its_marks():
    pytest.importorskip("matplotlib")
    from softforce.experiments.plots import figure_sweep

    records = [run_one("static", s, variation=0.25) for s in (1, 2, 3)]
    sweep = Sweep("static", [1, 2, 3], records, variation=0.25)
    fig = figure_sweep(sweep)
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in panels] == [h.label for h in sweep.headlines]
    worst = sweep.summary()["mean_error_n"]
    labels = [t.get_text() for t in panels[0].get_legend().get_texts()]
    assert labels[0] == "3 robots"
    assert any(t.startswith("mean ") for t in labels) and any("p95" in t for t in labels)
    assert f"seed {worst['worst_seed']}" in labels[-1] and any("paper" in t for t in labels)
    assert panels[0].get_xlabel().endswith("(N)") and panels[0].get_ylabel() == "robots"
    # no robot faulted: the fault panel names no seed as the worst
    faults = panels[[h.key for h in sweep.headlines].index("fault_count")]
    assert [r["headlines"]["fault_count"] for r in records] == [0, 0, 0]
    fault_labels = [t.get_text() for t in faults.get_legend().get_texts()]
    assert fault_labels[-1] == "worst 0: no robot faulted", fault_labels


@pytest.mark.slow
def test_a_calibrated_see_that_faulted_over_pressure_meets_its_steps_within_the_guard():
    """Issue 23: `sweep see-steps --variation 0.25 --calibrate` latched over_pressure on 6 of
    8 robots. Seed 2 is the first: its calibration is right (it predicts the 761 kPa that
    80 % y -5 N needs on actuator 3 within 8 %), but the force step's transient (the PI law,
    the pumps' 15 ms lag, ~1500 kPa/ml against the clamp) carried the pressure to 803 kPa and
    the table stopped there. The pressure guard stops the inflow in time: no fault, every
    pressure below the limit, and the error against the plant's true force is the
    calibration's (the paper's config on this robot: 1.07 N)."""
    from softforce.calibration.procedures import calibrate
    from softforce.config import ControllerConfig
    from softforce.controller import Controller
    from softforce.experiments.protocols import FaultStop, see_tables
    from softforce.plant import SimPlant

    cfg = ControllerConfig.paper("see")
    with Controller(cfg, SimPlant("see", seed=2, variation=0.25)) as ctl:
        calibrated = calibrate(ctl, seed=2).apply(cfg)
    with Controller(calibrated, SimPlant("see", seed=2, variation=0.25)) as ctl:
        try:
            tables = see_tables(ctl)
        except FaultStop as stop:  # before the guard: at 80 % y -5 N, the table's 56th step
            tables = stop.partial
    steps = [step for table in tables.values() for step in table]
    assert [(r.inflation_pct, a, f, r.fault) for a, f, r in steps if r.fault] == []
    assert len(steps) == 60
    peak = max(float(r.telemetry["pressure_raw_kpa"].max()) for _, _, r in steps)
    assert peak < calibrated.pressure_max_kpa - calibrated.pressure_guard_kpa / 2, peak
    errors = {
        (r.inflation_pct, axis, f): float(r.error_mean_n["xyz".index(axis)]) for axis, f, r in steps
    }
    assert np.mean(list(errors.values())) <= 0.5, errors
    assert errors[(80, "y", -5.0)] <= 0.5, errors[(80, "y", -5.0)]


@pytest.mark.wallclock
def test_a_calibrated_sweep_names_the_steps_the_pressure_guard_held(tmp_path):
    """Seed 3 at variation 0.25 has an actuator at 87-92 kPa/ml and 64 kPa/N: calibrated, 50 %
    y 5 N needs ~860 kPa of it, beyond the 800 kPa limit (it latched over_pressure there).
    Now no fault latches, the sweep exits 0, and the record and the output name every step
    the guard held, that one first."""
    out = tmp_path / "see.json"
    args = ["sweep", "see-steps", "--plants", "1", "--seed", "3", "--variation", "0.25"]
    proc = sweep_cli(*args, "--calibrate", "--workers", "1", "--json", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "faults latched: none" in proc.stdout
    (record,) = json.loads(out.read_text())["records"]
    held = record["pressure_limited"]
    assert record["faults"] == [] and held[0] == "50 % y 5 N", held
    assert json.loads(out.read_text())["pressure_limited"] == [f"seed 3: {s}" for s in held]
    assert f"held at the pressure guard: {len(held)} steps in 1 of 1 robots" in proc.stdout
    assert "seed 3: 50 % y 5 N" in proc.stdout


@pytest.mark.slow
def test_a_soft_actuator_whose_table_dipped_calibrates_and_meets_its_steps():
    """Seed 37 at variation 0.25 has a soft third actuator (K_V 11.5-13 kPa/ml below 1 ml). The
    compensation stage's free P(V) table dipped 1.19 kPa between its first two knots (0.5 and
    1.0 ml), where the robot itself rises about 10 kPa, and the configuration refused it: the
    robot's calibration failed (through the process pool a PicklingError naming nothing). The
    table is now the nearest one that rises
    (``fits.rising_residual``): the robot calibrates, and its steps meet the demand against
    the plant's true force as the other calibrated robots do (0.16-0.44 N)."""
    record = run_one("see-steps", 37, variation=0.25, calibrate=True, hold_s=2.5)
    assert record["error"] is None and record["faults"] == [], record["faults"]
    assert record["headlines"]["fault_count"] == 0
    assert record["headlines"]["mean_error_n"] <= 0.5, record["headlines"]
