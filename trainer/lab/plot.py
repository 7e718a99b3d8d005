"""``prefstudy plot``: learning curves of run directories, like the paper's Figures 2 and 3.

Each run directory holds ``config.json`` (algo, env, seed, feedback budget) and ``metrics.csv`` (one row per
evaluation). Runs with the same env and algorithm are seeds of one line: the line is their mean, the shaded band
one standard deviation over seeds (sample std, ddof=1; no band where fewer than two seeds cover a point). One panel
row per env, one panel per x axis: env steps, and feedback used (queries asked, skipped ones included, as the budget
counts them). matplotlib's object API on the Agg canvas; nothing here touches the server.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

X_AXES = ("steps", "feedback")
METRICS = {"success_rate": "success rate (%)", "true_return": "return (true reward)"}
NAMES = {
    "adloss": "ADLoss",
    "pebble": "PEBBLE",
    "sac": "SAC",
    "surf": "SURF",
    "rdynamics": "R dynamics",
    "l2embedding": "L2EmbeddingLoss",
    "bisim": "BISIM",
    "tloss": "TLoss",
    "adloss-tloss": "ADLoss+TLoss",
}
COLORS = {
    "adloss": "tab:red",
    "pebble": "tab:blue",
    "sac": "black",
    "surf": "tab:green",
    "rdynamics": "tab:orange",
    "l2embedding": "tab:purple",
    "bisim": "tab:brown",
    "tloss": "tab:pink",
    "adloss-tloss": "tab:olive",
}


@dataclass
class PlotOptions:
    """``prefstudy plot RUN_DIR...``: learning curves (mean and standard deviation over seeds, one line per
    algorithm) of run directories written by ``prefstudy train``; runs with the same algo and env are seeds."""

    out: str = "learning-curves.png"
    """PNG file to write."""
    x: str = "both"
    """x axis: steps (env steps), feedback (feedback used), or both (two panels side by side)."""
    metric: str = "success_rate"
    """y axis: success_rate or true_return (mean return of the evaluation episodes)."""
    dpi: int = 120
    """Resolution of the PNG."""


@dataclass
class RunCurve:
    """The evaluations of one run directory."""

    path: Path
    algo: str
    variant: str
    env: str
    seed: int
    feedback_budget: int | None
    step: np.ndarray
    feedback: np.ndarray
    value: np.ndarray


@dataclass
class MeanCurve:
    """Seeds of one (env, algo) on a common grid; ``std`` is NaN where fewer than two seeds cover a point."""

    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    seeds: int


def load_run(run_dir: str | Path, metric: str = "success_rate") -> RunCurve:
    path = Path(run_dir)
    cfg_path, metrics_path = path / "config.json", path / "metrics.csv"
    if not cfg_path.is_file() or not metrics_path.is_file():
        raise ValueError(f"{path}: not a run directory (config.json and metrics.csv expected)")
    cfg = json.loads(cfg_path.read_text())
    if "algo" not in cfg or "env" not in cfg:
        raise ValueError(f"{cfg_path}: no algo or env")
    with metrics_path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get(metric) not in (None, "")]
    if not rows:
        raise ValueError(f"{metrics_path}: no evaluation with {metric}")
    rows.sort(key=lambda r: int(r["step"]))
    budget = cfg.get("feedback_budget")
    return RunCurve(
        path=path,
        algo=str(cfg["algo"]),
        variant=variant_of_run(path, cfg),
        env=str(cfg["env"]),
        seed=int(cfg.get("seed", 0)),
        feedback_budget=int(budget) if budget is not None else None,
        step=np.array([int(r["step"]) for r in rows], dtype=np.int64),
        feedback=np.array([int(r.get("feedback_used") or 0) for r in rows], dtype=np.int64),
        value=np.array([float(r[metric]) for r in rows], dtype=np.float64),
    )


def variant_of_run(path: Path, cfg: dict) -> str:
    """The line a run belongs to: the sweep's variant (``run.json``: algorithm, teacher, ablation values) when there
    is one; else the algorithm, with the teacher when it is not the oracle."""
    meta = path / "run.json"
    if meta.is_file():
        variant = json.loads(meta.read_text()).get("variant")
        if variant:
            return str(variant)
    algo, teacher = str(cfg["algo"]), str(cfg.get("teacher", "oracle"))
    return algo if algo == "sac" or teacher == "oracle" else f"{algo}-{teacher}"


def group_runs(runs: Sequence[RunCurve]) -> dict[str, dict[str, list[RunCurve]]]:
    """env -> variant -> its seeds, in the order first given."""
    groups: dict[str, dict[str, list[RunCurve]]] = {}
    for r in runs:
        groups.setdefault(r.env, {}).setdefault(r.variant, []).append(r)
    return groups


def name_of(variant: str) -> str:
    algo, _, rest = variant.partition("-")
    if variant in NAMES:
        return NAMES[variant]
    return f"{NAMES.get(algo, algo)} {rest}".strip()


def color_of(variant: str, taken: set[str]) -> str | None:
    """The algorithm's colour for its plain variant; other variants of it get the next free tab colour."""
    color = COLORS.get(variant)
    if color is None or color in taken:
        free = [
            c for c in ("tab:cyan", "tab:olive", "tab:gray", "tab:pink", "tab:purple", "tab:brown") if c not in taken
        ]
        color = free[0] if free else None
    if color is not None:
        taken.add(color)
    return color


