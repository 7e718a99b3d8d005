"""The reward bench's outputs: ``summary.csv`` (one row per task, method, seed and budget), ``report.md`` (tables
with 95% t intervals and paired differences against PEBBLE and SURF), ``paired.csv`` and ``curves-<task>.png``.

The runs themselves are in ``trainer/lab/reward_bench.py``; the metrics in ``trainer/lab/reward_metrics.py``.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from trainer.envs import DMC_TASKS
from trainer.lab.reward_metrics import Interval, labels_to_reach, t_interval

SUMMARY_COLUMNS = [
    "task",
    "method",
    "seed",
    "budget",
    "labels",
    "accuracy",
    "spearman",
    "auc",
    "epochs",
    "train_accuracy",
    "grad_ce",
    "grad_aux",
    "wall_s",
]
METRICS = {"accuracy": "held-out preference accuracy", "spearman": "Spearman of segment returns", "auc": "success AUC"}


def write_summary(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (exact(v) if isinstance(v, float) else v) for k, v in r.items()})


def exact(v: float) -> str:
    """A float as its shortest repr that reads back to the same value (whole numbers without ".0", as ints and floats
    of a row read back from the file are alike): --report-only redraws the run's own intervals to the last digit."""
    s = repr(v)
    return s[:-2] if s.endswith(".0") else s


