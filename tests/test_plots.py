"""The experiment plots, built from small real runs and read from the figure objects: titles,
labels with units, legends, the paper's reference marks, errors from 0, faults marked, and the
file really written."""

import dataclasses
import re
import warnings

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.text import Text  # noqa: E402

import softforce as sf  # noqa: E402
from softforce import experiments as ex  # noqa: E402
from softforce.experiments import plots  # noqa: E402
from softforce.experiments.protocols import step_cells  # noqa: E402

UNIT = re.compile(r"\((s|N|kPa|mm|%)[) ,]")  # "(N)", "(s), log ...", "(% of full)"
STEPS = {"inflations_pct": (60,), "demands_n": (2.0, 6.0), "hold_s": 2.5}


def sfa(seed=1, pressure_max_kpa=None):
    cfg = sf.ControllerConfig.sfa_paper()
    if pressure_max_kpa is not None:
        cfg.pressure_max_kpa = pressure_max_kpa
        cfg.pressure_guard_kpa = 0.0  # the fault is the point: no guard holding below it
    return sf.Controller(cfg, sf.SimPlant.sfa(seed=seed))


def sfa_run(ctl, **kw):
    return [("z", float(r.setpoint_n[0]), r) for r in ex.sfa_table(ctl, **{**STEPS, **kw})]


@pytest.fixture(scope="module")
def sfa_cells():
    """Two trials (seeds) of 60 % x {2, 6} N."""
    runs = []
    for seed in (1, 2):
        with sfa(seed) as ctl:
            runs.append(sfa_run(ctl))
    return step_cells(runs)


@pytest.fixture(scope="module")
def faulted_cells():
    """6 N at 60 % latches over_pressure at 400 kPa a few tenths of a second into the demand;
    at 100 kPa the settle before the demand already latches it."""
    # allow_faults: on a simulated robot the table steps past the limit fault to the next step
    with sfa(pressure_max_kpa=400.0) as ctl:
        run = sfa_run(ctl, allow_faults=True)
    with sfa(pressure_max_kpa=100.0) as ctl:
        early = ex.step_response(ctl, 60, [2.0], hold_s=2.5, allow_faults=True)
    cells = step_cells([run])
    next(c for c in cells if c.demand_n == 2.0).trials.append(early)
    return cells


@pytest.fixture(scope="module")
def see_cells():
    with sf.Controller(sf.ControllerConfig.see_paper(), sf.SimPlant.see(seed=1)) as ctl:
        tables = ex.see_tables(ctl, (60,), hold_s=2.5)
    return step_cells([[step for results in tables.values() for step in results]])


def texts(fig):
    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]


def by_label(ax, prefix):
    return [a for a in [*ax.lines, *ax.containers] if str(a.get_label()).startswith(prefix)]


def assert_readable(fig):
    """Every axes has a title, x and y labels with a unit, and a legend (its own or its
    (sub)figure's); the figure a suptitle."""
    assert fig.get_suptitle()
    assert fig.axes
    for ax in fig.axes:
        assert ax.get_title(), ax
        assert UNIT.search(ax.get_xlabel()), ax.get_xlabel()
        assert UNIT.search(ax.get_ylabel()), ax.get_ylabel()
        assert ax.get_legend() is not None or ax.figure.legends, ax.get_title()


def error_axes(fig):
    return [ax for ax in fig.axes if "steady-state" in ax.get_ylabel()]


