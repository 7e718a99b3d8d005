"""Each method's held-out accuracy in disagreement/ (ensemble of 3, disagreement pairs after the first session) minus
the oracle run's (results/reward-bench/summary.csv; lambda/summary.csv for adloss-norm-l1: ensemble of 1, uniform
pairs), paired by seed (same data, teacher and first-session pairs), mean [95% t interval] over the 10 seeds per task
and budget. At 25 labels (the first, uniform session: the same pairs in both runs) the difference is the ensemble's
alone; at 50 and 100 it confounds the ensemble with the disagreement pairs.
Run from the repository root: python results/reward-bench/disagreement/against_oracle.py"""

import csv
from pathlib import Path

from trainer.lab.reward_metrics import t_interval

ROOT = Path("results/reward-bench")


def accuracy(path: Path, methods: tuple[str, ...]) -> dict[tuple[str, str, str, str], float]:
    with path.open(newline="") as f:
        return {
            (r["task"], r["method"], r["budget"], r["seed"]): float(r["accuracy"])
            for r in csv.DictReader(f)
            if r["method"] in methods
        }


METHODS = ("pebble", "adloss", "adloss-norm-l1", "adloss-norm-l3")
here = accuracy(ROOT / "disagreement" / "summary.csv", METHODS)
oracle = {**accuracy(ROOT / "summary.csv", METHODS), **accuracy(ROOT / "lambda" / "summary.csv", ("adloss-norm-l1",))}
tasks = list(dict.fromkeys(k[0] for k in here))
budgets = sorted({k[2] for k in here}, key=int)
seeds = sorted({k[3] for k in here}, key=int)
print(
    "accuracy, disagreement (ensemble 3) minus oracle (ensemble 1, uniform), mean [95% interval] over seeds "
    + ", ".join(seeds)
)
for task in tasks:
    for method in METHODS:
        cells = []
        for b in budgets:
            iv = t_interval([here[(task, method, b, s)] - oracle[(task, method, b, s)] for s in seeds])
            cells.append(f"{b}: {iv.mean:+.3f} [{iv.low:+.3f}, {iv.high:+.3f}]")
        print(f"{task:13s} {method:15s} " + "  ".join(cells))
