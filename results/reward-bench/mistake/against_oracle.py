"""What the mistake teacher's 10% flipped labels cost each method: held-out accuracy of mistake/ minus the oracle run's
(results/reward-bench/summary.csv; lambda/summary.csv for adloss-norm-l1), paired by seed (same data, initial
weights and pairs), mean [95% t interval] over the 10 seeds per task and budget.
Run from the repository root: python results/reward-bench/mistake/against_oracle.py"""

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


METHODS = ("pebble", "surf", "adloss", "adloss-norm-l1", "adloss-norm-l3")
mistake = accuracy(ROOT / "mistake" / "summary.csv", METHODS)
oracle = {**accuracy(ROOT / "summary.csv", METHODS), **accuracy(ROOT / "lambda" / "summary.csv", ("adloss-norm-l1",))}
tasks = list(dict.fromkeys(k[0] for k in mistake))
budgets = sorted({k[2] for k in mistake}, key=int)
seeds = sorted({k[3] for k in mistake}, key=int)
print("accuracy, mistake minus oracle, mean [95% interval] over seeds " + ", ".join(seeds))
for task in tasks:
    for method in METHODS:
        cells = []
        for b in budgets:
            iv = t_interval([mistake[(task, method, b, s)] - oracle[(task, method, b, s)] for s in seeds])
            cells.append(f"{b}: {iv.mean:+.3f} [{iv.low:+.3f}, {iv.high:+.3f}]")
        print(f"{task:13s} {method:15s} " + "  ".join(cells))
