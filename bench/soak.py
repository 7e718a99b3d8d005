"""Soak: N simulated participants labelling for a long, bounded time, on SQLite and then on PostgreSQL.

Built on bench/server_load.py (the same server process, participants and label checks): each run starts `prefstudy
serve` as a separate process, makes one study with a claimed run per participant, and then, while the participants
label (about one pair per --think-s seconds each, as people do), a simulated worker per run uploads pairs through the
trainer API in chunks, keeping --ahead pairs ahead of its participant, so no participant runs out of pairs. It stops
by itself after --seconds.

Prints, per database: p50/p99 latency of each request kind (next pair, label, pair upload) per --bucket-s interval
(a slow leak or growing latency shows as drift), the server process's resident memory (VmRSS of /proc/<pid>/status)
when it is ready, when the soak starts and when it ends, and the errors, lost labels (acknowledged but not in the
database), duplicated labels and starved waits (a participant whose next pair was not uploaded yet). Exits non-zero
unless all of those are 0. --plot writes a PNG of label p50/p99 per interval for both databases.

    python bench/soak.py [--participants 50] [--seconds 600] [--think-s 1.0] [--plot docs/soak.png]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server_load import (
    Timings,
    Uploads,
    add_segment_steps,
    feed,
    participants,
    pct,
    postgres_database,
    serve,
    setup,
    summarize,
)

MAX_SESSION = 1000  # the trainer API's largest feedback session (SessionIn.size)
KINDS = ("next", "label", "pair")


def rss_mib(pid: int) -> dict[str, float]:
    """Resident memory of a process now (VmRSS) and at its peak (VmHWM), MiB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024  # kB
    return out


async def sample_rss(pid: int, width: float, seconds: float, samples: list[float]) -> None:
    """The server's VmRSS (MiB) at the end of each interval of ``width`` seconds: samples[k] ends interval k."""
    t0 = time.monotonic()
    for k in range(max(1, math.ceil(seconds / width))):
        await asyncio.sleep(max(0.0, t0 + min(seconds, (k + 1) * width) - time.monotonic()))
        samples.append(rss_mib(pid)["VmRSS"])


async def soak(base: str, pid: int, claims: list[dict], args: argparse.Namespace, size: int) -> dict:
    n = len(claims)
    timings = Timings()
    progress, uploaded = [0] * n, [args.ahead] * n
    stop_at = time.monotonic() + args.seconds
    rss: list[float] = []
    res, feed_errors, _ = await asyncio.gather(
        participants(base, claims, args.seconds, args.think_s, timings=timings, progress=progress),
        feed(base, claims, progress, uploaded, size=size, uploads=Uploads.of(args), stop_at=stop_at, timings=timings),
        sample_rss(pid, args.bucket_s, args.seconds, rss),
    )
    res["feed_errors"] = feed_errors
    res["rss_samples"] = rss
    res["most_pairs_uploaded"] = max(uploaded)
    return res


