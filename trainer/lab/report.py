"""``prefstudy report RESULTS_DIR``: what a sweep found, as Markdown tables and PNG learning curves.

Per task, one table row per variant (algorithm, teacher, ablation value) over its seeds:

- final success: the last evaluation's success rate (percent), mean and sample standard deviation (ddof=1) over seeds;
- AUC: the area under the success curve divided by the steps it spans (the mean success rate over training, percent),
  trapezoidal between evaluations;
- feedback to reach 50% / 80% of SAC's final success: for each seed the feedback used (queries asked, as the budget
  counts them) at the first evaluation whose success reaches that fraction of the task's mean final SAC success; the
  mean over the seeds that got there, with how many did. SAC learns from the true reward: it is the yardstick.

The same table is given for the evaluation episodes' true return (the task's reward, which the agent never sees in
the preference runs): at CPU scale the success rate often stays at 0 while the return already tells the algorithms
apart. Next to the tables: ``summary.csv`` (one row per run, both metrics) and ``curves-<task>.png`` /
``curves-<task>-return.png`` (success and return against env steps and against feedback, mean and standard deviation
over seeds, like the paper's Figures 2 and 3). Below each table, every preference-based variant is compared with
PEBBLE (the backbone) seed by seed: runs with the same seed share their random start, so the per-seed difference
(variant minus PEBBLE) of the final value and of the AUC is given as its mean with a 95% confidence interval
(Student's t over the pairs) and how many seeds it is ahead in. Any directory holding run
directories (``config.json`` + ``metrics.csv``) works; a sweep's ``run.json`` names each run's variant.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainer.lab.plot import load_run, name_of, plot_runs


@dataclass
class ReportOptions:
    """``prefstudy report RESULTS_DIR``: Markdown tables (final success, feedback to reach 50%/80% of SAC's final
    success, area under the success curve) and PNG learning curves of a sweep's runs."""

    out: str | None = None
    """Directory for report.md, summary.csv and curves-<task>.png (default: RESULTS_DIR itself)."""
    dpi: int = 110
    """Resolution of the PNGs."""
    include_unfinished: bool = False
    """Put runs that have not reached their last step into the tables and curves (default: list them apart)."""
    against: str | None = None
    """Another results directory to pair with, run by run: each run here against the run of the same task, variant
    and seed there (for example the same protocol in bfloat16 against float32). Adds a section with the paired
    differences, the settings the paired runs differ in, and curves-against-<task>.png."""


@dataclass
class RunResult:
    path: Path
    task: str
    variant: str
    algo: str
    seed: int
    finished: bool
    steps: int
    feedback_used: int
    final: float
    auc: float
    step: np.ndarray
    feedback: np.ndarray
    values: np.ndarray


def auc_of(step: np.ndarray, value: np.ndarray) -> float:
    """Mean of a piecewise-linear curve over the steps it spans (its only point when there is one)."""
    if len(step) == 1:
        return float(value[0])
    return float(np.trapezoid(value, step) / (step[-1] - step[0]))


def feedback_to_reach(r: RunResult, threshold: float) -> int | None:
    """Feedback used at the first evaluation whose value is >= threshold; None if never."""
    hit = np.nonzero(r.values >= threshold)[0]
    return int(r.feedback[hit[0]]) if len(hit) else None


METRIC_TEXT = {"success_rate": ("success", "%"), "true_return": ("return", "")}


def run_dirs(results: Path) -> list[tuple[Path, bool]]:
    """Every run directory (config.json + metrics.csv) under results, and whether it reached its last step."""
    if not results.is_dir():
        raise ValueError(f"{results}: no such directory")
    out = []
    for cfg_path in sorted(results.rglob("config.json")):
        d = cfg_path.parent
        if not (d / "metrics.csv").is_file():
            continue
        cfg = json.loads(cfg_path.read_text())
        summary = d / "summary.json"
        out.append((d, summary.is_file() and json.loads(summary.read_text()).get("step") == cfg.get("steps")))
    return out


