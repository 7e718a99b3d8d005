"""``prefstudy``: a thin dispatcher over trainer/cli.py and server/cli.py."""

from __future__ import annotations

import io
import sys
from typing import TextIO

TRAINER_COMMANDS = ("train", "sweep", "report", "reward-bench", "render", "worker", "oracle-labeller", "plot")
SERVER_COMMANDS = ("serve", "up", "study", "export")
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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP)
        return 0 if argv else 2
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
