"""Trainer commands: ``prefstudy train``, ``sweep``, ``report``, ``reward-bench``, ``render``, ``worker``,
``oracle-labeller``, ``plot``, ``fit-teacher``. Thin mains: options from each command's config dataclass
(trainer/options.py), the work elsewhere."""

from __future__ import annotations

import sys
from collections.abc import Callable

from trainer.options import config_from_args, parser_for


class CommandError(Exception):
    """A refusal to report as one ``prefstudy <cmd>: error: ...`` line (exit 2)."""


def refusals(command: str, body: Callable[[list[str]], int]) -> Callable[[list[str]], int]:
    """Run ``body``; a ValueError or OSError (bad option values, unreadable files) is one clear line and exit 2."""

    def run(argv: list[str]) -> int:
        try:
            return body(argv)
        except (CommandError, ValueError, OSError) as e:
            print(f"prefstudy {command}: error: {e}", file=sys.stderr)
            return 2

    return run


def train_main(argv: list[str]) -> int:
    from trainer.config import TrainConfig, resolve
    from trainer.pebble import train

    cfg = config_from_args(TrainConfig, argv, "prefstudy train")
    resolve(cfg)
    run_dir = train(cfg)
    print(f"run directory: {run_dir} (config.json, metrics.csv, feedback.csv, checkpoint.pt)")
    return 0


def render_main(argv: list[str]) -> int:
    from trainer.lab.clip import RenderCommand, render_command
    from trainer.render.encode import clip_sha256
    from trainer.render.settings import clip_frame_count

    cmd = config_from_args(RenderCommand, argv, "prefstudy render")
    out = render_command(cmd)
    print(f"wrote {out}  ({clip_frame_count(cmd.steps, cmd.fps)} frames, sha256 {clip_sha256(out)[:12]})")
    print(f"wrote {out.with_suffix('.png')}")
    return 0


def worker_main(argv: list[str]) -> int:
    import logging

    from trainer.study.worker import WorkerConfig, run_worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not a line per heartbeat; failures still show
    cfg = config_from_args(WorkerConfig, argv, "prefstudy worker")
    try:
        return run_worker(cfg)
    except KeyboardInterrupt:
        return 0


def labeller_main(argv: list[str]) -> int:
    from trainer.study.labeller import LabellerConfig, run_labeller

    cfg = config_from_args(LabellerConfig, argv, "prefstudy oracle-labeller")
    results = run_labeller(cfg)
    for r in results:
        controls = f", {r.controls} control pairs" if r.controls else ""  # gold and repeated pairs: not labels
        print(f"{r.pid}: {r.labels} labels over {r.sessions} sessions{controls} ({r.finish})")
    return 0 if all(r.finish == "finished" for r in results) else 1


def plot_main(argv: list[str]) -> int:
    from trainer.lab.plot import PlotOptions, plot_command

    p = parser_for(PlotOptions, "prefstudy plot")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (config.json, metrics.csv)")
    ns = vars(p.parse_args(argv))
    run_dirs = ns.pop("run_dirs")
    print(f"wrote {plot_command(PlotOptions(**ns), run_dirs)}")
    return 0


def sweep_main(argv: list[str]) -> int:
    from trainer.lab.sweep import SweepOptions, run_sweep

    p = parser_for(SweepOptions, "prefstudy sweep")
    p.add_argument("spec", metavar="SPEC", help="TOML grid spec, for example bench/protocols/smoke.toml")
    ns = vars(p.parse_args(argv))
    spec = ns.pop("spec")
    return run_sweep(spec, SweepOptions(**ns))


def report_main(argv: list[str]) -> int:
    from trainer.lab.report import ReportOptions, report_command

    p = parser_for(ReportOptions, "prefstudy report")
    p.add_argument("results", metavar="RESULTS_DIR", help="a sweep's results directory (or any directory of runs)")
    ns = vars(p.parse_args(argv))
    results = ns.pop("results")
    print(f"wrote {report_command(results, ReportOptions(**ns))}")
    return 0


def fit_teacher_main(argv: list[str]) -> int:
    from trainer.lab.fit_teacher import FitTeacherOptions, fit_teacher_command

    out = fit_teacher_command(config_from_args(FitTeacherOptions, argv, "prefstudy fit-teacher"))
    print(f"wrote {out} (use it as prefstudy train --teacher fitted:{out}[#participant])")
    return 0


def reward_bench_main(argv: list[str]) -> int:
    from trainer.lab.reward_bench import RewardBenchOptions, report_only, run_bench

    p = parser_for(RewardBenchOptions, "prefstudy reward-bench")
    p.add_argument("--report-only", action="store_true", help="redraw report.md and PNGs from --out's summary.csv")
    ns = vars(p.parse_args(argv))
    only = ns.pop("report_only")
    opts = RewardBenchOptions(**ns)
    print(f"wrote {report_only(opts) if only else run_bench(opts)}")
    return 0


COMMANDS: dict[str, Callable[[list[str]], int]] = {
    name: refusals(name, body)
    for name, body in {
        "train": train_main,
        "sweep": sweep_main,
        "report": report_main,
        "reward-bench": reward_bench_main,
        "render": render_main,
        "worker": worker_main,
        "oracle-labeller": labeller_main,
        "plot": plot_main,
        "fit-teacher": fit_teacher_main,
    }.items()
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: prefstudy {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[argv[0]](argv[1:])
