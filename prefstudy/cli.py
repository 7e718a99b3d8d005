"""``prefstudy``: a thin dispatcher over trainer/cli.py and server/cli.py."""

from __future__ import annotations

import sys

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
  study create     create a study from a TOML or YAML file
  study link       print a participant's signed study link (--study SLUG --pid ID)
  export           feedback counts (Table 6), labels or consent records as CSV or JSON

prefstudy COMMAND --help shows a command's options."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(HELP)
        return 0 if argv else 2
    if argv[0] in TRAINER_COMMANDS:
        from trainer.cli import main as trainer_main

        return trainer_main(argv)
    if argv[0] in SERVER_COMMANDS:
        from server.cli import main as server_main

        return server_main(argv)
    print(f"prefstudy: unknown command {argv[0]!r}\n\n{HELP}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
