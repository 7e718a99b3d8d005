"""Each method's held-out accuracy in another reward-bench run, results/reward-bench/RUN (mistake/: the mistake
teacher; disagreement/: an ensemble of 3 and disagreement pairs after the first session), minus the oracle run's
(results/reward-bench/summary.csv; lambda/summary.csv for adloss-norm-l1), paired by seed (the same data, initial
weights and first-session pairs), mean [95% t interval] over the seeds per task and budget. What else differs from
the oracle run is in RUN's section of results/reward-bench/README.md.
Run from the repository root:

    python results/reward-bench/against_oracle.py RUN > results/reward-bench/RUN/against_oracle.txt
"""

import csv
import sys
from pathlib import Path

from trainer.lab.reward_metrics import t_interval

ROOT = Path("results/reward-bench")


def accuracy(path: Path, methods: tuple[str, ...] | None = None) -> dict[tuple[str, str, str, str], float]:
    with path.open(newline="") as f:
        return {
            (r["task"], r["method"], r["budget"], r["seed"]): float(r["accuracy"])
            for r in csv.DictReader(f)
            if methods is None or r["method"] in methods
        }


run = sys.argv[1].strip("/")
here = accuracy(ROOT / run / "summary.csv")
methods = tuple(dict.fromkeys(k[1] for k in here))
oracle = {**accuracy(ROOT / "summary.csv", methods), **accuracy(ROOT / "lambda" / "summary.csv", ("adloss-norm-l1",))}
tasks = list(dict.fromkeys(k[0] for k in here))
budgets = sorted({k[2] for k in here}, key=int)
seeds = sorted({k[3] for k in here}, key=int)
print(f"accuracy, {run} minus oracle, mean [95% interval] over seeds " + ", ".join(seeds))
for task in tasks:
    for method in methods:
        cells = []
        for b in budgets:
            iv = t_interval([here[(task, method, b, s)] - oracle[(task, method, b, s)] for s in seeds])
            cells.append(f"{b}: {iv.mean:+.3f} [{iv.low:+.3f}, {iv.high:+.3f}]")
        print(f"{task:13s} {method:15s} " + "  ".join(cells))
