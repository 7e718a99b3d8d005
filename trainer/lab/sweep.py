"""``prefstudy sweep SPEC``: a grid of training runs from a TOML file, run as Ray tasks.

A spec names ``[defaults]`` (TrainConfig fields every run shares) and one or more ``[[grid]]`` tables whose list
values are crossed (``algo = ["sac", "adloss"]``, ``seed = [0, 1, 2]``, ``ad_target = ["normalized"]``, ...)::

    name = "cpu"
    [defaults]
    steps = 25000
    [[grid]]
    env = ["metaworld/window-open"]
    algo = ["sac", "pebble", "surf", "adloss"]
    seed = [0, 1, 2]

Every run gets a stable id ``<task>/<variant>/seed<k>``; the variant is the algorithm, then the teacher when it is
not the oracle, then each grid value that differs from the defaults and tells runs of a task apart
(``adloss-mistake``, ``adloss-ad_target=normalized``).
Its directory ``RESULTS/runs/<id>`` holds what ``prefstudy train`` writes plus ``run.json`` (id, variant, task).

Re-running a sweep skips runs whose ``summary.json`` says they finished and resumes the others from their checkpoints
(``--resume``), so a sweep can be stopped (Ctrl-C, or a killed machine) and started again. A run directory whose
``config.json`` differs from what the spec now asks for is refused rather than silently mixed. Runs go to Ray one task
per run (``num_cpus=1``, a fresh worker process per run); a local Ray starts by default, ``--address`` joins an existing
cluster, whose nodes then need this package installed and ``RESULTS`` on a shared file system. Progress (runs done,
env steps per second over all running runs in the last 10 minutes, and the ETA at that rate) is printed every
``--progress-every`` seconds.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import os
import platform
import socket
import sys
import time
import tomllib
import traceback
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from trainer.config import TrainConfig, resolve
from trainer.rundir import write_json
from trainer.teachers import FITTED_PREFIX, load_fitted_teacher, split_fitted

RATE_WINDOW_S = 600.0
"""The progress line's steps/s and ETA are over this many recent seconds."""

RESERVED = {"out", "resume", "progress", "threads", "tensorboard"}  # decided by the sweep, not the spec
KNOWN = {f.name for f in fields(TrainConfig)}
# Fields that do not change what a run learns: a finished run is not redone when only these differ.
IGNORED_IN_COMPARISON = RESERVED | {"checkpoint_every"}


@dataclass
class SweepOptions:
    """``prefstudy sweep SPEC``: run every training run of a TOML grid spec with Ray; finished runs are skipped and
    interrupted runs resume from their checkpoints."""

    out: str | None = None
    """Results directory (default: results/<spec name>). Holds runs/<task>/<variant>/seed<k>/ and sweep-log.csv."""
    address: str | None = None
    """Ray cluster to join (for example ray://head:10001 or auto); default: start a local Ray on this machine."""
    slots: int = 0
    """Runs at once on a local Ray (0: one per CPU core)."""
    threads: int = 1
    """torch threads per run."""
    progress_every: float = 30.0
    """Seconds between progress lines."""
    dry_run: bool = False
    """Print the planned runs and what would happen to each, and exit."""
    tensorboard: str | None = None
    """Also write each run's metrics and feedback rows as TensorBoard event files into DIR/<run id>."""


@dataclass(frozen=True)
class PlannedRun:
    run_id: str
    task: str
    variant: str
    config: dict[str, Any]


def task_name(env: str) -> str:
    return env.split("/", 1)[-1]


def _as_list(key: str, value: Any, where: str) -> list[Any]:
    values = value if isinstance(value, list) else [value]
    if not values:
        raise ValueError(f"{where}: {key} is an empty list")
    return values


def _check_keys(keys: Any, where: str) -> None:
    for k in keys:
        if k in RESERVED:
            raise ValueError(f"{where}: {k!r} is set by the sweep, not by the spec")
        if k not in KNOWN:
            raise ValueError(f"{where}: unknown setting {k!r} (a `prefstudy train` option, with _ for -)")


