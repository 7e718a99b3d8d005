"""``prefstudy``: a thin dispatcher over trainer/cli.py and (when present) server/cli.py."""

from __future__ import annotations

import sys

TRAINER_COMMANDS = ("train", "render")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: prefstudy {" + ",".join(TRAINER_COMMANDS) + "} ...\n\n"
            "  train   run SAC, PEBBLE or ADLoss with a scripted teacher (prefstudy train --help)\n"
            "  render  render a quick clip of an env (prefstudy render --help)"
        )
        return 0 if argv else 2
    if argv[0] in TRAINER_COMMANDS:
        from trainer.cli import main as trainer_main

        return trainer_main(argv)
    print(
        f"prefstudy: unknown command {argv[0]!r}; choose one of {', '.join(TRAINER_COMMANDS)}",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