def seed_stats(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample std (ddof=1) over seeds (axis 0) ignoring NaN; std NaN where fewer than two seeds."""
    n = np.sum(~np.isnan(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(values, axis=0) / n
        sq = np.nansum((values - mean) ** 2, axis=0)
        std = np.where(n >= 2, np.sqrt(sq / np.maximum(n - 1, 1)), np.nan)
    return mean, std


def over_steps(seeds: Sequence[RunCurve]) -> MeanCurve:
    """Seeds interpolated linearly onto the union of their evaluation steps, each only within its own range."""
    grid = np.unique(np.concatenate([s.step for s in seeds]))
    values = np.full((len(seeds), len(grid)), np.nan)
    for i, s in enumerate(seeds):
        inside = (grid >= s.step[0]) & (grid <= s.step[-1])
        values[i, inside] = np.interp(grid[inside], s.step, s.value)
    mean, std = seed_stats(values)
    return MeanCurve(grid.astype(np.float64), mean, std, len(seeds))


def over_feedback(seeds: Sequence[RunCurve]) -> MeanCurve | None:
    """Per seed, the last evaluation at each amount of feedback used (what that much feedback achieved before more
    came), held until the next amount; the mean over seeds on the union of amounts. None when no seed's feedback
    changes (SAC learns from the true reward and uses none)."""
    per_seed = []
    for s in seeds:
        amounts, last = np.unique(s.feedback[::-1], return_index=True)
        per_seed.append((amounts, s.value[::-1][last]))  # reversed: the first hit is the last evaluation
    if all(len(a) < 2 for a, _ in per_seed):
        return None
    grid = np.unique(np.concatenate([a for a, _ in per_seed]))
    values = np.full((len(seeds), len(grid)), np.nan)
    for i, (amounts, vals) in enumerate(per_seed):
        inside = (grid >= amounts[0]) & (grid <= amounts[-1])
        idx = np.searchsorted(amounts, grid[inside], side="right") - 1
        values[i, inside] = vals[idx]
    mean, std = seed_stats(values)
    return MeanCurve(grid.astype(np.float64), mean, std, len(seeds))


def label_of(variant: str, seeds: int) -> str:
    return f"{name_of(variant)} ({seeds} seed{'s' if seeds != 1 else ''})"


def draw(ax: Axes, curve: MeanCurve, algo: str, color: str | None, steps: bool) -> None:
    style = "default" if not steps else "steps-post"
    ax.plot(curve.x, curve.mean, color=color, lw=1.8, drawstyle=style, label=label_of(algo, curve.seeds))
    band = ~np.isnan(curve.std)
    if band.any():
        lo, hi = curve.mean - curve.std, curve.mean + curve.std
        ax.fill_between(
            curve.x, lo, hi, where=band, color=ax.lines[-1].get_color(), alpha=0.2, lw=0, step="post" if steps else None
        )


def env_title(env: str, runs: dict[str, list[RunCurve]]) -> str:
    name = env.split("/", 1)[-1]
    budgets = sorted(
        {r.feedback_budget for seeds in runs.values() for r in seeds if r.algo != "sac" and r.feedback_budget}
    )
    return f"{name} / {', '.join(str(b) for b in budgets)} feedback" if budgets else name


def plot_runs(run_dirs: Sequence[str | Path], x: str = "both", metric: str = "success_rate") -> Figure:
    """The learning-curve figure of ``run_dirs``: a row of panels per env (x: steps, feedback, or both), a line per
    algorithm (mean over its seeds) with a shaded standard deviation."""
    if x not in (*X_AXES, "both"):
        raise ValueError(f"--x must be steps, feedback or both, not {x!r}")
    if metric not in METRICS:
        raise ValueError(f"--metric must be one of {', '.join(METRICS)}, not {metric!r}")
    if not run_dirs:
        raise ValueError("no run directory given")
    groups = group_runs([load_run(d, metric) for d in run_dirs])
    axes_x = list(X_AXES) if x == "both" else [x]
    fig = Figure(figsize=(5.0 * len(axes_x), 3.4 * len(groups)), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(len(groups), len(axes_x), squeeze=False)
    for row, (env, algos) in zip(grid, groups.items(), strict=True):
        taken: set[str] = {COLORS[v] for v in algos if v in COLORS}
        colors = {v: COLORS[v] if v in COLORS else color_of(v, taken) for v in algos}
        for ax, kind in zip(row, axes_x, strict=True):
            for algo, seeds in algos.items():
                if kind == "steps":
                    draw(ax, over_steps(seeds), algo, colors[algo], steps=False)
                else:
                    curve = over_feedback(seeds)
                    if curve is not None:
                        draw(ax, curve, algo, colors[algo], steps=True)
            ax.set_title(env_title(env, algos), fontsize=10)
            ax.set_xlabel("environment steps" if kind == "steps" else "feedback used (queries)")
            ax.set_ylabel(METRICS[metric])
            if metric == "success_rate":
                ax.set_ylim(-3, 103)  # metrics.csv holds success in percent
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=8, loc="best")
            else:
                ax.text(0.5, 0.5, "no feedback used", transform=ax.transAxes, ha="center", va="center", color="0.4")
    return fig


def plot_command(opts: PlotOptions, run_dirs: Sequence[str | Path]) -> Path:
    fig = plot_runs(run_dirs, x=opts.x, metric=opts.metric)
    out = Path(opts.out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out must be a .png file, not {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=opts.dpi)
    return out


def count_lines(fig: Figure) -> list[int]:
    """Labelled lines (one per algorithm) in each panel of a figure made by :func:`plot_runs`."""
    return [sum(not str(line.get_label()).startswith("_") for line in ax.get_lines()) for ax in fig.axes]