def load_spec(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        spec = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{p}: no such spec file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML: {e}") from None
    if not isinstance(spec.get("name"), str) or not spec["name"].strip():
        raise ValueError(f'{p}: the spec needs a name (name = "...")')
    if not isinstance(spec.get("grid"), list) or not spec["grid"]:
        raise ValueError(f"{p}: the spec needs at least one [[grid]] table")
    extra = set(spec) - {"name", "description", "defaults", "grid"}
    if extra:
        raise ValueError(f"{p}: unknown top-level keys {sorted(extra)} (name, description, defaults, grid)")
    _check_keys(spec.get("defaults", {}), f"{p} [defaults]")
    for i, g in enumerate(spec["grid"]):
        _check_keys(g, f"{p} [[grid]] #{i + 1}")
        for k in ("algo", "env", "seed"):
            if k not in g and k not in spec.get("defaults", {}):
                raise ValueError(f"{p} [[grid]] #{i + 1}: no {k} (in the grid or in [defaults])")
    return spec


def teacher_label(teacher: str) -> str:
    """A teacher as part of a run id: the preset, or ``fitted-<file stem>-<sha8>-<participant>`` (``all`` when
    pooled) for ``fitted:FILE[#participant]``, sha8 the first 8 hex digits of the file's sha256: two files with the
    same name, or a file re-fitted, give runs of their own. (A file that cannot be read is refused by resolve.)"""
    if not teacher.startswith(FITTED_PREFIX):
        return teacher
    path, who = split_fitted(teacher)
    try:
        sha8 = load_fitted_teacher(teacher).sha256[:8]
    except ValueError:
        sha8 = "unread"
    return f"fitted-{Path(path).stem}-{sha8}-{who or 'all'}".replace("/", "_")


def variant_of(cfg: dict[str, Any], base: dict[str, Any], varying: set[str]) -> str:
    parts = [str(cfg["algo"])]
    if cfg["algo"] != "sac" and cfg.get("teacher", "oracle") != "oracle":
        parts.append(teacher_label(str(cfg["teacher"])))
    for k in sorted(varying - {"algo", "env", "seed", "teacher"}):
        if cfg[k] != base.get(k):
            parts.append(f"{k}={cfg[k]}")
    return "-".join(parts)


def plan(spec: dict[str, Any], results: Path) -> list[PlannedRun]:
    """Every run of the spec, deduplicated by id, seeds outermost (a stopped sweep has every variant's first seeds).

    A setting names a variant only where it tells runs of the same task apart and differs from the defaults: a
    per-task budget set in a grid (the paper protocol's) is not part of the id, an ablation value is."""
    defaults = asdict(TrainConfig())
    base = {**defaults, **spec.get("defaults", {})}
    configs: list[tuple[dict[str, Any], list[str]]] = []
    for i, grid in enumerate(spec["grid"]):
        keys = list(grid)
        for combo in itertools.product(*(_as_list(k, grid[k], f"[[grid]] #{i + 1}") for k in keys)):
            cfg = {**base, **dict(zip(keys, combo, strict=True))}
            if cfg["algo"] == "sac":
                cfg["teacher"] = base["teacher"]  # SAC learns from the true reward: the teacher is irrelevant
            configs.append((cfg, keys))
    grid_keys = {k for g in spec["grid"] for k in g}
    values: dict[tuple[str, str], set[str]] = {}
    for cfg, _ in configs:
        for k in grid_keys:
            values.setdefault((cfg["env"], k), set()).add(repr(cfg[k]))
    runs: dict[str, PlannedRun] = {}
    for cfg, _ in configs:
        varying = {k for k in grid_keys if len(values[(cfg["env"], k)]) > 1}
        variant = variant_of(cfg, base, varying)
        run_id = f"{task_name(cfg['env'])}/{variant}/seed{cfg['seed']}"
        cfg["out"] = str(results / "runs" / run_id)
        try:
            resolved = asdict(resolve(TrainConfig(**cfg)))
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"run {run_id}: {e}") from None
        old = runs.get(run_id)
        if old is not None and old.config != resolved:
            raise ValueError(f"run {run_id} is planned twice with different settings")
        runs[run_id] = PlannedRun(run_id, task_name(cfg["env"]), variant, resolved)
    return sorted(runs.values(), key=lambda r: (r.config["seed"], r.task, r.variant))


def comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    """The options that decide what a run learns (config.json's ``teacher_fitted`` record is checked apart)."""
    return {k: v for k, v in cfg.items() if k not in IGNORED_IN_COMPARISON and k != "teacher_fitted"}


