"""SAC throughput: prefstudy's SAC against stable-baselines3's SAC, env steps/s with one update per env step.

Same env (Meta-World door-open by default), same network (3 x 256), batch 512, float32, torch threads = cores
(or ``--threads N`` for both sides). Each side runs in its own subprocess (prefstudy's trainer applies its malloc
tuning; SB3 runs as its users run it), and the sides alternate for ``--rounds`` rounds so machine noise hits both
alike. Prints each side's env steps/s per round, the medians, the ratio of the medians and the spread of the
per-round ratios (each round's sides run back to back, so a round's ratio sees one state of the machine). Every side
gets the same OpenMP environment: the one the ``prefstudy`` launcher gives its trainer (``OMP_WAIT_POLICY=PASSIVE``
unless the caller set OMP_WAIT_POLICY or GOMP_SPINCOUNT; trainer/perf.py), so the ratio compares the code, not a
waiting policy; the line above the results names it. Needs the ``bench`` extra (``pip install -e '.[bench]'``).

    python bench/throughput.py [--env metaworld/door-open] [--steps 1500] [--rounds 3] [--bf16] [--threads N]

``--waiting`` measures instead the time of one float32 update (door-open's shapes, 3 x 256, batch 512, random
batches) under each OpenMP waiting setting in :data:`WAITING` (libgomp's default spinning, PASSIVE, a few
GOMP_SPINCOUNT values, 1 thread), each in its own process, alternating for ``--rounds`` rounds; no env, no SB3:

    python bench/throughput.py --waiting [--rounds 3]

``--tree DIR`` adds the trainer of another checkout (``DIR/trainer``, e.g. ``git worktree add /tmp/before HEAD``
before an edit) as further sides ("tree", and "tree-bf16" with ``--bf16``), run the same way in the same rounds, so a
change is measured against the code before it in one run; the summary gives this tree's ratio to it. Every side
prints the trainer it imported.

``--idle`` is the idle-machine rerun in one command: ``--steps 1000 --rounds 5 --bf16`` (with ``--tree`` if given),
then ``--waiting`` with 2 rounds; it prints the load average before, between and after, and says so when the machine
was not idle (1-minute load average above 1.5 at the start):

    python bench/throughput.py --idle [--tree DIR]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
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


WAITING: dict[str, tuple[int, dict[str, str]]] = {
    "2 threads, libgomp default": (2, {}),
    "2 threads, OMP_WAIT_POLICY=PASSIVE": (2, {"OMP_WAIT_POLICY": "PASSIVE"}),
    "2 threads, GOMP_SPINCOUNT=300": (2, {"GOMP_SPINCOUNT": "300"}),
    "2 threads, GOMP_SPINCOUNT=1000": (2, {"GOMP_SPINCOUNT": "1000"}),
    "2 threads, GOMP_SPINCOUNT=3000": (2, {"GOMP_SPINCOUNT": "3000"}),
    "2 threads, GOMP_SPINCOUNT=10000": (2, {"GOMP_SPINCOUNT": "10000"}),
    "2 threads, GOMP_SPINCOUNT=100000": (2, {"GOMP_SPINCOUNT": "100000"}),
    "1 thread": (1, {}),
}
"""--waiting's settings: (torch threads, environment on top of the caller's, less its own OpenMP waiting)."""


def update_ms(threads: int, blocks: int = 4, block: int = 10) -> list[float]:
    """Milliseconds per float32 update, one value per block of ``block`` updates (after 5 untimed)."""
    import torch

    from trainer.buffer import Batch
    from trainer.perf import tune_process
    from trainer.sac import SAC, SACConfig

    tune_process(threads)
    torch.manual_seed(0)
    agent = SAC(39, 4, SACConfig(hidden=256, depth=3, batch_size=512))
    g = torch.Generator().manual_seed(0)
    n = 512
    batches = [
        Batch(
            torch.randn(n, 39, generator=g),
            torch.rand(n, 4, generator=g) * 2 - 1,
            torch.randn(n, 1, generator=g),
            torch.randn(n, 39, generator=g),
            torch.ones(n, 1),
        )
        for _ in range(8)
    ]
    for i in range(5):
        agent.update(batches[i])
    out = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for i in range(block):
            agent.update(batches[i % 8])
        out.append((time.perf_counter() - t0) / block * 1000)
    return out


def waiting(rounds: int) -> None:
    names = list(WAITING)
    results: dict[str, list[float]] = {k: [] for k in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            threads, extra = WAITING[name]
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")} | extra
            load = os.getloadavg()[0]
            cmd = [sys.executable, __file__, "--side", "update", "--threads", str(threads)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
            ms = json.loads(out.strip().splitlines()[-1])["ms"]
            results[name] += ms
            print(f"round {r + 1} {name:36s} load {load:4.1f}: " + " ".join(f"{m:6.1f}" for m in ms), flush=True)
    print(f"\nms per float32 update (3x256, batch 512), median [range] of {rounds} rounds x 4 blocks of 10 updates")
    for name in names:
        v = results[name]
        print(f"{name:36s} {statistics.median(v):7.1f} [{min(v):.1f}-{max(v):.1f}]")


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
    p.add_argument("--side", choices=["ours", "ours-bf16", "sb3", "update"], help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bf16", action="store_true", help="also measure prefstudy's bfloat16 update (a third side)")
    p.add_argument("--threads", type=int, default=0, help="torch threads of every side (0: torch's default, the cores)")
    p.add_argument("--waiting", action="store_true", help="time one update under each OpenMP waiting setting instead")
    p.add_argument("--tree", help="another checkout whose trainer/ runs as further sides (the code before a change)")
    p.add_argument("--idle", action="store_true", help="the idle rerun: --steps 1000 --rounds 5 --bf16, then --waiting")
    args = p.parse_args()
    if args.tree:
        args.tree = os.path.abspath(args.tree)
        if not os.path.isfile(os.path.join(args.tree, "trainer", "sac.py")):
            sys.exit(f"--tree {args.tree}: no trainer/sac.py there (give the root of a prefstudy checkout)")
    if args.idle:
        if args.waiting or args.side:
            sys.exit(
                "--idle runs the throughput rounds and then --waiting itself; give it neither --waiting nor --side"
            )
        idle(args)
        return
    if args.side == "update":
        print(json.dumps({"ms": update_ms(args.threads)}))
        return
    if args.waiting:
        waiting(args.rounds)
        return
    if args.side:
        if args.side == "sb3":
            v = run_sb3(args.env, args.steps, args.seed, args.threads)
        else:
            precision = "bfloat16" if args.side == "ours-bf16" else "float32"
            v = run_ours(args.env, args.steps, args.seed, precision, args.threads)
        import trainer

        print(json.dumps({"steps_per_s": v, "trainer": os.path.dirname(trainer.__file__)}))
        return
    throughput(args)


def idle(args: argparse.Namespace) -> None:
    """The idle-machine rerun: the throughput rounds at the idle settings, then the waiting probe."""
    load = os.getloadavg()
    print(f"--idle: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start", flush=True)
    if load[0] > 1.5:
        print("--idle: WARNING the machine is not idle (1-minute load average above 1.5); figures are not idle ones")
    args.steps, args.rounds, args.bf16 = 1000, 5, True
    throughput(args)
    load = os.getloadavg()
    print(f"\n--idle: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} before the waiting probe", flush=True)
    waiting(2)
    load = os.getloadavg()
    print(f"--idle: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the end")


def throughput(args: argparse.Namespace) -> None:
    if importlib.util.find_spec("stable_baselines3") is None:
        sys.exit(
            "bench/throughput.py compares against stable-baselines3, which is not installed: "
            "pip install -e '.[bench]' (the bench extra), then run it again"
        )
    from trainer.perf import OPENMP_WAIT_VARIABLES, openmp_defaults

    env = dict(os.environ)
    openmp_defaults(env)  # what `prefstudy train` would run with; the caller's own setting wins
    omp = ", ".join(f"{v}={env[v]}" for v in OPENMP_WAIT_VARIABLES if v in env)
    sides = ["ours", "sb3"] + (["ours-bf16"] if args.bf16 else [])

    def with_path(root: str) -> dict[str, str]:  # the sides import trainer/ from root, not from the installed one
        return env | {"PYTHONPATH": os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])}

    ours_env = with_path(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    tree_env = with_path(args.tree) if args.tree else env
    if args.tree:
        sides += ["tree"] + (["tree-bf16"] if args.bf16 else [])
    results: dict[str, list[float]] = {s: [] for s in sides}
    for r in range(args.rounds):
        for side in sides if r % 2 == 0 else sides[::-1]:
            run_side = {"tree": "ours", "tree-bf16": "ours-bf16"}.get(side, side)
            cmd = [sys.executable, __file__, "--side", run_side, "--env", args.env, "--steps", str(args.steps),
                   "--seed", str(args.seed + r), "--threads", str(args.threads)]  # fmt: skip
            load = os.getloadavg()[0]
            side_env = tree_env if side.startswith("tree") else ours_env if side.startswith("ours") else env
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=side_env).stdout
            got = json.loads(out.strip().splitlines()[-1])
            v = got["steps_per_s"]
            results[side].append(v)
            where = f", trainer {got['trainer']}" if "trainer" in got else ""
            print(f"round {r + 1} {side:9s}: {v:6.1f} env steps/s (load {load:4.1f}{where})", flush=True)
    med = {s: statistics.median(v) for s, v in results.items()}
    threads = args.threads or "default (cores)"
    print(f"\nenv={args.env} batch=512 net=3x256, one update per env step, torch threads {threads}, "
          f"median of {args.rounds} rounds, every side with {omp}")  # fmt: skip
    print(f"prefstudy SAC float32   {med['ours']:6.1f} env steps/s")
    print(f"stable-baselines3 SAC   {med['sb3']:6.1f} env steps/s")
    print(f"ratio prefstudy / SB3 (float32): {med['ours'] / med['sb3']:.2f}x (target >= 1.6x){spread(results, 'ours')}")
    if "ours-bf16" in med:
        print(
            f"prefstudy SAC bfloat16  {med['ours-bf16']:6.1f} env steps/s, "
            f"ratio to SB3 {med['ours-bf16'] / med['sb3']:.2f}x (target >= 2.5x){spread(results, 'ours-bf16')}"
        )
    for tree_side, ours in (("tree", "ours"), ("tree-bf16", "ours-bf16")):
        if tree_side in med:
            print(
                f"--tree {args.tree} {'bfloat16' if 'bf16' in tree_side else 'float32'}: {med[tree_side]:6.1f} env "
                f"steps/s, ratio to SB3 {med[tree_side] / med['sb3']:.2f}x; this tree / --tree "
                f"{med[ours] / med[tree_side]:.2f}x{spread(results, ours, tree_side)}"
            )


def spread(results: dict[str, list[float]], side: str, peer: str = "sb3") -> str:
    """The per-round ratios of ``side`` to ``peer`` (SB3 unless given): their median and range."""
    ratios = [a / b for a, b in zip(results[side], results[peer], strict=True)]
    return f"; per-round ratios median {statistics.median(ratios):.2f}x, range {min(ratios):.2f}-{max(ratios):.2f}x"


if __name__ == "__main__":
    main()