def buckets(timings: Timings, rss: list[float], seconds: float, width: float) -> list[dict]:
    """p50/p99 (ms) and count per request kind, and the server's RSS at its end, per interval of ``width`` s."""
    nb = max(1, math.ceil(seconds / width))
    rows = [{"start_s": k * width, "end_s": min(seconds, (k + 1) * width)} for k in range(nb)]
    for kind in KINDS:
        per: list[list[float]] = [[] for _ in range(nb)]
        for at, lat in zip(timings.at.get(kind, []), timings.lat.get(kind, []), strict=True):
            per[min(nb - 1, int(at // width))].append(lat)
        for row, xs in zip(rows, per, strict=True):
            row[kind] = {"n": len(xs), "p50_ms": pct(xs, 0.5), "p99_ms": pct(xs, 0.99)}
    for row, mib in zip(rows, rss, strict=False):
        row["rss_mib"] = mib
    return rows


def print_buckets(rows: list[dict]) -> None:
    head = f"{'interval (s)':>13s}"
    for kind in KINDS:
        head += f" | {kind + ' n':>8s} {'p50':>6s} {'p99':>7s}"
    print(head + " | RSS MiB at end  (latencies in ms)")
    for r in rows:
        line = f"{r['start_s']:6.0f}-{r['end_s']:<6.0f}"
        for kind in KINDS:
            k = r[kind]
            line += f" | {k['n']:8d} {k['p50_ms']:6.1f} {k['p99_ms']:7.1f}"
        rss = r.get("rss_mib")
        print(line + (f" | {rss:7.1f}" if rss is not None else " |       -"), flush=True)


def run_db(name: str, url: str, args: argparse.Namespace, size: int) -> dict:
    print(f"\n== {name}", flush=True)
    with serve(url) as (base, server):
        mem_ready = rss_mib(server.pid)["VmRSS"]
        t = time.monotonic()
        claims = asyncio.run(setup(base, args.participants, args.ahead, size=size, uploads=Uploads.of(args)))
        print(f"set-up: {len(claims)} runs with {args.ahead} pairs each in {time.monotonic() - t:.1f} s", flush=True)
        mem_start = rss_mib(server.pid)["VmRSS"]
        res = asyncio.run(soak(base, server.pid, claims, args, size))
        mem_end = rss_mib(server.pid)
    rows = buckets(res["timings"], res["rss_samples"], args.seconds, args.bucket_s)
    print_buckets(rows)
    s = summarize(name, res)
    bad = {
        "errors": s["errors"] + len(res["feed_errors"]),
        "lost": s["lost"],
        "duplicated": s["dup"],
        "starved": res["starved"],
        "ended early": len(res["ended"]),
    }
    lab = res["lat"]["label"]
    mem_soak_end = res["rss_samples"][-1]  # when the participants stopped (before the label export)
    # drift: the last interval against the second (the first holds the warm-up: set-up's cache, the first uploads)
    first, last = rows[1 if len(rows) > 2 else 0]["label"], rows[-1]["label"]
    print(
        f"{name}: server RSS ready {mem_ready:.1f} MiB, soak start {mem_start:.1f} MiB, end {mem_soak_end:.1f} MiB "
        f"({mem_soak_end - mem_start:+.1f} MiB), after the label export {mem_end['VmRSS']:.1f} MiB, peak "
        f"{mem_end['VmHWM']:.1f} MiB | label drift, last/second "
        f"interval: p50 x{last['p50_ms'] / first['p50_ms']:.2f}, p99 x{last['p99_ms'] / first['p99_ms']:.2f} | "
        f"most pairs uploaded to one run {res['most_pairs_uploaded']} of {size}",
        flush=True,
    )
    print(f"{name}: " + ", ".join(f"{k} {v}" for k, v in bad.items()), flush=True)
    if res["errors"] or res["feed_errors"]:
        kinds: dict[str, int] = {}
        for e in res["errors"] + res["feed_errors"]:
            kinds[e] = kinds.get(e, 0) + 1
        print(f"{name}: errors by kind: {kinds}", flush=True)
    return {
        "labels": len(lab),
        "wall_s": res["wall"],
        "label_p50_ms": pct(lab, 0.5),
        "label_p99_ms": pct(lab, 0.99),
        "next_p50_ms": pct(res["lat"]["next"], 0.5),
        "next_p99_ms": pct(res["lat"]["next"], 0.99),
        "rss_mib": {
            "ready": mem_ready,
            "start": mem_start,
            "end": mem_soak_end,
            "after_export": mem_end["VmRSS"],
            "peak": mem_end["VmHWM"],
        },
        "checks": bad,
        "intervals": rows,
    }


def plot(out: dict[str, dict], path: Path, args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for (name, r), color in zip(out.items(), ("tab:blue", "tab:orange"), strict=False):
        rows = r["intervals"]
        mid = [(row["start_s"] + row["end_s"]) / 2 / 60 for row in rows]
        ax.plot(mid, [row["label"]["p50_ms"] for row in rows], "-o", color=color, label=f"{name} p50")
        ax.plot(mid, [row["label"]["p99_ms"] for row in rows], "--s", color=color, label=f"{name} p99")
    ax.set_xlabel("minutes into the soak")
    ax.set_ylabel(f"label latency (ms) per {args.bucket_s:.0f} s interval")
    ax.set_yscale("log")
    plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    short = " (short run, not the soak)" if args.seconds < 600 else ""
    ax.set_title(
        f"Label latency: {args.participants} participants, {args.seconds:.0f} s, ~{args.think_s:.1f} s per pair{short}"
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--participants", type=int, default=50)
    p.add_argument("--seconds", type=float, default=600.0, help="how long the participants label (the soak stops then)")
    p.add_argument("--think-s", type=float, default=1.0, help="mean seconds a participant takes per pair (0.5x-1.5x)")
    p.add_argument("--bucket-s", type=float, default=60.0, help="interval of the latency and memory drift table")
    p.add_argument("--ahead", type=int, default=20, help="unlabelled pairs each simulated worker keeps uploaded")
    p.add_argument("--chunk", type=int, default=10, help="pairs a simulated worker uploads at a time")
    add_segment_steps(p)
    p.add_argument("--databases", default="sqlite,postgres", help="comma-separated: sqlite, postgres (in that order)")
    p.add_argument(
        "--postgres",
        default=os.environ.get("PREFSTUDY_TEST_POSTGRES", ""),
        help="admin URL of a PostgreSQL server (a fresh database is made; default $PREFSTUDY_TEST_POSTGRES)",
    )
    p.add_argument("--plot", type=Path, help="write a PNG of label p50/p99 per interval here (e.g. docs/soak.png)")
    p.add_argument("--json", type=Path, help="write the figures as JSON here")
    args = p.parse_args()
    dbs = [d.strip() for d in args.databases.split(",") if d.strip()]
    if not dbs or set(dbs) - {"sqlite", "postgres"}:
        p.error("--databases takes sqlite and/or postgres")
    if "postgres" in dbs and not args.postgres:
        p.error("PostgreSQL needs --postgres URL or PREFSTUDY_TEST_POSTGRES (or --databases sqlite)")
    if not 0 < args.chunk < args.ahead:
        p.error("--chunk must be at least 1 and smaller than --ahead (the pairs left when a worker tops up)")
    if args.think_s <= 0:
        p.error("--think-s must be > 0: participants label at a person's pace (see bench/server_load.py for bursts)")
    # pairs a participant can need: at most one per 0.5 x think_s; expected one per think_s (plus latency)
    size = min(MAX_SESSION, math.ceil(args.seconds / (0.5 * args.think_s)) + args.ahead + args.chunk)
    if args.seconds / args.think_s * 1.2 + args.ahead + args.chunk > MAX_SESSION:
        p.error(f"a run's session holds at most {MAX_SESSION} pairs: lower --seconds or raise --think-s")
    print(
        f"soak: {args.participants} participants for {args.seconds:.0f} s on loopback, ~{args.think_s:.1f} s per "
        f"pair, workers keep {args.ahead} pairs ahead (session of {size}); intervals of {args.bucket_s:.0f} s",
        flush=True,
    )
    out: dict[str, dict] = {}
    if "sqlite" in dbs:
        out["SQLite"] = run_db("SQLite", f"sqlite:///{tempfile.mkdtemp(prefix='prefstudy-soak-')}/soak.db", args, size)
    if "postgres" in dbs:
        with postgres_database(args.postgres) as url:
            out["PostgreSQL"] = run_db("PostgreSQL", url, args, size)
    if args.plot:
        plot(out, args.plot, args)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": out}, indent=1))
    failed = {name: {k: v for k, v in r["checks"].items() if v} for name, r in out.items()}
    failed = {k: v for k, v in failed.items() if v}
    print("\nsoak " + ("FAILED: " + json.dumps(failed) if failed else "passed: no errors, lost, duplicated or starved"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
