"""The observation scale behind results/reward-bench/README.md (quadruped section): mean L2 norm per step and the
largest |element| of the cached data of the committed quadruped and Meta-World window-open runs (10 seeds each).
Run from the repository root: python results/reward-bench/quadruped/obs_scale.py (reads runs/reward-bench-cache)."""

import json
from pathlib import Path

import numpy as np

from trainer.lab.reward_bench import RewardBenchOptions, data_spec, with_defaults
from trainer.lab.reward_data import load_or_generate

for run, task in (
    ("results/reward-bench/quadruped", "quadruped-lift-front-right-leg"),
    ("results/reward-bench", "window-open"),
):
    o = RewardBenchOptions(**with_defaults(json.loads(Path(run, "bench.json").read_text())["options"]))
    norms, peak = [], 0.0
    for seed in range(10):
        spec = data_spec(o, task, seed)
        path = Path("runs/reward-bench-cache") / f"{spec.key()}.npz"
        assert path.is_file(), path  # from the cache only: generate nothing
        d, _ = load_or_generate(spec, Path("runs/reward-bench-cache"))
        norms.append(np.linalg.norm(d.obs, axis=-1).ravel())
        peak = max(peak, float(np.abs(d.obs).max()))
    n = np.concatenate(norms)
    print(f"{task}: mean L2 norm per step {n.mean():.2f}, largest |element| {peak:.0f} ({n.size} steps, 10 seeds)")