def test_sfa_steps_figure_is_readable_and_has_the_papers_marks(sfa_cells):
    fig = plots.figure_steps(sfa_cells, "SFA steps")
    assert_readable(fig)
    time_axes = [ax for ax in fig.axes if ax not in error_axes(fig)]
    assert len(time_axes) == 1 and len(error_axes(fig)) == 1
    # The transient readable: linear to 0.1 s, logarithmic beyond.
    assert time_axes[0].get_xscale() == "symlog"
    assert time_axes[0].get_xlim()[0] == 0.0
    # Every trial drawn, the demands dashed.
    assert sum(len(line.get_xdata()) > 100 for line in time_axes[0].lines) == 4
    demands = by_label(time_axes[0], "demand ")
    assert {line.get_ydata()[0] for line in demands} == {2.0, 6.0}
    assert {line.get_linestyle() for line in demands} == {"--"}
    (err,) = error_axes(fig)
    assert err.get_ylim()[0] == 0.0
    (paper,) = by_label(err, "paper, 60 %")
    np.testing.assert_allclose(
        sorted(paper.get_ydata()), sorted([ex.PAPER_TABLE_II[60][2.0], ex.PAPER_TABLE_II[60][6.0]])
    )
    # Mean +/- std over the two trials, as said on the figure.
    (ours,) = by_label(err, "ours, 60 %")
    segments = ours.lines[2][0].get_segments()
    half = sorted((s[1][1] - s[0][1]) / 2 for s in segments)
    np.testing.assert_allclose(half, sorted(c.std_n for c in sfa_cells), rtol=1e-9)
    assert any("mean ± std over 2 unfaulted trials" in t for t in texts(fig))


def test_see_steps_have_a_row_per_axis_in_the_papers_order(see_cells):
    fig = plots.figure_steps(see_cells, "SEE steps")
    assert_readable(fig)
    errors = error_axes(fig)
    assert [ax.get_title() for ax in errors] == [
        "f_x (paper's Table III)",
        "f_y (paper's Table IV)",
        "f_z (paper's Table V)",
    ]
    time_titles = [ax.get_title() for ax in fig.axes if ax not in errors]
    assert time_titles == [f"f_{a} steps, 60 % inflation" for a in "xyz"]
    for ax, axis in zip(errors, "xyz", strict=True):
        assert ax.get_ylim()[0] == 0.0
        (paper,) = by_label(ax, "paper, 60 %")
        assert sorted(paper.get_ydata()) == sorted(ex.PAPER_SEE[axis][60].values())
    # One trial per cell: the bars are the window's std, and the figure says so.
    assert any("over the steady-state window" in t for t in texts(fig))


def test_a_faulted_step_is_marked_where_the_fault_latched(faulted_cells):
    six = next(c for c in faulted_cells if c.demand_n == 6.0)
    (trial,) = six.trials
    assert trial.fault == "over_pressure" and 0.0 < trial.fault_time_s < 2.0
    fig = plots.figure_steps(faulted_cells, "faulted")
    assert_readable(fig)
    (time_ax,) = [ax for ax in fig.axes if ax not in error_axes(fig)]
    (mark,) = by_label(time_ax, f"fault: over_pressure at {trial.fault_time_s:.2f} s")
    assert mark.get_marker() == "X"
    assert mark.get_xdata()[0] == pytest.approx(trial.fault_time_s, abs=0.005)
    (early,) = by_label(time_ax, "fault: over_pressure before the demand")
    assert early.get_xdata()[0] == 0.0
    shown = texts(fig)
    assert any(f"over_pressure at {trial.fault_time_s:.2f} s" in t for t in shown)
    assert any("over_pressure before the demand" in t for t in shown)
    # In the error panel: the all-faulted cell crossed at 0, the partly faulted one ringed.
    (err,) = error_axes(fig)
    (lost,) = by_label(err, "every trial faulted, 60 %")
    assert list(lost.get_ydata()) == [0.0]
    assert by_label(err, "some trials faulted, 60 %")
    assert err.get_ylim()[0] == 0.0


def test_steps_refuse_the_old_pairs(sfa_cells):
    with pytest.raises(TypeError, match="StepCell"):
        plots.figure_steps([("z", sfa_cells[0].trials[0])], "old")


