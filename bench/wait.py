"""How long a participant waits between sessions: the pipelined loop against the synchronous (the paper's) one.

Each loop in turn, in the same run: a real ``prefstudy serve`` (SQLite) and one ``prefstudy worker`` as separate
processes, the demo study (``examples/demo-study.toml``, as ``prefstudy up`` runs it) with ``loop`` set, and simulated
participants (``prefstudy oracle-labeller``'s code, through the participant API) who take a time per pair drawn from
``--answer-s`` (2-8 s, seeded) and stop after ``--sessions`` sessions. Per loop: the wait from a session's last answer
to the next session's first pair (median, p95, max) and labels per hour of participant time (labelling plus
waiting, from the first pair shown to the last answer).

    python bench/wait.py                      # both loops, 1 participant, 4 sessions each
    python bench/wait.py --loops pipelined --sessions 6

Ends with one line ``wait median s: pipelined=X synchronous=Y``; ``--out`` writes the figures as JSON and a PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from server.cli import wait_healthy  # noqa: E402
from trainer.study.labeller import LabellerConfig, run_labeller  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from server_load import free_port  # noqa: E402

ADMIN_TOKEN, WORKER_TOKEN = "bench-admin", "bench-worker"


def quantile(xs: list[float], q: float) -> float:
    """The q-quantile of ``xs`` by linear interpolation between order statistics (numpy's default)."""
    xs = sorted(xs)
    pos = q * (len(xs) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def run_loop(loop: str, args: argparse.Namespace) -> dict:
    """One loop: server + worker + participants; returns the participants' waits and rates."""
    data = Path(tempfile.mkdtemp(prefix=f"prefstudy-wait-{loop}-"))
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "PREFSTUDY_DATA_DIR": str(data / "server"),
        "PREFSTUDY_ADMIN_TOKEN": ADMIN_TOKEN,
        "PREFSTUDY_WORKER_TOKEN": WORKER_TOKEN,
        "MUJOCO_GL": "egl",
    }
    procs: list[subprocess.Popen] = []
    logs = [(data / "server.log").open("w"), (data / "worker.log").open("w")]
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "prefstudy", "serve", "--port", str(port)],
                env=env,
                cwd=ROOT,
                stdout=logs[0],
                stderr=subprocess.STDOUT,
            )
        )
        wait_healthy(base, procs[0], 120)
        study = tomllib.loads((ROOT / "examples" / "demo-study.toml").read_text())
        study["loop"] = loop
        r = httpx.post(f"{base}/api/admin/studies", json=study, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
        r.raise_for_status()
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "prefstudy", "worker", "--server", base, "--data-dir", str(data / "worker")],
                env=env,
                cwd=ROOT,
                stdout=logs[1],
                stderr=subprocess.STDOUT,
            )
        )
        t0 = time.monotonic()
        results = run_labeller(
            LabellerConfig(
                server=base,
                study=study["slug"],
                participants=args.participants,
                admin_token=ADMIN_TOKEN,
                pid_prefix=f"wait-{loop}",
                seed=args.seed,
                answer_s=args.answer_s,
                max_sessions=args.sessions,
                timeout_s=args.timeout_s,
            )
        )
        wall = time.monotonic() - t0
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs:
            f.close()
    waits = [w for r in results for w in r.waits]
    labels = sum(r.labels for r in results)
    participant_s = sum(r.labelling_s + sum(r.waits) for r in results)
    out = {
        "loop": loop,
        "participants": len(results),
        "finishes": [r.finish for r in results],
        "sessions": sum(r.sessions for r in results),
        "labels": labels,
        "waits_s": [round(w, 2) for w in waits],
        "wait_median_s": statistics.median(waits) if waits else None,
        "wait_p95_s": quantile(waits, 0.95) if waits else None,
        "wait_max_s": max(waits) if waits else None,
        "labelling_s": sum(r.labelling_s for r in results),
        "labels_per_participant_hour": 3600.0 * labels / participant_s if participant_s else None,
        "wall_s": wall,
        "data_dir": str(data),
    }
    w = out["wait_median_s"]
    print(
        f"{loop:12s} sessions {out['sessions']:3d} labels {labels:4d} | wait median "
        f"{w if w is None else round(w, 1)} s p95 {out['wait_p95_s'] and round(out['wait_p95_s'], 1)} s "
        f"max {out['wait_max_s'] and round(out['wait_max_s'], 1)} s | labels per participant-hour "
        f"{out['labels_per_participant_hour'] and round(out['labels_per_participant_hour'])} | {wall:.0f} s",
        flush=True,
    )
    return out


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    for r in results:
        ax.plot(range(1, len(r["waits_s"]) + 1), r["waits_s"], marker="o", label=r["loop"])
    ax.set_xlabel("session boundary (participant, in order)")
    ax.set_ylabel("wait for the next pair (s)")
    ax.set_title("Waiting between sessions, demo study, 2-core CPU")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loops", default="pipelined,synchronous", help="comma-separated: pipelined, synchronous")
    ap.add_argument("--participants", type=int, default=1)
    ap.add_argument("--sessions", type=int, default=4, help="sessions each participant labels before stopping")
    ap.add_argument("--answer-s", default="2,8", help="seconds per pair: SECONDS or LO,HI (uniform, seeded)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout-s", type=float, default=1800.0)
    ap.add_argument("--out", type=Path, default=None, help="write DIR/wait.json and DIR/wait.png")
    args = ap.parse_args()
    loops = [x.strip() for x in args.loops.split(",") if x.strip()]
    bad = [x for x in loops if x not in ("pipelined", "synchronous")]
    if bad or not loops:
        ap.error(f"--loops takes pipelined and/or synchronous, got {args.loops!r}")
    results = [run_loop(loop, args) for loop in loops]
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "wait.json").write_text(json.dumps(results, indent=2) + "\n")
        plot(results, args.out / "wait.png")
        print(f"wrote {args.out / 'wait.json'} and {args.out / 'wait.png'}")
    medians = " ".join(
        f"{r['loop']}={'n/a' if r['wait_median_s'] is None else round(r['wait_median_s'], 1)}" for r in results
    )
    print(f"wait median s: {medians}")


if __name__ == "__main__":
    main()