def find_runs(results: Path, metric: str = "success_rate") -> list[RunResult]:
    runs = []
    for d, finished in run_dirs(results):
        try:
            curve = load_run(d, metric)
        except ValueError:
            if finished:
                raise
            continue  # started, no evaluation yet: listed with the unfinished runs
        runs.append(
            RunResult(
                path=d,
                task=curve.env.split("/", 1)[-1],
                variant=curve.variant,
                algo=curve.algo,
                seed=curve.seed,
                finished=finished,
                steps=int(curve.step[-1]),
                feedback_used=int(curve.feedback[-1]),
                final=float(curve.value[-1]),
                auc=auc_of(curve.step, curve.value),
                step=curve.step,
                feedback=curve.feedback,
                values=curve.value,
            )
        )
    if not runs:
        raise ValueError(f"{results}: no run directories (config.json + metrics.csv) under it")
    return runs


def mean_std(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else math.nan


def fmt_ms(values: list[float]) -> str:
    m, s = mean_std(values)
    return f"{m:.1f}" if math.isnan(s) else f"{m:.1f} ± {s:.1f}"


def fmt_reach(hits: list[int | None]) -> str:
    got = [h for h in hits if h is not None]
    if not got:
        return f"not reached (0/{len(hits)})"
    return f"{np.mean(got):.0f} ({len(got)}/{len(hits)})"


ORDER = ("sac", "pebble", "surf", "adloss")


def variant_key(v: str) -> tuple[int, str]:
    algo = v.split("-", 1)[0]
    return (ORDER.index(algo) if algo in ORDER else len(ORDER), v)


def task_table(task: str, runs: list[RunResult], metric: str) -> tuple[list[str], dict[str, list[RunResult]]]:
    word, unit = METRIC_TEXT[metric]
    by_variant: dict[str, list[RunResult]] = {}
    for r in sorted(runs, key=lambda r: (variant_key(r.variant), r.seed)):
        by_variant.setdefault(r.variant, []).append(r)
    sac = by_variant.get("sac", [])
    sac_final = mean_std([r.final for r in sac])[0] if sac else math.nan
    lines = [f"#### {task}: {word}", ""]
    if not sac:
        lines.append(f"No SAC runs for this task: the feedback-to-reach columns need SAC's final {word}.")
    elif sac_final <= 0:
        lines.append(f"SAC's final {word} is {sac_final:.1f}{unit}: the feedback-to-reach columns are not defined.")
    else:
        lines.append(
            f"SAC's final {word} (mean over {len(sac)} seeds): {sac_final:.1f}{unit}; 50% of it is "
            f"{sac_final / 2:.1f}{unit}, 80% is {0.8 * sac_final:.1f}{unit}."
        )
    lines += [
        "",
        f"| variant | seeds | steps | final {word} | AUC (mean {word} over training) | feedback to 50% of SAC | "
        f"feedback to 80% of SAC | final {word} per seed |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for variant, rs in by_variant.items():
        unfinished = sum(not r.finished for r in rs)
        seeds = f"{len(rs)}" + (f" ({unfinished} unfinished)" if unfinished else "")
        if variant == "sac" or not sac or sac_final <= 0:
            r50 = r80 = "—"
        else:
            r50 = fmt_reach([feedback_to_reach(r, 0.5 * sac_final) for r in rs])
            r80 = fmt_reach([feedback_to_reach(r, 0.8 * sac_final) for r in rs])
        per_seed = ", ".join(f"{r.final:.0f}" for r in rs)
        steps = "/".join(sorted({f"{r.steps:,}" for r in rs}))
        lines.append(
            f"| {name_of(variant)} | {seeds} | {steps} | {fmt_ms([r.final for r in rs])} | "
            f"{fmt_ms([r.auc for r in rs])} | {r50} | {r80} | {per_seed} |"
        )
    lines.append("")
    return lines, by_variant


@dataclass
class Paired:
    n: int
    mean: float
    low: float
    high: float
    ahead: int


def paired_diff(variant: list[float], baseline: list[float]) -> Paired:
    """Per-seed differences variant - baseline: mean, two-sided 95% t interval (nan with one pair), seeds ahead."""
    from scipy.stats import t

    d = np.asarray(variant, dtype=np.float64) - np.asarray(baseline, dtype=np.float64)
    n = len(d)
    m = float(d.mean())
    if n < 2:
        return Paired(n, m, math.nan, math.nan, int((d > 0).sum()))
    half = float(t.ppf(0.975, n - 1) * d.std(ddof=1) / math.sqrt(n))
    return Paired(n, m, m - half, m + half, int((d > 0).sum()))


def fmt_paired(p: Paired) -> str:
    ci = "" if math.isnan(p.low) else f" [{p.low:+.1f}, {p.high:+.1f}]"
    return f"{p.mean:+.1f}{ci}"


def paired_table(word: str, by_variant: dict[str, list[RunResult]]) -> list[str]:
    """Each preference variant against PEBBLE on the seeds both have."""
    base = {r.seed: r for r in by_variant.get("pebble", [])}
    rows = []
    for variant, rs in by_variant.items():
        if variant in ("sac", "pebble"):
            continue
        pairs = [(r, base[r.seed]) for r in rs if r.seed in base]
        if not pairs:
            continue
        fin = paired_diff([a.final for a, _ in pairs], [b.final for _, b in pairs])
        auc = paired_diff([a.auc for a, _ in pairs], [b.auc for _, b in pairs])
        seeds = ", ".join(str(a.seed) for a, _ in pairs)
        rows.append(
            f"| {name_of(variant)} | {fin.n} ({seeds}) | {fmt_paired(fin)} | {fin.ahead}/{fin.n} | "
            f"{fmt_paired(auc)} | {auc.ahead}/{auc.n} |"
        )
    if not rows:
        return []
    return [
        "Paired by seed against PEBBLE (variant minus PEBBLE, mean [95% t interval]; an interval that spans 0 "
        "means these seeds cannot tell the two apart):",
        "",
        f"| variant | pairs (seeds) | Δ final {word} | ahead in final | Δ AUC | ahead in AUC |",
        "| --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
    ]


def reach_text(r: RunResult, sac_final: float, frac: float) -> str:
    if r.variant == "sac" or not sac_final > 0:
        return ""
    hit = feedback_to_reach(r, frac * sac_final)
    return "" if hit is None else str(hit)


def write_summary_csv(
    path: Path, per_metric: dict[str, list[RunResult]], sac_final: dict[tuple[str, str], float]
) -> None:
    cols = ["task", "variant", "seed", "finished", "steps", "feedback_used"]
    for metric in per_metric:
        cols += [
            f"final_{metric}",
            f"auc_{metric}",
            f"feedback_to_50pct_sac_{metric}",
            f"feedback_to_80pct_sac_{metric}",
        ]
    cols.append("run_dir")
    rows: dict[Path, dict[str, object]] = {}
    for metric, runs in per_metric.items():
        for r in runs:
            row = rows.setdefault(
                r.path,
                {"task": r.task, "variant": r.variant, "seed": r.seed, "finished": int(r.finished), "steps": r.steps,
                 "feedback_used": r.feedback_used, "run_dir": str(r.path)},
            )  # fmt: skip
            sf = sac_final.get((r.task, metric), math.nan)
            row[f"final_{metric}"] = f"{r.final:.2f}"
            row[f"auc_{metric}"] = f"{r.auc:.2f}"
            row[f"feedback_to_50pct_sac_{metric}"] = reach_text(r, sf, 0.5)
            row[f"feedback_to_80pct_sac_{metric}"] = reach_text(r, sf, 0.8)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for row in sorted(rows.values(), key=lambda x: (str(x["task"]), variant_key(str(x["variant"])), x["seed"])):
            w.writerow(row)


def observation_modes(results: Path) -> str:
    """The Meta-World observation modes of the runs under ``results`` with how many runs each ("" without
    Meta-World runs); a config.json from before the option existed counts as goal-observable, as those runs were."""
    counts: dict[str, int] = {}
    for d, _ in run_dirs(results):
        cfg = json.loads((d / "config.json").read_text())
        if str(cfg.get("env", "")).startswith("metaworld/"):
            mode = str(cfg.get("metaworld_obs", "goal-observable"))
            counts[mode] = counts.get(mode, 0) + 1
    return ", ".join(f"{m} ({n} runs)" for m, n in sorted(counts.items()))


def report_command(results_dir: str | Path, opts: ReportOptions) -> Path:
    results = Path(results_dir)
    out = Path(opts.out) if opts.out else results
    out.mkdir(parents=True, exist_ok=True)
    per_metric = {m: find_runs(results, m) for m in METRIC_TEXT}
    unfinished = sorted(str(d.relative_to(results)) for d, finished in run_dirs(results) if not finished)
    if not opts.include_unfinished:
        per_metric = {m: [r for r in runs if r.finished] for m, runs in per_metric.items()}
        if not per_metric["success_rate"]:
            raise ValueError(f"{results}: no finished run yet (--include-unfinished shows the runs so far)")
    lines = [f"# Report: {results}", ""]
    meta_path = results / "sweep.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        lines += [f"Sweep `{meta.get('spec', '?')}`; machine: {meta.get('machine', '?')}.", ""]
    log = results / "sweep-log.csv"
    if log.is_file():
        with log.open(newline="") as f:
            rows = list(csv.DictReader(f))
        wall = sum(float(r["wall_s"]) for r in rows if r.get("wall_s"))
        lines += [
            f"Run time summed over runs (sweep-log.csv): {wall / 3600:.2f} h over {len(rows)} run executions.",
            "",
        ]
    modes = observation_modes(results)
    if modes:
        lines += [f"Meta-World observation mode: {modes} (`--metaworld-obs`, from each run's config.json).", ""]
    lines += [
        "Success (percent) and true-reward return over each run's evaluation episodes (deterministic actions); "
        "mean ± sample standard deviation over seeds. Feedback columns: queries used when a seed first reached that "
        "fraction of SAC's final value, mean over the seeds that reached it (how many of them did).",
        "",
    ]
    sac_final: dict[tuple[str, str], float] = {}
    tasks = sorted({r.task for r in per_metric["success_rate"]})
    for task in tasks:
        lines += [f"### {task}", ""]
        for metric, runs in per_metric.items():
            task_runs = [r for r in runs if r.task == task]
            table, by_variant = task_table(task, task_runs, metric)
            if "sac" in by_variant:
                sac_final[(task, metric)] = mean_std([r.final for r in by_variant["sac"]])[0]
            suffix = "" if metric == "success_rate" else "-return"
            png = out / f"curves-{task}{suffix}.png"
            fig = plot_runs([r.path for r in task_runs], x="both", metric=metric)
            fig.savefig(png, format="png", dpi=opts.dpi)
            table += paired_table(METRIC_TEXT[metric][0], by_variant)
            lines += [*table, f"![{task} learning curves: {METRIC_TEXT[metric][0]}]({png.name})", ""]
    write_summary_csv(out / "summary.csv", per_metric, sac_final)
    if unfinished:
        verb = "included above" if opts.include_unfinished else "left out of the tables and curves"
        lines += [f"Runs not finished ({len(unfinished)}, {verb}): " + ", ".join(f"`{u}`" for u in unfinished), ""]
    if opts.against:
        lines += against_section(per_metric, Path(opts.against), out, opts.dpi)
    lines += ["Per-run figures: `summary.csv`.", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


# ---------------------------------------------------------------------------------------------------------------
# --against: two results directories paired run by run
# ---------------------------------------------------------------------------------------------------------------

IGNORED_KEYS = {"out", "run_dir", "resume", "threads", "progress", "checkpoint_every", "tensorboard"}
"""config.json keys that never change what a run learns: left out of the list of what the paired runs differ in."""


def config_differences(a: Path, b: Path) -> dict[str, tuple[object, object]]:
    """The config.json keys (other than :data:`IGNORED_KEYS`) whose values differ between two run directories; a
    key only one of them has counts as differing (None on the other side)."""
    ca, cb = json.loads((a / "config.json").read_text()), json.loads((b / "config.json").read_text())
    return {
        k: (ca.get(k), cb.get(k)) for k in sorted(set(ca) | set(cb)) if k not in IGNORED_KEYS and ca.get(k) != cb.get(k)
    }


def against_section(per_metric: dict[str, list[RunResult]], against: Path, out: Path, dpi: int) -> list[str]:
    """Markdown lines pairing every run of ``per_metric`` with the run of the same task, variant and seed under
    ``against``: per task, variant and metric the per-seed difference (this minus that) of the final value and the
    AUC with a 95% t interval, the config keys the pairs differ in, and a PNG of both mean curves."""
    theirs = {m: {(r.task, r.variant, r.seed): r for r in find_runs(against, m) if r.finished} for m in per_metric}
    lines = [
        f"## Paired against `{against}`",
        "",
        f"Each run here against the finished run of the same task, variant and seed in `{against}` (this minus "
        "that; mean [95% t interval] over the seeds both have; an interval that spans 0 means these seeds cannot "
        "tell the two apart).",
        "",
    ]
    differ: dict[str, set[str]] = {}
    tasks = sorted({r.task for r in per_metric["success_rate"]})
    for task in tasks:
        rows = []
        pairs_by_metric: dict[str, dict[str, list[tuple[RunResult, RunResult]]]] = {}
        for metric, runs in per_metric.items():
            word = METRIC_TEXT[metric][0]
            by_variant: dict[str, list[tuple[RunResult, RunResult]]] = {}
            for r in sorted(runs, key=lambda r: (variant_key(r.variant), r.seed)):
                other = theirs[metric].get((r.task, r.variant, r.seed))
                if r.task == task and other is not None:
                    by_variant.setdefault(r.variant, []).append((r, other))
            pairs_by_metric[metric] = by_variant
            for variant, pairs in by_variant.items():
                for a, b in pairs:
                    for k, (va, vb) in config_differences(a.path, b.path).items():
                        differ.setdefault(k, set()).add(f"{va!r} here, {vb!r} there")
                fin = paired_diff([a.final for a, _ in pairs], [b.final for _, b in pairs])
                auc = paired_diff([a.auc for a, _ in pairs], [b.auc for _, b in pairs])
                seeds = ", ".join(str(a.seed) for a, _ in pairs)
                rows.append(
                    f"| {name_of(variant)} | {word} | {fin.n} ({seeds}) | {fmt_paired(fin)} | {fin.ahead}/{fin.n} | "
                    f"{fmt_paired(auc)} | {auc.ahead}/{auc.n} |"
                )
        if not rows:
            lines += [f"### {task}", "", f"No run of {task} here has a finished partner there.", ""]
            continue
        png = out / f"curves-against-{task}.png"
        plot_against(task, pairs_by_metric, png, dpi)
        lines += [
            f"### {task}",
            "",
            "| variant | metric | pairs (seeds) | Δ final | ahead in final | Δ AUC | ahead in AUC |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            *rows,
            "",
            f"![{task}: this directory's runs (solid) against {against.name}'s (dashed)]({png.name})",
            "",
        ]
    if differ:
        lines += ["Settings the paired runs differ in (config.json):", ""]
        lines += [f"- `{k}`: " + "; ".join(sorted(v)) for k, v in sorted(differ.items())]
        lines.append("")
    return lines


def plot_against(
    task: str, pairs_by_metric: dict[str, dict[str, list[tuple[RunResult, RunResult]]]], png: Path, dpi: int
) -> None:
    """One panel per metric: per variant the mean curve over the paired seeds, this side solid, the other dashed,
    against env steps (each side on its own evaluation steps)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0 * len(pairs_by_metric), 3.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(pairs_by_metric), squeeze=False)[0]
    for ax, (metric, by_variant) in zip(axes, pairs_by_metric.items(), strict=True):
        for i, (variant, pairs) in enumerate(by_variant.items()):
            color = f"C{i}"
            for side, style, label in ((0, "-", "here"), (1, "--", "there")):
                runs = [p[side] for p in pairs]
                steps = runs[0].step
                if all(len(r.step) == len(steps) and np.array_equal(r.step, steps) for r in runs):
                    mean = np.mean([r.values for r in runs], axis=0)
                    ax.plot(steps, mean, style, color=color, label=f"{name_of(variant)} ({label}, {len(runs)} seeds)")
        ax.set_xlabel("env steps")
        ax.set_ylabel(METRIC_TEXT[metric][0] + (f" ({METRIC_TEXT[metric][1]})" if METRIC_TEXT[metric][1] else ""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{task}: paired runs, mean over seeds", fontsize=10)
    fig.savefig(png, format="png", dpi=dpi)