def test_repeatability_figure_has_table_i_beside_ours():
    with sfa() as ctl:
        rep = ex.repeatability(ctl, visits=24, settle_s=2.0)
    fig = plots.figure_repeatability(rep)
    assert_readable(fig)
    sigma_axes = [ax for ax in fig.axes if ax.get_ylabel().startswith("sigma")]
    assert len(sigma_axes) == 2
    for ax, column in zip(sigma_axes, (1, 2), strict=True):
        assert ax.get_ylim()[0] == 0.0
        (paper,) = by_label(ax, "paper, Table I")
        assert list(paper.get_ydata()) == [row[column] for row in ex.PAPER_TABLE_I]
    (mean,) = by_label(sigma_axes[1], "paper, mean")
    assert mean.get_ydata()[0] == ex.PAPER_TABLE_I_MEAN[1]
    assert any("mean (0) ± std" in t for t in texts(fig))
    # Serial pumps have no position sensor: the extension panels say so, nothing warns.
    blind = dataclasses.replace(
        rep,
        extension_mm=np.full_like(rep.extension_mm, np.nan),
        sigma_x_mm=np.full_like(rep.sigma_x_mm, np.nan),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = plots.figure_repeatability(blind)
    assert any("no position sensor" in t for t in texts(fig))
    assert by_label(fig.axes[3], "ours")  # sigma(P) is still ours beside the paper's


@pytest.mark.parametrize("kind", ["static", "quasi-static"])
def test_sensing_figure_has_the_papers_figures(kind):
    with sfa() as ctl:
        if kind == "static":
            sens = ex.static_sensing(ctl, inflations_pct=(50, 80), loads_n=(2.0, 6.0), settle_s=1.5)
        else:
            sens = ex.quasi_static_sensing(ctl, poses=8, settle_s=1.5)
    paper = ex.PAPER_STATIC_N if kind == "static" else ex.PAPER_QUASI_STATIC_N
    fig = plots.figure_sensing(sens)
    assert_readable(fig)
    assert len(fig.axes) == 2
    for ax in fig.axes:
        assert ax.get_ylim()[0] == 0.0
        (overall,) = by_label(ax, "paper, overall")
        assert overall.get_ydata()[0] == paper["all"][0]
        (ours,) = by_label(ax, "ours: mean ± std")
    by_load = fig.axes[1]
    (refs,) = by_label(by_load, "paper: mean ± std")
    means = refs.lines[0].get_ydata()
    assert sorted(means) == sorted(m for key, (m, _) in paper.items() if key != "all")


def test_a_path_without_suffix_gets_png_and_that_is_returned(tmp_path, sfa_cells):
    path = plots.plot_steps(sfa_cells, tmp_path / "noext", "SFA steps")
    assert path == tmp_path / "noext.png"
    assert path.read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "noext").exists()
    assert plots.plot_steps(sfa_cells, tmp_path / "steps.svg", "x") == tmp_path / "steps.svg"


def test_an_unsupported_suffix_is_refused_naming_the_supported(tmp_path, sfa_cells):
    with pytest.raises(RuntimeError, match=r"'\.xyz'.*\.pdf.*\.png"):
        plots.plot_steps(sfa_cells, tmp_path / "steps.xyz", "x")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_registry_plots_the_see_steps_as_cells(tmp_path):
    with sf.Controller(sf.ControllerConfig.see_paper(), sf.SimPlant.see(seed=1)) as ctl:
        result = ex.run_experiment("see-steps", ctl, inflations_pct=(60,), hold_s=2.5)
    assert result.save_plot(tmp_path / "see") == tmp_path / "see.png"
    assert (tmp_path / "see.png").stat().st_size > 10_000


# --- a recording's plot ---------------------------------------------------------------------


def marked_recording(path):
    """A recorded SFA run with every kind of mark: idle, volume, flow; over_pressure (3 ml
    against a 100 kPa limit), cleared; then an e-stop held to the end."""
    cfg = sf.ControllerConfig.sfa_paper()
    cfg.pressure_max_kpa = 100.0
    with sf.Controller(cfg, sf.SimPlant.sfa(seed=1)) as ctl:
        ctl.record(path)
        ctl.run_for(0.3)
        ctl.set_volume([3.0])
        ctl.run_for(1.5)
        assert ctl.fault == "over_pressure"
        ctl.clear_fault()
        ctl.run_for(0.3)
        ctl.set_volume([1.5])
        ctl.run_for(1.0)
        ctl.set_flow([0.2])
        ctl.run_for(0.5)
        ctl.hold()
        ctl.run_for(1.0)
        ctl.estop()
        ctl.run_for(0.5)
    return sf.recording.read(path)


