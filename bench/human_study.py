"""A simulated version of the paper's human study (Table 6), through the whole platform.

Starts `prefstudy serve` (SQLite under OUT/server), creates two studies on window-open, one trained with PEBBLE and
one with ADLoss, starts `prefstudy worker`s, and lets `prefstudy oracle-labeller` play the same three participants in
both (the same pids and the same teacher seeds), each ending training by the stop rule `both-succeed`: training is
complete once both recent-behaviour clips shown at the end of a session reach the goal. A run that never gets there
ends at its step limit (its feedback is then a lower bound, and the export says the run ran out of steps). Then
`prefstudy export counts` writes the Table 6 layout (one row per env and algorithm, one column per participant, mean
and sample std) to OUT/counts.csv, with the labels and consent exports beside it.

    python bench/human_study.py [--out results/human-study] [--steps 20000] [--workers 2]

Scale (stated in OUT/settings.json and in results/human-study/README.md): a 2-core CPU trains each run for at most
--steps env steps with 2 x 256 networks and batch 128 (the cpu protocol's networks), a session of --queries pairs
every --every steps after 1,000 random and 3,000 pre-training steps; clips render at --size pixels (the oracle reads
true returns, not pixels, so smaller clips only save time).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from server.cli import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from server_load import free_port  # noqa: E402

ADMIN = {"Authorization": "Bearer dev-admin-token"}
CONSENT = (
    "**Simulated study.** Scripted participants (the oracle teacher) answer through the participant API; "
    "no person takes part and no data leaves this machine."
)


def study(slug: str, algo: str, a: argparse.Namespace) -> dict:
    return {
        "slug": slug,
        "title": f"Open the window ({algo})",
        "env_id": "metaworld/window-open",
        "algo": algo,
        "feedback_budget": a.budget,
        "queries_per_session": a.queries,
        "feedback_every": a.every,
        "segment_length": 50,
        "steps": a.steps,
        "allowed_answers": ["left", "right", "equal"],
        "consent_text": CONSENT,
        "task_text": "Robot has pushed the window open",
        "clips": not a.no_clips,
        "licence": "CC0-1.0 (simulated participants: no person took part)",
        "trainer_options": {
            "seed_steps": a.seed_steps,
            "pretrain_steps": a.pretrain_steps,
            "hidden": 256,
            "depth": 2,
            "batch_size": 128,
            "eval_every": a.steps,
            "eval_episodes": 10,
            "threads": 1,  # one core per worker: --workers N uses N cores
        },
    }


def plot_study(out: Path) -> Path:
    """OUT/study.png from OUT/sessions.csv and OUT/consent.csv: each participant's labels against env steps, one
    panel per algorithm, a dot where one of the session's behaviour clips reached the goal, a star where both did,
    and how the participant ended (complete by the stop rule, or the run's step limit)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with (out / "sessions.csv").open(newline="") as f:
        sessions = list(csv.DictReader(f))
    with (out / "consent.csv").open(newline="") as f:
        ended = {(r["study"], r["participant"]): r["finish_reason"] or "running" for r in csv.DictReader(f)}
    algos = list(dict.fromkeys(r["algo"] for r in sessions))
    fig, axes = plt.subplots(1, len(algos), figsize=(5.5 * len(algos), 3.8), sharey=True, squeeze=False)
    for ax, algo in zip(axes[0], algos, strict=True):
        rows = [r for r in sessions if r["algo"] == algo]
        for pid in dict.fromkeys(r["participant"] for r in rows):
            mine = [r for r in rows if r["participant"] == pid]
            step = [int(r["session_step"]) for r in mine]
            total = [int(r["labels_so_far"]) for r in mine]
            how = ended.get((mine[0]["study"], pid), "?")
            (line,) = ax.step(step, total, where="post", label=f"{pid}: {total[-1]} labels, {how}")
            for r, x, y in zip(mine, step, total, strict=True):
                hit = int(r["behaviour_reached_goal"] or 0)
                if hit:
                    ax.plot(x, y, "*" if hit >= 2 else "o", color=line.get_color(), ms=11 if hit >= 2 else 5)
        ax.set_title(f"{mine[0]['env']} / {algo}")
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    axes[0][0].set_ylabel("labels given")
    fig.suptitle("Simulated participants: labels until training ends (o: one behaviour clip reached the goal, *: both)")
    fig.tight_layout()
    png = out / "study.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/human-study")
    p.add_argument("--plot-only", action="store_true", help="only redraw OUT/study.png from OUT's exports")
    p.add_argument("--participants", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--budget", type=int, default=1000)
    p.add_argument("--seed-steps", type=int, default=1000)
    p.add_argument("--pretrain-steps", type=int, default=3000)
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--every", type=int, default=2000)
    p.add_argument("--size", type=int, default=112, help="clip width and height in pixels")
    p.add_argument(
        "--no-clips",
        action="store_true",
        help="oracle-only studies (clips = false): nothing is rendered, so a run "
        "costs only its training; the pairs' segments still reach the server (prefstudy release)",
    )
    p.add_argument("--timeout-s", type=float, default=7200)
    p.add_argument("--progress-every", type=float, default=60, help="seconds between progress lines")
    a = p.parse_args()
    out = Path(a.out).resolve()
    if a.plot_only:
        print(plot_study(out))
        return 0
    if (out / "server").exists():
        print(f"{out}/server exists: remove it to run the study again", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    (out / "settings.json").write_text(json.dumps(vars(a) | {"studies": [study("x", "pebble", a)]}, indent=2) + "\n")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "PREFSTUDY_DATA_DIR": str(out / "server"), "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []

    def start(args: list[str], log: str) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", "prefstudy", *args], env=env, cwd=ROOT,
            stdout=(out / log).open("w"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        procs.append(proc)
        return proc

    # started in the background, a shell leaves SIGINT ignored: take it back, and stop the same way on SIGTERM
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    t0 = time.monotonic()
    try:
        server = start(["serve", "--port", str(port)], "server.log")
        try:
            wait_healthy(base, server, 60)
        except RuntimeError as e:
            print(f"{e}: see {out / 'server.log'}", file=sys.stderr)
            return 1
        for slug, algo in (("window-pebble", "pebble"), ("window-adloss", "adloss")):
            r = httpx.post(f"{base}/api/admin/studies", headers=ADMIN, json=study(slug, algo, a))
            r.raise_for_status()
        for w in range(a.workers):
            start(
                ["worker", "--server", base, "--data-dir", str(out / "worker"), "--worker-id", f"w{w}",
                 "--render-width", str(a.size), "--render-height", str(a.size), "--render-workers", "1",
                 "--poll-s", "1"],
                f"worker{w}.log",
            )  # fmt: skip
        # one labeller per participant, PEBBLE and ADLoss in turn, each started once the previous one's run exists:
        # workers claim runs oldest first, so the two algorithms get the cores alike even if the study is cut short
        labellers = []
        for n in range(1, a.participants + 1):
            for slug in ("window-pebble", "window-adloss"):
                args = ["oracle-labeller", "--server", base, "--study", slug, "--participants", "1", "--first",
                        str(n), "--pid-prefix", "participant", "--stop-rule", "both-succeed", "--timeout-s",
                        str(a.timeout_s)]  # fmt: skip
                labellers.append(start(args, f"labeller-{slug}-{n}.log"))
                want = len(labellers)
                while len(httpx.get(f"{base}/api/admin/runs", headers=ADMIN, timeout=30).json()) < want:
                    if labellers[-1].poll() is not None:
                        print(f"labeller failed: see {out}/labeller-{slug}-{n}.log", file=sys.stderr)
                        return 1
                    time.sleep(0.5)
        last = 0.0
        while any(lab.poll() is None for lab in labellers):
            time.sleep(5)
            if time.monotonic() - last < a.progress_every:
                continue
            last = time.monotonic()
            r = httpx.get(f"{base}/api/admin/runs", headers=ADMIN, timeout=30)
            if r.status_code == 200:
                line = ", ".join(
                    f"run {x['id']} (study {x['study_id']}): {x['status']} step {x['step']} {x['feedback_used']} fb"
                    for x in r.json()
                )
                print(f"[{(time.monotonic() - t0) / 60:.1f} min] {line}", flush=True)
        codes = [lab.returncode for lab in labellers]
        for kind in ("counts", "labels", "consent", "sessions"):
            subprocess.run(
                [sys.executable, "-m", "prefstudy", "export", kind, "--format", "csv", "--out",
                 str(out / f"{kind}.csv")],
                env=env, cwd=ROOT, check=True,
            )  # fmt: skip
        runs_json = httpx.get(f"{base}/api/admin/runs", headers=ADMIN, timeout=30).json()
        (out / "runs.json").write_text(json.dumps(runs_json, indent=2) + "\n")
        print((out / "counts.csv").read_text())
        print(f"plot: {plot_study(out)}")
        print(f"wall time {(time.monotonic() - t0) / 60:.1f} min; labeller exit codes {codes}")
        return 0 if all(c == 0 for c in codes) else 1
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # server and workers stop cleanly on it; labellers keep no state
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    sys.exit(main())