def check_fitted_teacher(d: Path, on_disk: dict[str, Any], config: dict[str, Any]) -> None:
    """A run directory trained with a fitted teacher is neither resumed nor counted finished once its teacher file
    has changed (config.json's ``teacher_fitted`` sha256); raises ValueError."""
    teacher = str(config.get("teacher", ""))
    old = on_disk.get("teacher_fitted")
    if not teacher.startswith(FITTED_PREFIX) or not isinstance(old, dict):
        return
    now = load_fitted_teacher(teacher)
    if old.get("sha256") != now.sha256:
        raise ValueError(
            f"{d} was trained with the teacher file {old.get('path')} (sha256 {str(old.get('sha256'))[:12]}...), "
            f"which now has sha256 {now.sha256[:12]}... (re-fitted or changed): restore it, or remove {d}"
        )


def state_of(run: PlannedRun) -> str:
    """finished, resumable (a checkpoint), or new; raises when the directory holds a different run."""
    d = Path(run.config["out"])
    cfg_path = d / "config.json"
    if cfg_path.exists():
        on_disk = json.loads(cfg_path.read_text())
        if comparable(on_disk) != comparable(run.config):
            diff = sorted(k for k in comparable(run.config) if on_disk.get(k) != run.config[k])
            raise ValueError(f"{d} holds a run with other settings ({', '.join(diff)}); remove it or use another --out")
        check_fitted_teacher(d, on_disk, run.config)
    summary = d / "summary.json"
    if summary.exists() and json.loads(summary.read_text()).get("step") == run.config["steps"]:
        return "finished"
    if (d / "checkpoint.pt").exists():
        return "resumable"
    return "new"


