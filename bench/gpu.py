"""The trainer and the renderer on a GPU, against the CPU in the same run.

For the Meta-World settings (obs 39, act 4, 3 x 256, batch 512) and the DMC quadruped settings (obs 78, act 12,
2 x 1024, batch 1024): SAC updates/s on ``cuda`` and on ``cpu`` (synthetic batches from a host-memory replay buffer,
as the trainer samples them), and PEBBLE env steps/s of a short real run (``prefstudy train`` with ``--device``) on
each. Then EGL frames/s of the clip renderer (224 x 224, Meta-World and the quadruped), which on a GPU host renders
on the GPU. Prints a ratio cuda / cpu per line.

    python bench/gpu.py [--updates 300] [--steps 3000]

Where no CUDA GPU is present it says so and exits with status 1 (nothing to measure).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

SETTINGS = {
    "metaworld": dict(env="metaworld/window-open", obs=39, act=4, hidden=256, depth=3, batch=512),
    "dmc": dict(env="dmc/quadruped-lift-front-right-leg", obs=78, act=12, hidden=1024, depth=2, batch=1024),
}


def sac_updates_per_s(family: str, device: str, updates: int) -> float:
    from trainer.buffer import ReplayBuffer
    from trainer.sac import SAC, SACConfig

    s = SETTINGS[family]
    torch.manual_seed(0)
    agent = SAC(
        s["obs"], s["act"], SACConfig(hidden=s["hidden"], depth=s["depth"], batch_size=s["batch"], device=device)
    )
    buf = ReplayBuffer(20_000, s["obs"], s["act"])
    rng = np.random.default_rng(0)
    for _ in range(20_000):
        buf.add(
            rng.normal(size=s["obs"]),
            rng.uniform(-1, 1, s["act"]),
            float(rng.normal()),
            rng.normal(size=s["obs"]),
            False,
        )
    buf.label_pending(None)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):  # warm-up (kernels, allocator)
        agent.update(buf.sample(s["batch"], gen))
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(updates):
        agent.update(buf.sample(s["batch"], gen))
    if device == "cuda":
        torch.cuda.synchronize()
    return updates / (time.perf_counter() - t0)


def pebble_steps_per_s(family: str, device: str, steps: int) -> float:
    from trainer.config import TrainConfig
    from trainer.pebble import train

    s = SETTINGS[family]
    with tempfile.TemporaryDirectory() as d:
        cfg = TrainConfig(
            algo="pebble",
            env=s["env"],
            steps=steps,
            seed_steps=500,
            pretrain_steps=500,
            feedback_every=1000,
            queries_per_session=10,
            feedback_budget=50,
            eval_every=10**9,
            eval_episodes=1,
            progress=False,
            out=d,
            device=device,
        )
        t0 = time.perf_counter()
        train(cfg)
        return steps / (time.perf_counter() - t0)


def egl_frames_per_s(env_id: str, frames: int) -> float:
    from trainer.render.renderer import SegmentRenderer
    from trainer.render.settings import RenderSettings

    with SegmentRenderer(RenderSettings(width=224, height=224)) as r:
        env = r.env(env_id)
        env.reset(seed=0)
        states, rng = [], np.random.default_rng(0)
        for _ in range(frames):
            env.step(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
            states.append(env.physics_state())
        ctx = env.episode_context()
        r.render_states(env_id, ctx, np.stack(states[:5]))  # warm-up
        t0 = time.perf_counter()
        r.render_states(env_id, ctx, np.stack(states))
        return frames / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=300, help="timed SAC updates per device and setting")
    ap.add_argument("--steps", type=int, default=3000, help="env steps of each short PEBBLE run")
    ap.add_argument("--frames", type=int, default=200, help="frames rendered per env")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print(
            "bench/gpu.py: no CUDA GPU here (torch.cuda.is_available() is False), so there is nothing to compare; "
            "run it on a GPU host (a CUDA build of torch and the NVIDIA driver; docker-compose.gpu.yml for workers)",
            file=sys.stderr,
        )
        return 1
    print(f"GPU: {torch.cuda.get_device_name(0)}; CPU threads: {torch.get_num_threads()}", flush=True)
    for family in SETTINGS:
        cpu = sac_updates_per_s(family, "cpu", args.updates)
        gpu = sac_updates_per_s(family, "cuda", args.updates)
        print(f"{family:9s} SAC updates/s   cpu {cpu:8.1f}  cuda {gpu:8.1f}  ratio {gpu / cpu:5.2f}x", flush=True)
    for family in SETTINGS:
        cpu = pebble_steps_per_s(family, "cpu", args.steps)
        gpu = pebble_steps_per_s(family, "cuda", args.steps)
        print(f"{family:9s} PEBBLE steps/s  cpu {cpu:8.1f}  cuda {gpu:8.1f}  ratio {gpu / cpu:5.2f}x", flush=True)
    for family, s in SETTINGS.items():
        print(f"{family:9s} EGL frames/s (224x224): {egl_frames_per_s(s['env'], args.frames):8.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
