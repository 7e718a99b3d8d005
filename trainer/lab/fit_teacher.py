"""``prefstudy fit-teacher``: B-Pref teacher parameters fitted to each participant's labels by maximum likelihood.

The model, the fit and the intervals are :mod:`trainer.lab.teacher_likelihood`'s; this module reads a release
(or a study, through a temporary release), groups its labels by participant (and arm) and writes the teacher file.

The margin of a pair is ``--margin`` when given, else a ``margin`` column of the release where it has a value, else
the mean undiscounted return of the segments of the pair's feedback session (``run_id``, ``session``). That last one
is an estimate, and a biased one: the trainer's margin is the mean return of the last 10 training episodes scaled to a
segment, while a session's segments are chosen (by disagreement) from the last 100 episodes. The file then says so
(``margin_estimated``, ``warnings``) and so does the table. A margin is needed only where a threshold is fitted
(a participant with skip or equal labels).

The teacher file (JSON, ``format`` :data:`FORMAT`) holds, per participant (the release's salted hash) and pooled
(``all``), and with ``--by-arm`` per arm pooled (``arms``, keys ``all@<arm>``): ``teacher`` (the five
:class:`~trainer.teachers.TeacherParams` fields; beta may be the string "inf"), ``params`` (estimate, ``ci`` [lo, hi],
``identified``, ``note``, per parameter), counts, ``inconsistent`` labels, label statistics, the preference labels'
log-likelihood; and at the top the study version hash(es), the source, the margin rule (and whether it is
estimated), warnings and the interval method.
``prefstudy train --teacher fitted:FILE[#participant]`` reads it (:func:`trainer.teachers.load_fitted`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from trainer.lab.teacher_likelihood import PARAMS, FloatArray, Pairs, fit
from trainer.teachers import FITTED_FORMAT

FORMAT = FITTED_FORMAT


@dataclass
class FitTeacherOptions:
    """``prefstudy fit-teacher``: fit B-Pref teachers (beta, eps_mistake, eps_skip, eps_equal, gamma) to each
    participant of a study release by maximum likelihood, with 95% profile-likelihood intervals."""

    release: str | None = None
    """A release directory (prefstudy release --out DIR) holding pairs.parquet; or the path of a Parquet file."""
    study: str | None = None
    """Study slug: build its release with `prefstudy release` into a temporary directory, then fit (the prefstudy
    dispatcher does this, from the server's database as export reads it)."""
    out: str = "teacher.json"
    """The teacher file written (JSON); also printed as a table. An existing file is refused without --force."""
    force: bool = False
    """Overwrite an existing --out (runs trained with the old file then refuse to resume: they record its sha256)."""
    margin: float = 0.0
    """Margin of the skip/equal thresholds for every pair (0: the release's margin column, else each session's mean
    segment return)."""
    by_arm: bool = False
    """Also fit each participant per arm (keys <participant>@<arm>) and each arm pooled (all@<arm>, under arms)."""


# =============================================================================================================
# Data
# =============================================================================================================


def pad_rewards(rows: list[Any], where: str) -> FloatArray:
    """Per-step rewards of each row (lists of floats, possibly of different lengths) as [n, H_max], left-padded with
    zeros: both the undiscounted and the myopic returns (the last step weighs 1) are unchanged by it."""
    arrays = []
    for i, r in enumerate(rows):
        a = np.asarray(r if r is not None else [], dtype=np.float64).reshape(-1)
        if a.size == 0:
            raise ValueError(f"{where}: row {i} has no per-step rewards")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: row {i} has non-finite rewards")
        arrays.append(a)
    h = max((a.size for a in arrays), default=1)
    out = np.zeros((len(arrays), h))
    for i, a in enumerate(arrays):
        out[i, h - a.size :] = a
    return out


REQUIRED = ("participant", "kind", "y", "privileged_reward0", "privileged_reward1")


def read_release(path: str | Path) -> tuple[Any, int]:
    """The query rows of a release's ``pairs.parquet`` that carry both segments' per-step rewards (a pandas
    DataFrame), and how many query rows were left out for lacking them (a pair uploaded without its segments);
    raises ValueError naming what is wrong."""
    import pandas as pd

    p = Path(path)
    f = p / "pairs.parquet" if p.is_dir() else p
    if not f.exists():
        raise ValueError(f"{f}: no such file (give --release a directory written by `prefstudy release`)")
    try:
        df = pd.read_parquet(f)
    except Exception as e:  # pyarrow raises its own types for a file that is not Parquet
        raise ValueError(f"{f}: not a readable Parquet file ({e})") from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise ValueError(f"{f}: missing column(s) {', '.join(missing)} (the release contract's {', '.join(REQUIRED)})")
    df = df[df["kind"] == "query"].reset_index(drop=True)
    if df.empty:
        raise ValueError(f"{f}: no query rows (kind == 'query') to fit")
    has = df["privileged_reward0"].map(has_values) & df["privileged_reward1"].map(has_values)
    dropped = int((~has).sum())
    df = df[has].reset_index(drop=True)
    if df.empty:
        raise ValueError(f"{f}: no query row has both segments' per-step rewards (privileged_reward0/1)")
    y = df["y"].to_numpy(dtype=np.float64, na_value=np.nan)
    bad = ~(np.isnan(y) | np.isin(y, (0.0, 0.5, 1.0)))
    if bad.any():
        raise ValueError(f"{f}: y must be 0, 1, 0.5 or null (skip); row {int(np.flatnonzero(bad)[0])} has {y[bad][0]}")
    return df, dropped


def has_values(cell: Any) -> bool:
    """A Parquet list cell holds at least one value (not null, not empty)."""
    return cell is not None and not (isinstance(cell, float) and math.isnan(cell)) and len(cell) > 0


def pairs_of(df: Any, margin: float = 0.0, where: str = "pairs") -> tuple[Pairs, str, int]:
    """The rows of ``df`` as :class:`Pairs`, with the margin rule used (see the module docstring) and how many pairs'
    margins are the session-mean estimate (a margin column's missing values are estimated too)."""
    r0 = pad_rewards(list(df["privileged_reward0"]), f"{where}: privileged_reward0")
    r1 = pad_rewards(list(df["privileged_reward1"]), f"{where}: privileged_reward1")
    if r0.shape != r1.shape:
        h = max(r0.shape[1], r1.shape[1])
        r0 = np.pad(r0, ((0, 0), (h - r0.shape[1], 0)))
        r1 = np.pad(r1, ((0, 0), (h - r1.shape[1], 0)))
    y = df["y"].to_numpy(dtype=np.float64, na_value=np.nan)
    seg = 0.5 * (r0.sum(axis=1) + r1.sum(axis=1))
    keys = [c for c in ("run_id", "session") if c in df.columns]
    if keys:
        est = df.assign(_seg=seg).groupby(keys, dropna=False)["_seg"].transform("mean").to_numpy(dtype=np.float64)
        est_rule = f"mean segment return per {' and '.join(keys)}"
    else:
        est, est_rule = np.full(len(df), float(seg.mean())), "mean segment return of all pairs"
    if margin > 0:
        return Pairs(r0, r1, y, np.full(len(df), float(margin))), f"constant {margin:g} (--margin)", 0
    if "margin" in df.columns:
        m = pd_floats(df["margin"])
        missing = ~np.isfinite(m)
        if not missing.any():
            return Pairs(r0, r1, y, m), "the release's margin column", 0
        rule = f"the release's margin column; {int(missing.sum())} pair(s) without one: {est_rule}"
        return Pairs(r0, r1, y, np.where(missing, est, m)), rule, int(missing.sum())
    return Pairs(r0, r1, y, est), est_rule, len(df)


def pd_floats(col: Any) -> FloatArray:
    """A pandas column as float64 with NaN for missing values (nullable dtypes included)."""
    return np.asarray(col.astype("Float64").to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)


# =============================================================================================================
# The command
# =============================================================================================================


def describer(df: Any, mask: npt.NDArray[np.bool_]) -> Callable[[int], str]:
    """Names pair i of ``df[mask]`` in a message: its participant, run_id, session and pair_id (those present)."""
    rows = np.flatnonzero(mask)

    def describe(i: int) -> str:
        row = df.iloc[int(rows[i])]
        parts = [f"{c} {row[c]}" for c in ("participant", "run_id", "session", "pair_id") if c in df.columns]
        return "the pair of " + ", ".join(parts) if parts else f"pair {int(rows[i])}"

    return describe


MARGIN_WARNING = (
    "the margin is estimated ({rule}), not the trainer's (the mean return of its last 10 training episodes, scaled "
    "to a segment, which a release without a margin column does not hold): the skip/equal thresholds are fractions "
    "of this estimate, biased by the ratio of the two margins. Give --margin M or a release with a margin column."
)


def fit_release(df: Any, opts: FitTeacherOptions, source: str) -> dict[str, Any]:
    """The teacher file's content for the query rows ``df`` of a release."""
    pairs, rule, n_estimated = pairs_of(df, opts.margin, source)
    parts = df["participant"].astype(str).to_numpy()
    groups: dict[str, npt.NDArray[np.bool_]] = {p: parts == p for p in sorted(set(parts))}
    arm_groups: dict[str, npt.NDArray[np.bool_]] = {}
    if opts.by_arm:
        if "arm" not in df.columns:
            raise ValueError(f"{source}: --by-arm needs an arm column")
        arms = df["arm"].astype(str).to_numpy()
        for a in sorted(set(arms)):
            arm_groups[f"all@{a}"] = arms == a
            for p in sorted(set(parts[arms == a])):
                groups[f"{p}@{a}"] = (parts == p) & (arms == a)

    def fitted(mask: npt.NDArray[np.bool_]) -> dict[str, Any]:
        return fit(pairs.subset(mask), describer(df, mask)).as_json()

    fits = {k: fitted(m) for k, m in groups.items()}
    hashes: list[str] = []
    for col in ("study_version_hash", "definition_hash"):
        if col in df.columns:
            hashes = sorted({str(h) for h in df[col].dropna()})
            break
    estimated = n_estimated > 0
    return {
        "format": FORMAT,
        "source": source,
        "study_version_hash": hashes[0] if len(hashes) == 1 else None,
        "study_version_hashes": hashes,
        "margin": rule,
        "margin_estimated": estimated,
        "margin_estimated_pairs": n_estimated,
        "warnings": [MARGIN_WARNING.format(rule=rule)] if estimated else [],
        "interval_method": (
            "95% profile likelihood (drop of chi2_1(0.95)/2 = 1.92 from the maximum, the other parameters maximised); "
            "thresholds: the same under a lapse rate per rule (the hull of the values explaining as many labels as "
            "the estimate when every label is explained)"
        ),
        "participants": fits,
        "arms": {k: fitted(m) for k, m in arm_groups.items()},
        "all": fitted(np.ones(len(df), dtype=bool)),
    }


def fmt(e: dict[str, Any]) -> str:
    def f(x: Any) -> str:
        return "inf" if x == "inf" else f"{x:.3g}"

    mark = "" if e["identified"] else "?"
    return f"{f(e['estimate'])}{mark} [{f(e['ci'][0])}, {f(e['ci'][1])}]"


def table(doc: dict[str, Any]) -> str:
    """The teacher file as a printed table: one row per participant, per arm pooled, then ``all``; ? marks an
    unidentified value; the file's warnings (an estimated margin) follow."""
    head = ["participant", "labels", "skip", "equal", "inconsistent", *PARAMS]
    keyed = [*doc["participants"].items(), *doc.get("arms", {}).items(), ("all", doc["all"])]
    rows = [[k, *cells(v)] for k, v in keyed]
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
    body = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    foot = [
        "estimate [95% interval]; ? = not identified (see the file's notes); inconsistent = skip/equal labels the "
        "fitted thresholds do not explain"
    ]
    foot += [f"WARNING: {w}" for w in doc.get("warnings", [])]
    return "\n".join([line, *body, *foot])


def cells(v: dict[str, Any]) -> list[str]:
    inc = v["inconsistent"]
    return [
        str(v["n_labels"]),
        str(v["n_skip"]),
        str(v["n_equal"]),
        f"{inc['skip']}/{inc['equal']}",
        *(fmt(v["params"][p]) for p in PARAMS),
    ]


def fit_teacher_command(opts: FitTeacherOptions) -> Path:
    """``prefstudy fit-teacher --release DIR``: fit, write the teacher file, print the table."""
    if opts.study and not opts.release:
        raise ValueError(
            "--study is handled by the prefstudy dispatcher (it builds the release first); run `prefstudy fit-teacher "
            "--study SLUG`, or give --release DIR"
        )
    if not opts.release:
        raise ValueError("give --release DIR (a directory written by `prefstudy release`) or --study SLUG")
    if opts.margin < 0 or not math.isfinite(opts.margin):
        raise ValueError(f"--margin must be a positive number (or 0 for the release's), got {opts.margin}")
    out = Path(opts.out)
    if out.exists() and not opts.force:
        raise ValueError(
            f"{out} exists: runs trained with it record its sha256 and refuse to resume once it changes; give "
            "another --out, or --force to overwrite it"
        )
    df, dropped = read_release(opts.release)
    source = f"study {opts.study} (its release)" if opts.study else str(opts.release)
    doc = fit_release(df, opts, source)
    doc["left_out_without_rewards"] = dropped
    if dropped:
        print(f"left out {dropped} query pair(s) without per-step rewards (uploaded without their segments)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(out)
    print(table(doc))
    return out
