"""``prefstudy``: a thin dispatcher over trainer/cli.py and server/cli.py."""

from __future__ import annotations

import io
import sys
from typing import TextIO

TRAINER_COMMANDS = (
    "train",
    "sweep",
    "report",
    "reward-bench",
    "render",
    "worker",
    "oracle-labeller",
    "plot",
    "fit-teacher",
)
SERVER_COMMANDS = ("serve", "up", "study", "export", "release")
HELP = """usage: prefstudy COMMAND ...

  train            run SAC, PEBBLE or ADLoss with a scripted teacher
  sweep            a grid of training runs from a TOML spec on Ray; skips finished runs, resumes killed ones
  report           Markdown tables and PNG learning curves of a sweep's results
  reward-bench     offline reward learning on scripted-expert trajectories: each method's held-out accuracy vs labels
  render           render a quick clip of an env
  worker           claim runs from a study server and train them with people's labels
  oracle-labeller  simulated participants labelling through the participant API
  plot             learning curves (success rate or return vs steps and feedback) of run directories, PNG
  serve            run the study server
  up               server + worker + demo study on SQLite (the embedded default)
  study create     create a study from a TOML or YAML file (checked first as by study check)
  study check      resolve every arm of a study file to its trainer config and print it, or say what is wrong
  study link       print a participant's signed study link (--study SLUG --pid ID)
  export           feedback counts (Table 6), labels or consent records as CSV or JSON
  release          a study's data as a dataset (Parquet pairs with segments, Minari, dataset card)
  fit-teacher      fit B-Pref teachers to each participant of a release (--release DIR) or study (--study SLUG)

prefstudy COMMAND --help shows a command's options."""


def check_study_file(path: str, out: TextIO | None = None) -> list[str]:
    """Each arm of the study file ``path`` (or the study itself, without arms) resolved to the trainer config its
    runs would get (``prefstudy train``'s checks, the env id among them); printed to ``out`` one arm a line. Returns
    the problems found (empty: every arm is fine). Here, not in server/: the server never imports the trainer."""
    out = out or sys.stdout  # looked up at the call: sys.stdout may have been replaced since import
    from pathlib import Path

    from fastapi import HTTPException
    from pydantic import ValidationError

    from server.cli import load_study_file
    from server.runs.models import Run
    from server.runs.service import run_config
    from server.studies.models import Study
    from server.studies.schemas import StudyCreate
    from server.studies.service import study_values
    from trainer.config import TrainConfig, resolve
    from trainer.study.worker import TRAIN_FIELDS, WORKER_OPTIONS

    try:
        data = StudyCreate(**load_study_file(Path(path)))
        study = Study(**study_values(data))
    except ValidationError as e:
        return [f"{path}: {e}"]
    except HTTPException as e:
        return [f"{path}: {e.detail}"]
    except (OSError, ValueError) as e:
        return [f"{path}: {e}"]
    problems = []
    for arm in [a["name"] for a in study.arms or []] or [None]:
        name = arm or data.slug
        cfg = run_config(study, Run(id=0, arm=arm, sequence=0))
        unknown = sorted(set(cfg) - TRAIN_FIELDS - WORKER_OPTIONS)
        try:
            if unknown:
                raise ValueError(f"unknown trainer options {', '.join(unknown)}")
            t = resolve(TrainConfig(**{k: v for k, v in cfg.items() if k in TRAIN_FIELDS}))
        except (TypeError, ValueError) as e:
            problems.append(f"{path}: arm {name!r}: {e}")
            print(f"{name}: error: {e}", file=out)
            continue
        print(
            f"{name}: {t.algo} on {t.env}, feedback budget {t.feedback_budget}, {t.queries_per_session} per session,"
            f" feedback every {t.feedback_every} steps, segments of {t.segment_length}, {t.steps} steps",
            file=out,
        )
    return problems


def study_check(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0].startswith("-"):
        print("usage: prefstudy study check FILE", file=sys.stderr)
        return 2
    problems = check_study_file(argv[0])
    for p in problems:
        print(f"prefstudy study check: {p}", file=sys.stderr)
    return 1 if problems else 0


def fit_teacher_of_study(argv: list[str]) -> int:
    """``prefstudy fit-teacher --study SLUG ...``: ``prefstudy release`` of the study into a temporary directory (the
    server's command, through this dispatcher: the trainer never imports the server), then ``fit-teacher --release``
    on it. Other options pass through."""
    import argparse
    import tempfile

    p = argparse.ArgumentParser(prog="prefstudy fit-teacher", add_help=False)
    p.add_argument("--study")
    p.add_argument("--release")
    p.add_argument("--out", default="teacher.json")
    p.add_argument("--force", action=argparse.BooleanOptionalAction, default=False)
    ns, rest = p.parse_known_args(argv)
    if ns.release:
        print("prefstudy fit-teacher: error: give --study SLUG or --release DIR, not both", file=sys.stderr)
        return 2
    from pathlib import Path

    if Path(ns.out).exists() and not ns.force:  # refused before the release is built (fit-teacher refuses it too)
        print(f"prefstudy fit-teacher: error: {ns.out} exists; give another --out, or --force", file=sys.stderr)
        return 2
    rest = [*rest, "--out", ns.out, *(["--force"] if ns.force else [])]
    with tempfile.TemporaryDirectory(prefix="prefstudy-fit-") as tmp:
        release_dir = f"{tmp}/release"
        rc = main(["release", "--study", ns.study, "--out", release_dir])
        if rc != 0:
            print(f"prefstudy fit-teacher: error: the release of study {ns.study!r} failed (above)", file=sys.stderr)
            return rc
        from trainer.cli import main as trainer_main

        return trainer_main(["fit-teacher", "--release", release_dir, "--study", ns.study, *rest])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP)
        return 0 if argv else 2
    # OpenMP's waiting is read once, when torch loads libgomp: set before any trainer import, inherited by the
    # processes this one starts (sweep tasks, workers of `up`); the user's own OMP_WAIT_POLICY/GOMP_SPINCOUNT wins
    from trainer.perf import openmp_defaults

    openmp_defaults()
    wants_help = any(a in ("-h", "--help") for a in argv[1:])
    if (
        argv[0] == "fit-teacher"
        and not wants_help
        and any(a == "--study" or a.startswith("--study=") for a in argv[1:])
    ):
        return fit_teacher_of_study(argv[1:])
    if argv[0] in TRAINER_COMMANDS:
        from trainer.cli import main as trainer_main

        return trainer_main(argv)
    if argv[:2] == ["study", "check"]:
        return study_check(argv[2:])
    if argv[:2] == ["study", "create"] and len(argv) > 2 and not argv[2].startswith("-"):
        # an unknown env id or a bad trainer option is refused before the study exists (the server cannot tell:
        # it never imports the trainer)
        problems = check_study_file(argv[2], out=io.StringIO())
        for p in problems:
            print(f"prefstudy study create: {p}", file=sys.stderr)
        if problems:
            return 1
    if argv[0] in SERVER_COMMANDS:
        from server.cli import main as server_main

        return server_main(argv)
    print(f"prefstudy: unknown command {argv[0]!r}\n\n{HELP}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
