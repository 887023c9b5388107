"""The results as figures like the paper's (matplotlib, an optional extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .paper import PAPER_TABLE_I
from .protocols import AXES, Repeatability, Sensing, StepResult


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError(
            "saving a plot needs matplotlib, an optional extra: pip install 'softforce[plot]'"
        ) from None
    return plt


def plot_steps(results: list[tuple[str, StepResult]], path: str | Path, title: str) -> Path:
    """True force on the demanded axis against time since the clamp, one panel per initial
    inflation (columns) and axis (rows), demands dashed: the paper's step-response figures."""
    plt = _pyplot()
    axes_used = list(dict.fromkeys(a for a, _ in results))
    pcts = sorted({r.inflation_pct for _, r in results})
    fig, grid = plt.subplots(
        len(axes_used), len(pcts), figsize=(3.2 * len(pcts), 2.6 * len(axes_used)), squeeze=False
    )
    for axis, r in results:
        ax = grid[axes_used.index(axis)][pcts.index(r.inflation_pct)]
        tel = r.telemetry
        clamped = tel[tel["mode"] == 2]
        if len(clamped) == 0:
            continue
        t = clamped["t_s"] - clamped["t_s"][0]
        i = AXES.get(axis, 0) if tel["force_true_n"].shape[1] > 1 else 0
        (line,) = ax.plot(t, clamped["force_true_n"][:, i], lw=1)
        ax.axhline(float(r.setpoint_n[i]), color=line.get_color(), ls="--", lw=0.8)
        ax.set_title(f"{r.inflation_pct:.0f} %, f_{axis}", fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("force (N)")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_repeatability(result: Repeatability, path: str | Path) -> Path:
    """Settled pressure of every visit against its volume level, sigma(P) beside."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    levels = result.levels_pct[result.order]
    left.plot(levels, result.pressure_kpa.mean(axis=1), ".", ms=3)
    left.set_xlabel("volume (%)")
    left.set_ylabel("settled pressure (kPa)")
    right.plot(result.levels_pct, np.nanmean(result.sigma_p_kpa, axis=1), "o-", label="ours")
    right.plot(
        [v for v, _, _ in PAPER_TABLE_I], [s for _, _, s in PAPER_TABLE_I], "s--", label="paper"
    )
    right.set_xlabel("volume (%)")
    right.set_ylabel("sigma(P) (kPa)")
    right.legend()
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_sensing(result: Sensing, path: str | Path) -> Path:
    """Error by inflation (a) and by load (b), mean and std: the paper's sensing figures."""
    plt = _pyplot()
    fig, panels = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in zip(
        panels, ("inflation_pct", "load_n"), ("inflation (%)", "load (N)"), strict=True
    ):
        stats = result.by(key)
        ax.errorbar(
            list(stats),
            [m for m, _, _ in stats.values()],
            [s for _, s, _ in stats.values()],
            fmt="o",
            capsize=3,
        )
        ax.set_xlabel(label)
        ax.set_ylabel("|f_est - f_true| (N)")
    fig.suptitle(f"{result.kind} force sensing")
    fig.tight_layout()
    return _save(fig, path, plt)


def plot_path(path: str | Path) -> Path:
    """The file a plot saved to ``path`` is written to: ``.png`` added where there is no
    suffix; a suffix matplotlib cannot write is refused (RuntimeError naming the ones it can)."""
    path = Path(path)
    if not path.suffix:
        return path.with_suffix(".png")
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    if path.suffix[1:].lower() not in formats:
        raise RuntimeError(
            f"cannot write a {path.suffix} plot; formats: {', '.join(sorted(formats))}"
        )
    return path


def _save(fig, path: str | Path, plt) -> Path:
    path = plot_path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
