"""Trainer commands: ``prefstudy train``, ``render``, ``plot``. Options are generated from each command's config
dataclass: one ``--flag`` per field, its type from the annotation, its help from the field's docstring."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import sys
import textwrap
import types
import typing
from functools import cache
from typing import Any


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The string literal under each field of a dataclass (attribute docstrings are not kept at run time)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _base_type(annotation: Any) -> type:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(args[0])
    return annotation if isinstance(annotation, type) else str


def parser_for(cls: type, prog: str) -> argparse.ArgumentParser:
    """An argparse parser with one option per dataclass field of ``cls``."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=(cls.__doc__ or "").strip(),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kind = _base_type(hints[f.name])
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if required else f.default
        help_ = docs.get(f.name, "")
        if required:
            p.add_argument(flag, type=kind, required=True, help=help_, metavar=kind.__name__.upper())
        elif kind is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        else:
            p.add_argument(flag, type=kind, default=default, help=help_, metavar=kind.__name__.upper())
    return p


def config_from_args(cls: type, argv: list[str], prog: str) -> Any:
    ns = parser_for(cls, prog).parse_args(argv)
    return cls(**vars(ns))


def train_main(argv: list[str]) -> int:
    from trainer.pebble import TrainConfig, resolve, train

    cfg = config_from_args(TrainConfig, argv, "prefstudy train")
    try:
        resolve(cfg)
    except ValueError as e:
        print(f"prefstudy train: error: {e}", file=sys.stderr)
        return 2
    run_dir = train(cfg)
    print(f"run directory: {run_dir} (config.json, metrics.csv, feedback.csv, checkpoint.pt)")
    return 0


def render_main(argv: list[str]) -> int:
    from trainer.render import RenderCommand, render_command

    cmd = config_from_args(RenderCommand, argv, "prefstudy render")
    try:
        out = render_command(cmd)
    except ValueError as e:
        print(f"prefstudy render: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def worker_main(argv: list[str]) -> int:
    import logging

    from trainer.worker import WorkerConfig, run_worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not a line per heartbeat; failures still show
    cfg = config_from_args(WorkerConfig, argv, "prefstudy worker")
    try:
        return run_worker(cfg)
    except KeyboardInterrupt:
        return 0


def labeller_main(argv: list[str]) -> int:
    from trainer.labeller import LabellerConfig, run_labeller

    cfg = config_from_args(LabellerConfig, argv, "prefstudy oracle-labeller")
    try:
        results = run_labeller(cfg)
    except ValueError as e:
        print(f"prefstudy oracle-labeller: error: {e}", file=sys.stderr)
        return 2
    for r in results:
        print(f"{r.pid}: {r.labels} labels over {r.sessions} sessions ({r.finish})")
    return 0 if all(r.finish == "finished" for r in results) else 1


def plot_main(argv: list[str]) -> int:
    from trainer.plot import PlotOptions, plot_command

    p = parser_for(PlotOptions, "prefstudy plot")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories (config.json, metrics.csv)")
    ns = vars(p.parse_args(argv))
    run_dirs = ns.pop("run_dirs")
    try:
        out = plot_command(PlotOptions(**ns), run_dirs)
    except (ValueError, OSError) as e:
        print(f"prefstudy plot: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def sweep_main(argv: list[str]) -> int:
    from trainer.sweep import SweepOptions, run_sweep

    p = parser_for(SweepOptions, "prefstudy sweep")
    p.add_argument("spec", metavar="SPEC", help="TOML grid spec, for example bench/protocols/smoke.toml")
    ns = vars(p.parse_args(argv))
    spec = ns.pop("spec")
    try:
        return run_sweep(spec, SweepOptions(**ns))
    except ValueError as e:
        print(f"prefstudy sweep: error: {e}", file=sys.stderr)
        return 2


def report_main(argv: list[str]) -> int:
    from trainer.report import ReportOptions, report_command

    p = parser_for(ReportOptions, "prefstudy report")
    p.add_argument("results", metavar="RESULTS_DIR", help="a sweep's results directory (or any directory of runs)")
    ns = vars(p.parse_args(argv))
    results = ns.pop("results")
    try:
        out = report_command(results, ReportOptions(**ns))
    except (ValueError, OSError) as e:
        print(f"prefstudy report: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


COMMANDS = {
    "train": train_main,
    "sweep": sweep_main,
    "report": report_main,
    "render": render_main,
    "worker": worker_main,
    "oracle-labeller": labeller_main,
    "plot": plot_main,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: prefstudy {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[argv[0]](argv[1:])