def train_planned_run(config: dict[str, Any], meta: dict[str, Any], threads: int) -> dict[str, Any]:
    """Train one run to its end (resuming when it has a checkpoint). Runs inside a Ray worker; never raises."""
    from trainer.pebble import train

    t0 = time.monotonic()
    out = Path(config["out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(meta, indent=2) + "\n")
    resumed = (out / "checkpoint.pt").exists()

    def outcome(status: str, error: str) -> dict[str, Any]:
        return {
            "run_id": meta["run_id"],
            "status": status,
            "resumed": resumed,
            "wall_s": time.monotonic() - t0,
            "host": socket.gethostname(),
            "error": error,
        }

    cfg = TrainConfig(**{**config, "resume": True, "progress": False, "threads": threads})
    progress_path = out / "progress.json"
    try:
        train(cfg, on_progress=lambda info: write_json(progress_path, info))
    except Exception:
        (out / "error.txt").write_text(traceback.format_exc())
        return outcome("failed", traceback.format_exc(limit=3))
    progress_path.unlink(missing_ok=True)
    (out / "error.txt").unlink(missing_ok=True)
    return outcome("finished", "")


def task_config(run: PlannedRun, opts: SweepOptions) -> dict[str, Any]:
    """The config a run's task trains with: the planned one, with its TensorBoard directory (``--tensorboard DIR``:
    DIR/<run id>)."""
    return {**run.config, "tensorboard": str(Path(opts.tensorboard) / run.run_id) if opts.tensorboard else None}


@contextmanager
def sweep_lock(results: Path) -> Iterator[None]:
    results.mkdir(parents=True, exist_ok=True)
    with (results / ".sweep.lock").open("w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"another sweep is running on {results}") from None
        yield


def steps_done(run: PlannedRun) -> int:
    d = Path(run.config["out"])
    for name in ("summary.json", "progress.json"):
        try:
            return int(json.loads((d / name).read_text())["step"])
        except (OSError, ValueError, KeyError):
            continue
    return 0


def fmt_s(s: float | None) -> str:
    if s is None:
        return "?"
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def log_row(results: Path, row: dict[str, Any]) -> None:
    path = results / "sweep-log.csv"
    cols = ["utc", "run_id", "status", "resumed", "wall_s", "host"]
    new = not path.exists()
    with path.open("a") as f:
        if new:
            f.write(",".join(cols) + "\n")
        f.write(",".join(str(row.get(c, "")) for c in cols) + "\n")


def run_sweep(spec_path: str | Path, opts: SweepOptions) -> int:
    spec = load_spec(spec_path)
    results = Path(opts.out or f"results/{spec['name']}")
    runs = plan(spec, results)
    states = {r.run_id: state_of(r) for r in runs}
    todo = [r for r in runs if states[r.run_id] != "finished"]
    counts = {s: sum(v == s for v in states.values()) for s in ("finished", "resumable", "new")}
    print(
        f"sweep {spec['name']}: {len(runs)} runs in {results} ({counts['finished']} finished, skipped; "
        f"{counts['resumable']} to resume; {counts['new']} new)",
        flush=True,
    )
    if opts.dry_run:
        for r in runs:
            print(f"  {states[r.run_id]:>9}  {r.run_id}")
        return 0
    if not todo:
        return 0
    with sweep_lock(results):
        (results / "spec.toml").write_text(Path(spec_path).read_text())
        meta = {
            "spec": spec["name"],
            "command": " ".join(["prefstudy", "sweep", *sys.argv[2:]]) if sys.argv[1:2] == ["sweep"] else "",
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}",
            "python": platform.python_version(),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        (results / "sweep.json").write_text(json.dumps(meta, indent=2) + "\n")
        return _drive(todo, runs, results, opts)


def _drive(todo: list[PlannedRun], runs: list[PlannedRun], results: Path, opts: SweepOptions) -> int:
    import ray

    if opts.address:
        ray.init(address=opts.address, log_to_driver=False, include_dashboard=False)
    else:
        ray.init(
            num_cpus=opts.slots or os.cpu_count() or 1,
            include_dashboard=False,
            log_to_driver=False,
            object_store_memory=100 * 1024**2,
        )
    remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(train_planned_run)
    total_steps = sum(r.config["steps"] for r in runs)
    by_id = {r.run_id: r for r in runs}

    pending = {
        remote.remote(task_config(r, opts), {"run_id": r.run_id, "task": r.task, "variant": r.variant}, opts.threads): (
            r.run_id
        )
        for r in todo
    }
    t0 = time.monotonic()
    samples: deque[tuple[float, int]] = deque([(t0, sum(steps_done(r) for r in runs))])
    failed: list[str] = []
    finished = len(runs) - len(todo)
    last_print = 0.0
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
            for ref in done:
                run_id = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:  # the worker process died (killed, out of memory): the run resumes next time
                    res = {"run_id": run_id, "status": "failed", "resumed": "", "wall_s": 0.0, "host": "",
                           "error": f"{type(e).__name__}: {e}"}  # fmt: skip
                res["utc"] = datetime.now(UTC).isoformat(timespec="seconds")
                res["wall_s"] = f"{res['wall_s']:.1f}"
                log_row(results, res)
                if res["status"] == "finished":
                    finished += 1
                    print(f"  done   {run_id} ({fmt_s(float(res['wall_s']))}{', resumed' if res['resumed'] else ''})")
                else:
                    failed.append(run_id)
                    why = res["error"].strip().splitlines()[-1]
                    print(f"  FAILED {run_id}: {why} (see {by_id[run_id].config['out']}/error.txt)")
            now = time.monotonic()
            if done or now - last_print >= opts.progress_every:
                last_print = now
                steps = sum(steps_done(r) for r in runs)
                # the rate over the last RATE_WINDOW_S, not since the start: it follows a machine that got busier
                # and the tail of a sweep, when fewer runs than slots are left
                samples.append((now, steps))
                while len(samples) > 2 and samples[1][0] <= now - RATE_WINDOW_S:
                    samples.popleft()
                t_old, s_old = samples[0]
                rate = (steps - s_old) / (now - t_old) if now > t_old else 0.0
                eta = (total_steps - steps) / rate if rate > 0 else None
                print(
                    f"sweep: {finished}/{len(runs)} runs done, {len(pending)} to go, {len(failed)} failed | "
                    f"{steps:,}/{total_steps:,} env steps, {rate:.0f} steps/s | elapsed {fmt_s(now - t0)}, "
                    f"ETA {fmt_s(eta)}",
                    flush=True,
                )
    except KeyboardInterrupt:
        print("sweep interrupted: running runs stop now and resume from their checkpoints next time", flush=True)
        return 130
    finally:
        ray.shutdown()
    if failed:
        print(f"sweep: {len(failed)} runs failed: {', '.join(failed)}; run the sweep again to retry them")
        return 1
    print(f"sweep: all {len(runs)} runs finished in {results}")
    return 0