def read_summary(path: Path) -> list[dict]:
    ints = ("seed", "budget", "labels")
    with path.open(newline="") as f:
        return [
            {k: (int(v) if k in ints else v if k in ("task", "method") else float(v)) for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def fmt_iv(iv: Interval, digits: int = 3, signed: bool = False) -> str:
    if iv.n == 0:
        return "—"
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    if math.isnan(iv.low):
        return f.format(iv.mean)
    return f"{f.format(iv.mean)} [{f.format(iv.low)}, {f.format(iv.high)}]"


def values(rows: list[dict], task: str, method: str, budget: int, metric: str) -> dict[int, float]:
    return {
        r["seed"]: r[metric]
        for r in rows
        if r["task"] == task and r["method"] == method and r["budget"] == budget and math.isfinite(r[metric])
    }


def verdict(iv: Interval) -> str:
    if iv.n < 2 or math.isnan(iv.low):
        return "?"
    return "better" if iv.low > 0 else "worse" if iv.high < 0 else "spans 0"


def write_report(out: Path, rows: list[dict], o: Any, methods: list[str], budgets: list[int], meta: dict) -> Path:
    """Write report.md (and paired.csv, the PNG curves) into ``out``; ``o`` is the run's ``RewardBenchOptions``
    (typed loosely: this module must not import reward_bench, which imports it)."""
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    dmc = [t for t in tasks if t in DMC_TASKS]
    metaworld = [t for t in tasks if t not in dmc]
    data_lines: list[str] = []
    if metaworld:
        data_lines.append(
            f"Data per ({'Meta-World task' if dmc else 'task'}, seed): {o.per_level} training and "
            f"{o.test_per_level} held-out trajectories of {o.episode_length} steps per behaviour level (scripted "
            f"expert, expert + N(0, 0.5^2), + N(0, 2^2), 50% and 85% random actions, random), and {o.ad_window} "
            f"rollouts of the action-distance policy (`{o.ad_level}`: the noisy expert stands for the agent's current "
            "policy); the three sets never share an object placement. "
        )
    for t in dmc:
        sac = meta.get("dmc_sac", {}).get(t, {})
        steps = ", ".join(map(str, sac.get("checkpoints", [])))
        data_lines.append(
            f"Data per ({t}, seed): {o.per_level} training and {o.test_per_level} held-out trajectories of "
            f"{o.episode_length} steps per behaviour level, the stochastic policies of one SAC run on the true reward "
            f"(seed {sac.get('seed', '?')}, {sac.get('depth', '?')} x {sac.get('hidden', '?')}, batch "
            f"{sac.get('batch_size', '?')}, lr {sac.get('lr', '?')}, {sac.get('seed_steps', '?')} random steps) kept "
            f"at {steps} env steps (latest first), the latest with 50% random actions, and random actions; "
            f"{o.ad_window} rollouts of the latest policy stand for the agent's current policy. Every reset draws a "
            "new heading and the policies sample their actions. Success (for the AUC) is the task's own flag "
            "(trainer/envs.py: the front-right toe at 0.25 m or higher with the torso upright). "
        )
    lines = [
        "# Reward bench",
        "",
        f"Tasks {', '.join(tasks)}; methods {', '.join(methods)}; {len(seeds)} seeds ({seeds[0]}..{seeds[-1]}); "
        f"budgets {', '.join(map(str, budgets))} labels; teacher `{o.teacher}`; query sampling `{o.sampling}` "
        "(first session uniform)" + (f"; Meta-World observation mode `{o.obs_mode}`." if metaworld else "."),
        "",
        "".join(data_lines) + "Segments of "
        f"{o.segment_length} steps; reward model: ensemble of {o.ensemble}, 3 x 256, minibatch {o.reward_batch}; "
        f"up to {o.reward_epochs} epochs per session with the 97% stop, SURF {o.surf_reward_update} epochs without "
        f"it; {o.eval_pairs} held-out pairs per seed. Sessions: "
        + (f"at most {o.queries_per_session} pairs" if o.queries_per_session else "one per budget step")
        + f". Wall time {meta['wall_s'] / 60:.1f} min on {meta['machine']}"
        + (f" (summed over the {len(meta['merged_from'])} merged runs)." if meta.get("merged_from") else "."),
        "",
        "Cells: mean over seeds [95% t interval]. Paired tables: method minus baseline on the same seed (same data, "
        "initial weights, uniform pairs and teacher draws); `better`/`worse` when the interval excludes 0, `spans 0` "
        "when these seeds cannot settle it (a narrow interval around 0 still bounds how large a difference can be).",
        "",
    ]
    summary_rows = []
    for task in tasks:
        lines += [f"## {task}", ""]
        lines += level_lines(meta.get("data", {}).get(task))
        for metric, title in METRICS.items():
            lines += [
                f"### {title}",
                "",
                "| method | " + " | ".join(f"{b} labels" for b in budgets) + " |",
                "| --- |" + " --- |" * len(budgets),
            ]
            for m in methods:
                cells = [fmt_iv(t_interval(list(values(rows, task, m, b, metric).values()))) for b in budgets]
                lines.append(f"| {m} | " + " | ".join(cells) + " |")
            lines.append("")
            for base in ("pebble", "surf"):
                if base not in methods:
                    continue
                others = [m for m in methods if m != base and not (base == "surf" and m == "pebble")]
                if not others:
                    continue
                lines += [
                    f"Paired against {base} ({metric}):",
                    "",
                    "| method | " + " | ".join(f"{b} labels" for b in budgets) + " |",
                    "| --- |" + " --- |" * len(budgets),
                ]
                for m in others:
                    cells = []
                    for b in budgets:
                        a, c = values(rows, task, m, b, metric), values(rows, task, base, b, metric)
                        common = sorted(set(a) & set(c))
                        iv = t_interval([a[s] - c[s] for s in common])
                        cells.append(f"{fmt_iv(iv, signed=True)} {verdict(iv)}")
                        summary_rows.append((task, metric, m, base, b, iv))
                    lines.append(f"| {m} | " + " | ".join(cells) + " |")
                lines.append("")
        lines += reach_lines(rows, task, methods, budgets)
        lines += grad_lines(rows, task, methods, budgets)
        png = out / f"curves-{task}.png"
        plot_task(rows, task, methods, budgets, png)
        lines += [f"![{task}: metrics against labels]({png.name})", ""]
    write_paired_csv(out / "paired.csv", summary_rows)
    lines += ["Per-seed figures: `summary.csv`; paired differences: `paired.csv`; options: `bench.json`.", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def level_lines(data: dict | None) -> list[str]:
    """The behaviour levels' mean true return per trajectory and fraction of trajectories reaching success, each
    the mean over seeds of the per-seed values (training and held-out trajectories)."""
    if not data:
        return []
    rets, sucs = data["return"], data["success"]
    lines = [
        f"Behaviour levels (training and held-out trajectories, mean over {len(rets)} seeds): true return per "
        "trajectory [min, max over seeds], fraction of trajectories reaching success:",
        "",
        "| level | true return | success |",
        "| --- | --- | --- |",
    ]
    for name in data["levels"]:
        r = [v[name] for v in rets.values() if name in v]
        s = [v[name] for v in sucs.values() if name in v]
        if r:
            lines.append(f"| {name} | {np.mean(r):.1f} [{np.min(r):.1f}, {np.max(r):.1f}] | {np.mean(s):.2f} |")
    return [*lines, ""]


def reach_lines(rows: list[dict], task: str, methods: list[str], budgets: list[int]) -> list[str]:
    if "pebble" not in methods:
        return []
    target = t_interval(list(values(rows, task, "pebble", budgets[-1], "accuracy").values())).mean
    if not math.isfinite(target):
        return []
    lines = [
        f"Labels to reach PEBBLE's mean held-out accuracy at {budgets[-1]} labels ({target:.3f}): on the mean curve "
        "(linear between budgets), and per seed (mean over the seeds that reach it, how many do):",
        "",
        "| method | mean curve | per seed |",
        "| --- | --- | --- |",
    ]
    for m in methods:
        curve = [t_interval(list(values(rows, task, m, b, "accuracy").values())).mean for b in budgets]
        hit = labels_to_reach(budgets, curve, target)
        seeds = sorted({r["seed"] for r in rows if r["task"] == task and r["method"] == m})
        per = []
        for s in seeds:
            c = [values(rows, task, m, b, "accuracy").get(s, math.nan) for b in budgets]
            per.append(labels_to_reach(budgets, c, target))
        got = [p for p in per if p is not None]
        mean_txt = f"{hit:.0f}" if hit is not None else f"not within {budgets[-1]}"
        per_txt = f"{np.mean(got):.0f} ({len(got)}/{len(per)})" if got else f"none (0/{len(per)})"
        lines.append(f"| {m} | {mean_txt} | {per_txt} |")
    return [*lines, ""]


def grad_lines(rows: list[dict], task: str, methods: list[str], budgets: list[int]) -> list[str]:
    """Median over seeds of the shared-layer gradient norms of the last update at each budget."""
    lines: list[str] = []
    for m in methods:
        sel = [r for r in rows if r["task"] == task and r["method"] == m and math.isfinite(r["grad_aux"])]
        if not sel:
            continue
        if not lines:
            lines = [
                "Shared-layer gradient norms of the last reward update at each budget (median over seeds): "
                "cross-entropy / auxiliary term (weighted as in Eq. 8):",
                "",
                "| method | " + " | ".join(f"{b} labels" for b in budgets) + " |",
                "| --- |" + " --- |" * len(budgets),
            ]
        cells = []
        for b in budgets:
            rb = [r for r in sel if r["budget"] == b]
            ce = float(np.median([r["grad_ce"] for r in rb])) if rb else math.nan
            ax = float(np.median([r["grad_aux"] for r in rb])) if rb else math.nan
            cells.append(f"{ce:.3g} / {ax:.3g}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return [*lines, ""] if lines else []


def write_paired_csv(path: Path, items: list[tuple]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "metric", "method", "baseline", "budget", "pairs", "mean_diff", "low", "high", "verdict"])
        for task, metric, m, base, b, iv in items:
            w.writerow(
                [task, metric, m, base, b, iv.n, f"{iv.mean:.6g}", f"{iv.low:.6g}", f"{iv.high:.6g}", verdict(iv)]
            )


def plot_task(rows: list[dict], task: str, methods: list[str], budgets: list[int], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.6))
    for ax, (metric, title) in zip(axes, METRICS.items(), strict=True):
        for m in methods:
            ivs = [t_interval(list(values(rows, task, m, b, metric).values())) for b in budgets]
            mean = np.array([iv.mean for iv in ivs])
            lo = np.array([iv.low for iv in ivs])
            hi = np.array([iv.high for iv in ivs])
            (line,) = ax.plot(budgets, mean, marker="o", ms=3, label=m)
            if np.isfinite(lo).any():
                ax.fill_between(budgets, lo, hi, color=line.get_color(), alpha=0.15, linewidth=0)
        if not any(np.isfinite(line.get_ydata()).any() for line in ax.get_lines()):
            ax.text(0.5, 0.5, "not defined for these seeds", ha="center", transform=ax.transAxes, fontsize=9)
        ax.set_xscale("log")
        ax.set_xlim(budgets[0] / 1.25, budgets[-1] * 1.25)
        ax.set_xticks(budgets, [str(b) for b in budgets])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_xlabel("labels")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task}: held-out reward-model quality (mean, 95% t interval over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