@pytest.mark.slow  # about 1 s: the run and the figure
def test_a_recordings_plot_marks_the_modes_every_fault_its_clearing_and_the_estop(tmp_path):
    """The old plot drew a red line at each fault's latch and nothing else: no clearing, no
    mode, and its legend sat on the first half-second of data. Now each mark is on every
    panel with a legend entry, and every legend is outside the panels."""
    tel, meta = marked_recording(tmp_path / "run.mcap")
    fig = plots.figure_recording(tel, meta, "run.mcap")
    axes = fig.axes
    latch = next(f["t_s"] for f in meta["faults"] if f["name"] == "over_pressure")
    cleared = next(f["t_s"] for f in meta["faults"] if f["t_s"] > latch)
    estop = next(f["t_s"] for f in meta["faults"] if f["name"] == "estop")
    for ax in axes:
        gids = {}
        for artist in [*ax.lines, *ax.patches]:
            gids.setdefault(artist.get_gid(), []).append(artist)
        lines = {g: [a for a in arts if hasattr(a, "get_xdata")] for g, arts in gids.items()}
        assert lines["fault:over_pressure"][0].get_xdata()[0] == latch
        assert lines["cleared:over_pressure"][0].get_xdata()[0] == cleared
        assert lines["estop:estop"][0].get_xdata()[0] == estop
        for mode in ("idle", "volume", "flow"):
            assert f"mode:{mode}" in gids, (mode, sorted(gids, key=str))
    legend = axes[-1].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == [
        "mode: idle",
        "mode: volume",
        "mode: flow",
        "fault: over_pressure",
        "over_pressure cleared",
        "e-stop",
    ]
    fig.canvas.draw()
    for ax in axes:
        if ax.get_legend() is not None:
            box, panel = ax.get_legend().get_window_extent(), ax.get_window_extent()
            assert box.x0 >= panel.x1, "a legend over the data"
    png = plots.save_figure(fig, tmp_path / "run.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_marks_of_a_fault_held_to_the_end_have_no_clearing():
    meta = {
        "modes": [{"t_s": 0.0, "name": "idle"}, {"t_s": 1.0, "name": "force"}],
        "faults": [{"t_s": 0.0, "name": None}, {"t_s": 2.0, "name": "over_force"}],
    }
    assert plots.recording_marks(meta, 3.0) == [
        {"kind": "mode", "name": "idle", "t0": 0.0, "t1": 1.0},
        {"kind": "mode", "name": "force", "t0": 1.0, "t1": 3.0},
        {"kind": "fault", "name": "over_force", "t0": 2.0, "t1": 3.0},
    ]


def test_a_plots_title_names_the_estimator_and_the_calibration(tmp_path):
    """The CLI's plots say what the estimate came from on a second title line: the estimator
    and the calibration file (or the paper's), as `--estimator` and `--calibration` set them."""
    from softforce.cli import build_parser
    from softforce.cli.run import _method

    parser = build_parser()
    paper = parser.parse_args(["experiment", "static"])
    calibrated = parser.parse_args(
        ["demo", "--estimator", "compensated", "--calibration", str(tmp_path / "c.toml")]
    )
    assert _method(paper) == "paper estimator, the paper's calibration"
    assert _method(calibrated) == f"compensated estimator, calibration {tmp_path / 'c.toml'}"
    with sfa() as ctl:
        sens = ex.static_sensing(ctl, inflations_pct=(50,), loads_n=(2.0,), settle_s=1.5)
    title = plots.figure_sensing(sens, _method(paper))._suptitle.get_text()
    assert title.splitlines()[-1] == "paper estimator, the paper's calibration", title
