"""SAC throughput: prefstudy's SAC against stable-baselines3's SAC, env steps/s with one update per env step.

Same env (Meta-World door-open by default), same network (3 x 256), batch 512, float32, torch threads = cores
(or ``--threads N`` for both sides). Each side runs in its own subprocess (prefstudy's trainer applies its malloc
tuning; SB3 runs as its users run it), and the sides alternate for ``--rounds`` rounds so machine noise hits both
alike. Prints each side's env steps/s per round, the medians, the ratio of the medians and the spread of the
per-round ratios (each round's sides run back to back, so a round's ratio sees one state of the machine). Needs the
``bench`` extra (``pip install -e '.[bench]'``).

    python bench/throughput.py [--env metaworld/door-open] [--steps 1500] [--rounds 3] [--bf16] [--threads N]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import time

WARMUP = 1000  # random steps before updates start (both sides), not timed


def run_ours(env_id: str, steps: int, seed: int, precision: str = "float32", threads: int = 0) -> float:
    import numpy as np
    import torch

    from trainer.buffer import ReplayBuffer
    from trainer.envs import make_env
    from trainer.perf import tune_process
    from trainer.sac import SAC, SACConfig

    tune_process(threads)
    torch.manual_seed(seed)
    env = make_env(env_id, seed=seed)
    agent = SAC(env.obs_dim, env.act_dim, SACConfig(hidden=256, depth=3, batch_size=512, precision=precision))
    buf = ReplayBuffer(WARMUP + steps + 1, env.obs_dim, env.act_dim)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()

    def step(policy: bool) -> None:
        nonlocal obs
        a = agent.act(obs) if policy else rng.uniform(-1, 1, env.act_dim).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        buf.add(obs, a, r, nxt, term)
        obs = nxt
        if term or trunc:
            buf.label_pending(None)
            obs, _ = env.reset()

    for _ in range(WARMUP):
        step(False)
    buf.label_pending(None)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(True)
        agent.update(buf.sample(512, gen))
    return steps / (time.perf_counter() - t0)


def run_sb3(env_id: str, steps: int, seed: int, threads: int = 0) -> float:
    import torch
    from stable_baselines3 import SAC as SB3SAC

    from trainer.envs import make_env

    if threads > 0:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    env = make_env(env_id, seed=seed)
    model = SB3SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=WARMUP + steps + 1,
        learning_starts=WARMUP,
        batch_size=512,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto_0.1",
        target_update_interval=2,
        policy_kwargs=dict(net_arch=[256, 256, 256]),
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=WARMUP)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="metaworld/door-open")
    p.add_argument("--steps", type=int, default=1500, help="timed env steps (each with one update) per side and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--side", choices=["ours", "ours-bf16", "sb3"], help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bf16", action="store_true", help="also measure prefstudy's bfloat16 update (a third side)")
    p.add_argument("--threads", type=int, default=0, help="torch threads of every side (0: torch's default, the cores)")
    args = p.parse_args()
    if args.side:
        if args.side == "sb3":
            v = run_sb3(args.env, args.steps, args.seed, args.threads)
        else:
            precision = "bfloat16" if args.side == "ours-bf16" else "float32"
            v = run_ours(args.env, args.steps, args.seed, precision, args.threads)
        print(json.dumps({"steps_per_s": v}))
        return

    if importlib.util.find_spec("stable_baselines3") is None:
        sys.exit(
            "bench/throughput.py compares against stable-baselines3, which is not installed: "
            "pip install -e '.[bench]' (the bench extra), then run it again"
        )
    sides = ["ours", "sb3"] + (["ours-bf16"] if args.bf16 else [])
    results: dict[str, list[float]] = {s: [] for s in sides}
    for r in range(args.rounds):
        for side in sides if r % 2 == 0 else sides[::-1]:
            cmd = [sys.executable, __file__, "--side", side, "--env", args.env, "--steps", str(args.steps),
                   "--seed", str(args.seed + r), "--threads", str(args.threads)]  # fmt: skip
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            v = json.loads(out.strip().splitlines()[-1])["steps_per_s"]
            results[side].append(v)
            print(f"round {r + 1} {side:9s}: {v:6.1f} env steps/s", flush=True)
    med = {s: statistics.median(v) for s, v in results.items()}
    threads = args.threads or "default (cores)"
    print(f"\nenv={args.env} batch=512 net=3x256, one update per env step, torch threads {threads}, "
          f"median of {args.rounds} rounds")  # fmt: skip
    print(f"prefstudy SAC float32   {med['ours']:6.1f} env steps/s")
    print(f"stable-baselines3 SAC   {med['sb3']:6.1f} env steps/s")
    print(f"ratio prefstudy / SB3 (float32): {med['ours'] / med['sb3']:.2f}x (target >= 1.6x){spread(results, 'ours')}")
    if "ours-bf16" in med:
        print(
            f"prefstudy SAC bfloat16  {med['ours-bf16']:6.1f} env steps/s, "
            f"ratio to SB3 {med['ours-bf16'] / med['sb3']:.2f}x (target >= 2.5x){spread(results, 'ours-bf16')}"
        )


def spread(results: dict[str, list[float]], side: str) -> str:
    """The per-round ratios to SB3: their median and range."""
    ratios = [a / b for a, b in zip(results[side], results["sb3"], strict=True)]
    return f"; per-round ratios median {statistics.median(ratios):.2f}x, range {min(ratios):.2f}-{max(ratios):.2f}x"


if __name__ == "__main__":
    main()
