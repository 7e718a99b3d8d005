"""The dataset card (``README.md``) of a release, generated from the study definition and what was released: task,
arms, budgets, consent version (never the consent text), licence, counts per participant, control-pair agreement,
the files and their columns, the privileged columns, and how to load it."""

from __future__ import annotations

import statistics
from typing import Any

from server.studies.models import Study


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(_cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def render(*, study: Study, meta: dict[str, Any], arms: list[Any], people: list[dict[str, Any]], counts: Any) -> str:
    c = meta["counts"]
    arm_rows = [
        [
            a.name or "(the study's own)",
            a.algo,
            a.env,
            a.options.get("feedback_budget"),
            a.options.get("queries_per_session"),
            a.options.get("feedback_every"),
            a.options.get("segment_length"),
            a.options.get("steps"),
        ]
        for a in arms
    ]
    arm_names = [a.name or "-" for a in arms]  # the keys of the counts ("-": a study without arms)
    headers = [a.name or f"{a.algo} on {a.env}" for a in arms]
    count_rows = []
    for p in people:
        by_arm = counts.per_participant.get(p["participant"], {})
        count_rows.append([p["participant"], *(by_arm.get(n, 0) for n in arm_names), p["labels"], p["outcome"]])
    per_arm_stats = []
    for n in arm_names:
        values = [counts.per_participant.get(p["participant"], {}).get(n, 0) for p in people]
        values = [v for v in values if v]
        mean = statistics.fmean(values) if values else None
        std = statistics.stdev(values) if len(values) >= 2 else None
        per_arm_stats.append([headers[arm_names.index(n)], len(values), mean, std])
    quality_rows = [
        [
            p["participant"],
            p["gold_answered"],
            p["gold_agreement"],
            p["repeat_answered"],
            p["consistency"],
            p["flagged"],
        ]
        for p in people
        if p["gold_answered"] or p["repeat_answered"]
    ]
    gold = sum(p["gold_answered"] for p in people)
    gold_agreed = sum(round((p["gold_agreement"] or 0) * p["gold_answered"]) for p in people)
    rep = sum(p["repeat_answered"] for p in people)
    rep_ok = sum(round((p["consistency"] or 0) * p["repeat_answered"]) for p in people)
    minari = meta["minari"]
    task = (study.task_text or "").strip()
    algos = ", ".join(sorted({a.algo for a in arms}))
    parts = [
        f"# {study.title}: preference labels of study `{study.slug}`",
        "",
        f"People (or, in a simulated study, scripted participants) compared pairs of short clips of an agent's own "
        f"behaviour and said which was better; the agent learned a reward from their answers ({algos}). "
        "This release holds every label they gave on the pairs the trainer asked, with both segments' observations "
        "and actions, made by `prefstudy release`.",
        "",
        f"- **Licence:** {study.licence or 'not stated in the study file (ask the study team before reuse)'}",
        f"- **Study definition:** version {study.definition_version}, hash `{study.definition_hash}`",
        f"- **Consent version:** {study.consent_version} (the consent text itself is not part of the release)",
        f"- **Assignment:** {study.assignment}" + (f", arms {', '.join(arm_names)}" if study.arms else ""),
        f"- **Answers allowed:** {', '.join(study.allowed_answers)}",
        f"- **Counts:** {c['pairs']} labelled pairs ({c['pairs_with_segments']} with segment arrays; without: "
        f"{c['segments_not_uploaded']} not uploaded, {c['segments_mismatched']} with other segment ids at their "
        f"place, {c['unreadable_segments']} unreadable), "
        f"{c['segments']} distinct segments, {c['participants']} participants, {c['controls']} control pairs"
        + (f", {c['clips']} clips" if meta["with_clips"] else ", no clips (released without --with-clips)"),
        "",
        "## Task",
        "",
        "> " + task.replace("\n", "\n> ") if task else "(no task text)",
        "",
        "## Arms and budgets",
        "",
        _table(
            [
                "arm",
                "algorithm",
                "env",
                "feedback budget",
                "queries per session",
                "feedback every (steps)",
                "segment length",
                "steps",
            ],
            arm_rows,
        ),
        "",
        "## Labels per participant",
        "",
        "Participants appear only as salted hashes (`p-` and 16 hex digits of HMAC-SHA256 under a secret salt the "
        "study keeps in its database): the same participant has the same hash in every release of this study.",
        "",
        _table(["participant", *headers, "labels (all)", "outcome"], count_rows),
        "",
        _table(["arm", "participants with labels", "mean labels", "std (ddof=1)"], per_arm_stats),
        "",
        "## Agreement (control pairs)",
        "",
    ]
    if quality_rows:
        parts += [
            f"Gold pairs: {gold_agreed}/{gold} answers with a side picked the clip with the higher true return"
            + (f" ({gold_agreed / gold:.1%})" if gold else "")
            + f"; repeated pairs: {rep_ok}/{rep} answers consistent with the first answer"
            + (f" ({rep_ok / rep:.1%})" if rep else "")
            + ".",
            "",
            _table(
                ["participant", "gold answered", "gold agreement", "repeats answered", "consistency", "flagged"],
                quality_rows,
            ),
            "",
        ]
    else:
        parts += ["The study showed no control pairs.", ""]
    parts += [
        "## Files",
        "",
        "- `pairs.parquet`: one row per label on a query pair (the rows of `prefstudy export labels`). `segment0_obs`, "
        "`segment1_obs`, `segment0_act`, `segment1_act`: `list<list<float32>>`, T x dim; `choice_shown`: the key "
        "pressed; `swapped`: segment 1 was shown on the left; `choice`: the answer in segment terms (left = segment "
        "0); `y`: 0.0 segment 0 preferred, 1.0 segment 1, 0.5 equal, null can't tell; `response_ms`; `arm`, `run_id`, "
        "`session`, `pair_id`, `study_version_hash`. `has_segments` is false where the worker uploaded no arrays.",
        "- `controls.parquet`: the control pairs shown and their answers (`kind` gold or repeat, sides as shown).",
        "- `participants.parquet`: one row per consenting participant (hash, arm, labels, control-pair figures, "
        "outcome).",
    ]
    if minari:
        parts.append(
            "- `minari/`: the segments as Minari datasets (one episode per distinct segment: T observations, T - 1 "
            "actions and true rewards, the last step a truncation): "
            + ", ".join(f"`{d['dataset_id']}` ({d['env']}, {d['episodes']} episodes)" for d in minari)
            + ". `episodes.parquet` beside each maps episodes to runs, segment ids and participants."
        )
    if meta["with_clips"]:
        parts.append(
            "- `clips/<sha256>.mp4`: every clip shown, named by its content hash; `clips/render.json` gives each "
            "clip's render settings."
        )
    parts += [
        "- `release.json`: the metadata (study, versions, arms, counts, every file's SHA-256).",
        "",
        "## Privileged columns",
        "",
        "`privileged_reward0`, `privileged_reward1` (per-step true rewards of each segment, float64) and "
        "`privileged_return0`, `privileged_return1` (their float64 sums; for a pair without arrays, the true return "
        "its worker sent with it, which is a float32 sum and so may differ in the last bits from a sum of the "
        "released rewards, as the labels export's `true_return0/1` do), and in `controls.parquet` "
        "`privileged_return_left`/`_right`, are the environment's true rewards. Participants never saw them; they "
        "are here for fitting simulated teachers to people (`prefstudy fit-teacher`) and for scoring learned "
        "rewards. Do not feed them to a method that is meant to learn from the labels alone.",
        "",
        "`margin` (float64, per pair, null where the worker did not report it) is the trainer's feedback margin "
        "when the pair's session was asked (B-Pref's: the mean true return of its last training episodes scaled to "
        "a segment), the scale of a simulated teacher's skip and equal thresholds.",
        "",
        "## Loading",
        "",
        "```python",
        *(["import os", ""] if minari else []),
        "import datasets",
        *(["import minari"] if minari else []),
        "import pandas as pd",
        "",
        'pairs = pd.read_parquet("pairs.parquet")',
        'ds = datasets.load_dataset("parquet", data_files="pairs.parquet", split="train")',
    ]
    if minari:
        parts += [
            'os.environ["MINARI_DATASETS_PATH"] = os.path.abspath("minari")',
            f'segments = minari.load_dataset("{minari[0]["dataset_id"]}")',
        ]
    parts += [
        "```",
        "",
        "## What is not in the release",
        "",
        "Participant ids (Prolific or study-link ids), Prolific study and session ids, the consent text, the times "
        "at which answers were given, and the salt of the participant hashes.",
        "",
    ]
    return "\n".join(parts)
