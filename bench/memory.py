"""Resident memory of a 1M-step Meta-World run's storage, against keeping physics states for every step.

Allocates and fills (every page touched) what ``prefstudy train`` keeps for ``--steps`` steps: the replay buffer,
the 100-episode window with physics states, the labelled pairs of a 10,000-query budget. The peer, measured in a
separate process the same way, is the naive layout that stores a physics state with every transition (what
re-rendering any segment after the fact would need without a window). Prints both resident sizes, the ratio, and
the target (< 1.5 GB).

    python bench/memory.py [--steps 1000000] [--env metaworld/hammer]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def measure(side: str, steps: int, env_id: str) -> dict[str, float]:
    import numpy as np

    from trainer.buffer import EpisodeWindow, ReplayBuffer
    from trainer.envs import make_env
    from trainer.reward_model import PreferenceData

    env = make_env(env_id)
    env.reset()
    base = rss_mb()
    obs_dim, act_dim, state_dim = env.obs_dim, env.act_dim, env.state_dim
    buf = ReplayBuffer(steps, obs_dim, act_dim)
    for name in ReplayBuffer._fields:
        getattr(buf, name)[...] = 1.0  # touch every page
    window = EpisodeWindow(100, env.max_episode_steps, obs_dim, act_dim, state_dim, env.episode_context().shape[0])
    for name in EpisodeWindow._arrays:
        getattr(window, name)[...] = 1
    data = PreferenceData(10_000, 50, obs_dim, act_dim)
    data.x0[...] = 1.0
    data.x1[...] = 1.0
    extra = None
    if side == "naive":
        extra = np.ones((steps, state_dim), np.float64)  # a physics state per transition
    used = rss_mb() - base
    del extra
    return {"rss_mb": used, "state_dim": state_dim}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--env", default="metaworld/hammer", help="hammer has the largest Meta-World physics state")
    p.add_argument("--side", choices=["ours", "naive"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.side:
        print(json.dumps(measure(args.side, args.steps, args.env)))
        return
    res = {}
    for side in ("ours", "naive"):
        out = subprocess.run(
            [sys.executable, __file__, "--side", side, "--steps", str(args.steps), "--env", args.env],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        res[side] = json.loads(out.strip().splitlines()[-1])
    ours, naive = res["ours"]["rss_mb"], res["naive"]["rss_mb"]
    print(f"env={args.env} steps={args.steps} physics state={res['ours']['state_dim']} float64")
    print(f"prefstudy (states only in the 100-episode window): {ours:8.1f} MB resident")
    print(f"naive (a physics state with every transition):     {naive:8.1f} MB resident")
    print(f"ratio prefstudy / naive: {ours / naive:.2f}; target < 1536 MB: {'met' if ours < 1536 else 'MISSED'}")


if __name__ == "__main__":
    main()
