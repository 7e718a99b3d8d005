"""Segments reach the server (the upload's checks, its idempotence, its size limit) and `prefstudy release` makes a
dataset of a study (Parquet read by pandas and by `datasets`, Minari read by minari, clips by hash, salted
participant hashes, the card), on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import hmac
import io
import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from sqlalchemy import func, select

from server.admin.exports import labels_table
from server.core.all_models import FeedbackSession, Label, PairSegments, Participant, QueryPair, Study
from server.core.middleware import MAX_SEGMENT_BYTES
from server.core.settings import get_settings
from tests.server.conftest import ADMIN, WORKER, fake_mp4, study_body

T, OBS, ACT = 10, 39, 4  # study_body's segment length; Meta-World's observation and action sizes
PIDS = ("PID-Alpha-93xk", "PID-Bravo-27qm")
ANSWERS = ["left", "right", "equal", "cant_tell"]
Y = {"left": 0.0, "right": 1.0, "equal": 0.5, "cant_tell": None}
RENDER = {"width": 64, "height": 64, "fps": 25, "camera": "corner4"}
PROLIFIC_STUDY, PROLIFIC_SESSION = "STUDY-Zulu-61pq8", "SESSION-Yankee-48wr3"
"""Prolific's ids of every entry: never released (searched for in every byte and every decoded cell)."""
MARGINS = (3.25, 0.0625)
"""The trainer's feedback margin each participant's session reports (released per pair)."""


def arrays(seed: int, length: int = T, obs: int = OBS, act: int = ACT) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs0": rng.normal(size=(length, obs)).astype(np.float32),
        "act0": rng.uniform(-1, 1, size=(length, act)).astype(np.float32),
        "reward0": rng.uniform(0, 10, size=length).astype(np.float32),
        "obs1": rng.normal(size=(length, obs)).astype(np.float32),
        "act1": rng.uniform(-1, 1, size=(length, act)).astype(np.float32),
        "reward1": rng.uniform(0, 10, size=length).astype(np.float32),
    }


def npz(a: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **a)
    return buf.getvalue()


def enter(client, pid: str) -> None:
    r = client.post(
        "/api/studies/demo/enter",
        json={"PROLIFIC_PID": pid, "STUDY_ID": PROLIFIC_STUDY, "SESSION_ID": f"{PROLIFIC_SESSION}-{pid}"},
    )
    assert r.status_code == 200, r.text
    r = client.post("/api/me/consent", json={"agree": True, "consent_version": "1"})
    assert r.status_code == 200, r.text


def claim(client) -> tuple[str, dict[str, str]]:
    r = client.post("/api/trainer/claim", json={"worker_id": "w"}, headers=WORKER)
    assert r.status_code == 200, r.text
    run = r.json()
    return f"/api/trainer/runs/{run['run_id']}", {"Authorization": f"Bearer {run['token']}"}


def seg_url(base: str, index: int, pos: int) -> str:
    return f"{base}/sessions/{index}/pairs/{pos}/segments"


def put_pair(client, base, h, index, pos, seed, with_segments=True, render=None) -> dict[str, np.ndarray]:
    a = arrays(seed)
    ids = {"segment0": f"e{seed}:t0", "segment1": f"e{seed}:t5"}
    if with_segments:
        r = client.put(seg_url(base, index, pos), params=ids, content=npz(a), headers=h)
        assert r.status_code == 201, r.text
    clips = []
    for k in range(2):
        sha, body = fake_mp4(seed * 10 + k)
        assert client.put(f"{base}/clips/{sha}", content=body, headers=h).status_code == 204
        clips.append(sha)
    r = client.post(
        f"{base}/sessions/{index}/pairs",
        headers=h,
        json={"position": pos, **ids, "clip0": clips[0], "clip1": clips[1],
              "true_return0": float(a["reward0"].sum()), "true_return1": float(a["reward1"].sum())},
    )  # fmt: skip
    assert r.status_code == 204, r.text
    return a


def label_all(client, choices: list[str]) -> None:
    for choice in choices:
        q = client.get("/api/me/next").json()["query"]
        r = client.post("/api/me/labels", json={"query_id": q["query_id"], "choice": choice, "response_ms": 1234})
        assert r.status_code in (200, 201), r.text


def decoded_text(root: Path) -> dict[Path, str]:
    """Every Parquet file under ``root`` (the release's tables, minari's episodes.parquet), decoded: its cells as
    text (a zstd-compressed Parquet file holds no string literally)."""
    got = {p: pd.read_parquet(p).astype(str).to_csv() for p in sorted(root.rglob("*.parquet"))}
    assert got, f"no Parquet file under {root}"
    return got


def rows(app, model) -> int:
    with app.state.sessionmaker() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


# ---- the upload


def test_segment_upload_checks_shapes_and_size_and_is_idempotent(client, app):
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, "alice")
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1000, "size": 2}, headers=h).status_code == 201
    ids = {"segment0": "e1:t0", "segment1": "e2:t3"}
    good = arrays(1)

    def put(body: bytes, pos: int = 0, params=None):
        return client.put(seg_url(base, 0, pos), params=params or ids, content=body, headers=h)

    bad = {
        "9 steps, but the run's segments have 10": npz({**good, "obs1": good["obs1"][:9]}),
        "reward0: dtype float64 (float32 expected)": npz({**good, "reward0": good["reward0"].astype(np.float64)}),
        "obs0 and obs1 differ in shape": npz({**good, "obs1": np.zeros((T, 7), np.float32)}),
        "act1: shape [10] has 1 dimensions, not 2": npz({**good, "act1": np.zeros(T, np.float32)}),
        "missing ['reward1.npy']": npz({k: v for k, v in good.items() if k != "reward1"}),
        "not an .npz archive": b"\x93NUMPY" + bytes(100),
        "unexpected ['x.npy']": npz({**good, "x": np.zeros(1, np.float32)}),
    }
    for why, body in bad.items():
        r = put(body)
        assert r.status_code == 422 and why in r.json()["detail"], (why, r.text)
    # a member whose declared size is not what its header implies (a zip bomb would declare more)
    zbuf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(npz(good))) as src, zipfile.ZipFile(zbuf, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info.filename, data + bytes(64) if info.filename == "obs0.npy" else data)
    r = put(zbuf.getvalue())
    assert r.status_code == 422 and "obs0: the archive declares" in r.json()["detail"]
    gbuf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(npz(good))) as src, zipfile.ZipFile(gbuf, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, b"not numpy at all" if info.filename == "act0.npy" else src.read(info))
    r = put(gbuf.getvalue())
    assert r.status_code == 422 and "act0.npy: not a .npy array" in r.json()["detail"]
    r = put(npz(good), pos=2)
    assert r.status_code == 422 and "position 2 outside session of 2" in r.json()["detail"]
    r = client.put(seg_url(base, 0, 0), params=ids, content=bytes(MAX_SEGMENT_BYTES + 1), headers=h)
    assert (
        r.status_code == 413
        and r.json()["detail"] == f"segment arrays larger than {MAX_SEGMENT_BYTES} bytes (compressed)"
    )
    r = put(npz(good), params={"segment0": "e1\x00", "segment1": "e2:t3"})
    assert r.status_code == 422  # no NUL character reaches either database
    r = client.put(seg_url(base, 0, 0), params=ids, content=npz(good), headers={"Authorization": "Bearer nope"})
    assert r.status_code in (401, 403)
    assert rows(app, PairSegments) == 0  # nothing refused was stored

    assert put(npz(good)).status_code == 201
    assert put(npz(good)).status_code == 204  # a resumed worker uploads again: no duplicate, no error
    assert rows(app, PairSegments) == 1
    # segments left by a worker that died before adding its pair are replaced by the pair's own
    other = {"segment0": "e7:t0", "segment1": "e8:t0"}
    assert put(npz(arrays(2)), params=other).status_code == 201
    with app.state.sessionmaker() as s:
        (stored,) = s.scalars(select(PairSegments)).all()
        assert (stored.segment0, stored.segment1, stored.length, stored.obs_dim, stored.act_dim) == (
            "e7:t0",
            "e8:t0",
            T,
            OBS,
            ACT,
        )
        assert stored.size == len(stored.data) and bytes(stored.data).startswith(b"PK\x03\x04")
    # once the pair exists, its place takes only its own segments
    sha0, b0 = fake_mp4(1)
    sha1, b1 = fake_mp4(2)
    for sha, b in ((sha0, b0), (sha1, b1)):
        assert client.put(f"{base}/clips/{sha}", content=b, headers=h).status_code == 204
    pair = {"position": 0, **other, "clip0": sha0, "clip1": sha1}
    assert client.post(f"{base}/sessions/0/pairs", json=pair, headers=h).status_code == 204
    r = put(npz(good))
    assert r.status_code == 409 and "holds a pair of segments e7:t0, e8:t0" in r.json()["detail"]
    assert put(npz(arrays(2)), params=other).status_code == 204
    assert rows(app, PairSegments) == 1


# ---- the release


def make_study(client) -> dict[str, dict[str, np.ndarray]]:
    """Two participants in two arms (blocked), randomised placement, every kind of answer; one pair uploaded without
    segments (a worker from before the segment upload). Returns the arrays uploaded per (participant, position)."""
    body = study_body(
        allowed_answers=ANSWERS,
        randomise_placement=True,
        arms=[{"name": "pebble-arm", "algo": "pebble"}, {"name": "adloss-arm", "algo": "adloss"}],
        licence="CC-BY-4.0",
    )
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    uploaded = {}
    for n, (pid, choices) in enumerate(zip(PIDS, (["left", "right", "equal"], ["cant_tell", "right"]), strict=True)):
        enter(client, pid)
        base, h = claim(client)
        r = client.post(
            f"{base}/sessions",
            json={"index": 0, "step": 1000, "size": len(choices), "render": RENDER, "margin": MARGINS[n]},
            headers=h,
        )
        assert r.status_code == 201, r.text
        for pos in range(len(choices)):
            with_segments = not (n == 1 and pos == 1)
            uploaded[f"{pid}/{pos}"] = put_pair(client, base, h, 0, pos, 10 * n + pos + 1, with_segments)
        label_all(client, choices)
    return uploaded


@pytest.fixture
def cli_env(settings, db_url, monkeypatch):
    from server.cli import main

    monkeypatch.setenv("PREFSTUDY_DATABASE_URL", db_url)
    monkeypatch.setenv("PREFSTUDY_DATA_DIR", str(settings.data_dir))
    get_settings.cache_clear()
    yield main
    get_settings.cache_clear()


def test_release_of_a_study(client, app, cli_env, tmp_path, capsys, monkeypatch):
    import datasets
    import minari

    from server.studies import placement

    # placement is forced (position 1 of each session swapped), so the release maps both cases whatever the ids
    monkeypatch.setattr(placement, "is_swapped", lambda *, session, run, session_index, position: position == 1)
    uploaded = make_study(client)
    main = cli_env
    out = tmp_path / "release"
    assert main(["release", "--study", "demo", "--out", str(out), "--with-clips"]) == 0
    cap = capsys.readouterr()
    assert "prefstudy release: pairs: 5/5" in cap.err and "5 labelled pairs (4 with segments)" in cap.out

    # the pairs: pandas and datasets read them as they are; one row per label of the labels export
    pairs = pd.read_parquet(out / "pairs.parquet")
    with app.state.sessionmaker() as s:
        study = s.scalar(select(Study))
        export = labels_table(session=s, study=study)
        salt = study.release_salt
        db = {
            lab.id: (qp.swapped, lab.choice, qp.id)
            for lab, qp in s.execute(select(Label, QueryPair).join(QueryPair, QueryPair.id == Label.query_id))
        }
    assert len(pairs) == len(export.rows) == 5
    hf = datasets.load_dataset(
        "parquet", data_files=str(out / "pairs.parquet"), split="train", cache_dir=str(tmp_path / "hf")
    )
    assert hf.num_rows == 5 and hf.features["segment0_obs"].feature.feature.dtype == "float32"
    assert hf[0]["participant"] == pairs.participant[0]
    schema = pq.read_schema(out / "pairs.parquet")
    assert str(schema.field("segment0_obs").type) == "list<element: list<element: float>>"
    assert str(schema.field("privileged_reward0").type) == "list<element: double>"

    # participants: the salted hash of their id, the same as HMAC-SHA256 under the study's salt
    expect = {pid: "p-" + hmac.new(salt.encode(), pid.encode(), hashlib.sha256).hexdigest()[:16] for pid in PIDS}
    assert list(pairs.participant) == [expect[PIDS[0]]] * 3 + [expect[PIDS[1]]] * 2
    assert (
        list(pairs.arm) == ["pebble-arm"] * 3 + ["adloss-arm"] * 2
        or list(pairs.arm) == ["adloss-arm"] * 3 + ["pebble-arm"] * 2
    )
    assert set(pairs.kind) == {"query"} and list(pairs.algo) == [a.split("-")[0] for a in pairs.arm]

    # the label as shown and as meant, hand-mapped: the swap flips left and right only
    pressed = ["left", "right", "equal", "cant_tell", "right"]
    assert list(pairs.choice_shown) == pressed
    assert list(pairs.swapped) == [False, True, False, False, True]
    assert list(pairs.choice) == ["left", "left", "equal", "cant_tell", "left"]  # by hand: the swap flips a side
    assert list(pairs.y.fillna(-1.0)) == [0.0, 0.0, 0.5, -1.0, 0.0]
    # the trainer's margin each session reported, per pair (a fitted teacher's skip/equal scale)
    assert str(pq.read_schema(out / "pairs.parquet").field("margin").type) == "double"
    assert list(pairs.margin) == [MARGINS[0]] * 3 + [MARGINS[1]] * 2
    by_pair = {pair_id: (swapped, choice) for swapped, choice, pair_id in db.values()}
    for row in pairs.itertuples():
        swapped, choice = by_pair[row.pair_id]
        assert (row.swapped, row.choice_shown) == (swapped, choice)
        meant = {"left": "right", "right": "left"}.get(choice, choice) if swapped else choice
        assert row.choice == meant
        assert (row.y is None or np.isnan(row.y)) if Y[meant] is None else row.y == Y[meant]
        assert row.response_ms == 1234.0

    # segments: the uploaded arrays, exactly, with their shapes and dtypes; the one pair without segments is null
    assert list(pairs.has_segments) == [True, True, True, True, False]
    for i, row in enumerate(pairs.itertuples()):
        key = f"{PIDS[0]}/{i}" if i < 3 else f"{PIDS[1]}/{i - 3}"
        if not row.has_segments:
            assert row.segment0_obs is None and row.privileged_reward0 is None
            assert row.privileged_return0 == pytest.approx(float(uploaded[key]["reward0"].sum()))  # the pair's own
            continue
        a = uploaded[key]
        for col, name in (("segment0_obs", "obs0"), ("segment1_obs", "obs1"), ("segment0_act", "act0"),
                          ("segment1_act", "act1")):  # fmt: skip
            got = np.stack(getattr(row, col))
            assert got.dtype == np.float32 and got.shape == a[name].shape and np.array_equal(got, a[name])
        r0 = np.asarray(row.privileged_reward0)
        assert r0.dtype == np.float64 and r0.shape == (T,) and np.array_equal(r0, a["reward0"].astype(np.float64))
        assert row.privileged_return1 == pytest.approx(float(a["reward1"].astype(np.float64).sum()), abs=1e-9)
        assert row.segment_length == T

    # the other tables
    people = pd.read_parquet(out / "participants.parquet")
    assert sorted(people.participant) == sorted(expect.values()) and sorted(people.labels) == [2, 3]
    assert len(pd.read_parquet(out / "controls.parquet")) == 0

    # Minari: one dataset (both arms train window-open), one episode per distinct segment
    meta = json.loads((out / "release.json").read_text())
    (ds_meta,) = meta["minari"]
    assert ds_meta["dataset_id"] == "prefstudy/demo-window-open-v1" and ds_meta["episodes"] == 8
    os.environ["MINARI_DATASETS_PATH"] = str(out / "minari")
    try:
        ds = minari.load_dataset("prefstudy/demo-window-open-v1")
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    assert ds.total_episodes == 8 and ds.total_steps == 8 * (T - 1)
    ep = ds[0]
    first = uploaded[f"{PIDS[0]}/0"]
    assert ep.observations.shape == (T, OBS) and np.array_equal(ep.observations, first["obs0"])
    assert np.array_equal(ep.actions, first["act0"][: T - 1]) and ep.truncations[-1] and not ep.terminations.any()

    # clips by content hash with their render settings
    render = json.loads((out / "clips" / "render.json").read_text())
    assert len(render) == 10 and all(v["render"] == RENDER for v in render.values())
    for sha in render:
        assert hashlib.sha256((out / "clips" / f"{sha}.mp4").read_bytes()).hexdigest() == sha

    # metadata and card
    assert meta["counts"] == {"pairs": 5, "pairs_with_segments": 4, "segments_not_uploaded": 1,
                              "segments_mismatched": 0, "unreadable_segments": 0, "segments": 8, "participants": 2,
                              "controls": 0, "clips": 10}  # fmt: skip
    assert meta["licence"] == "CC-BY-4.0" and set(meta["privileged_columns"]) >= {"privileged_reward0"}
    for name, info in meta["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == info["sha256"]
    card = (out / "README.md").read_text()
    assert "pebble-arm" in card and "adloss-arm" in card and "CC-BY-4.0" in card and "Consent version:** 1" in card
    assert (
        "5 labelled pairs (4 with segment arrays; without: 1 not uploaded, 0 with other segment ids at their place, "
        "0 unreadable), 8 distinct segments, 2 participants" in card
    )
    for pid, n in zip(PIDS, (3, 2), strict=True):
        arm = pairs.arm[pairs.participant == expect[pid]].iloc[0]
        line = next(x for x in card.splitlines() if x.startswith(f"| {expect[pid]} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        arm_cols = ["pebble-arm", "adloss-arm"]
        assert cells[1 + arm_cols.index(arm)] == str(n) and cells[3] == str(n)

    # no raw participant id, no salt, no consent text anywhere: every byte of every file, and every decoded cell
    secrets_ = [p.encode() for p in PIDS] + [p.lower().encode() for p in PIDS] + [salt.encode()]
    secrets_ += [b"You may stop at any time.", PROLIFIC_STUDY.encode(), PROLIFIC_SESSION.encode()]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) >= 16
    for f in files:
        data = f.read_bytes()
        assert not any(x in data for x in secrets_), f
    decoded = decoded_text(out)
    assert out / "minari" / "prefstudy" / "demo-window-open-v1" / "episodes.parquet" in decoded
    assert len(decoded) == 4
    for f, text in decoded.items():
        assert expect[PIDS[0]] in text or f.name == "controls.parquet"  # the decoding does find the cells
        assert not any(x.decode() in text for x in secrets_), f

    # a second release of the study gives every participant the same hash
    out2 = tmp_path / "again"
    assert main(["release", "--study", "demo", "--out", str(out2)]) == 0
    assert list(pd.read_parquet(out2 / "pairs.parquet").participant) == list(pairs.participant)
    assert not (out2 / "clips").exists()


def test_release_refuses_bad_input_and_writes_nothing(client, app, cli_env, tmp_path, capsys):
    make_study(client)
    main = cli_env
    out = tmp_path / "rel"
    assert main(["release", "--study", "nope", "--out", str(out)]) == 2
    assert "no study 'nope'" in capsys.readouterr().err and not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["release", "--study", "demo", "--out", str(out)]) == 2
    assert "is not empty (use --force to replace it)" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    file_out = tmp_path / "a-file"
    file_out.write_text("x")
    assert main(["release", "--study", "demo", "--out", str(file_out)]) == 2
    assert "is not a directory" in capsys.readouterr().err and file_out.read_text() == "x"
    # a clip missing from the store: an error naming it, and nothing left behind
    with app.state.sessionmaker() as s:
        sha = s.scalars(select(QueryPair.clip0)).first()
    clip = Path(os.environ["PREFSTUDY_DATA_DIR"]) / "clips" / sha[:2] / f"{sha}.mp4"
    clip.rename(clip.with_suffix(".gone"))
    fresh = tmp_path / "fresh"
    assert main(["release", "--study", "demo", "--out", str(fresh), "--with-clips"]) == 2
    assert f"clip {sha} is not in the clip store" in capsys.readouterr().err
    assert not fresh.exists() and not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    nested = tmp_path / "new-parent" / "rel"  # nor a parent directory made for it
    assert main(["release", "--study", "demo", "--out", str(nested), "--with-clips"]) == 2
    assert not (tmp_path / "new-parent").exists()
    clip.with_suffix(".gone").rename(clip)
    # what a release killed midway left (its process is gone) is cleared by the next release beside it
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".fresh.partial-{dead.pid}-abc"
    stale.mkdir()
    (stale / "pairs.parquet").write_bytes(b"half")
    assert main(["release", "--study", "demo", "--out", str(fresh)]) == 0
    assert not stale.exists() and (fresh / "release.json").exists()
    # --force replaces a release or an empty directory only: never a directory of something else
    assert main(["release", "--study", "demo", "--out", str(out), "--force"]) == 2
    assert "is not a prefstudy release" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    # never the server's own data: the data dir, the clip store, a directory holding them or the SQLite file
    data_dir = Path(os.environ["PREFSTUDY_DATA_DIR"])
    (data_dir / "release.json").write_text(json.dumps({"format": "prefstudy-release"}))  # even one that looks so
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    guarded = [data_dir, data_dir / "clips", tmp_path]
    with app.state.sessionmaker() as s:
        url = s.get_bind().url
    if url.get_backend_name() == "sqlite":
        guarded.append(Path(url.database))
    for target in guarded:
        for force in ([], ["--force"]):
            assert main(["release", "--study", "demo", "--out", str(target), *force]) == 2, target
            err = capsys.readouterr().err
            assert "holds the server's data" in err or (target.is_file() and "not a directory" in err), err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing deleted, nothing written
    # --force replaces an earlier release with the whole new one
    out.joinpath("keep.txt").unlink()
    assert main(["release", "--study", "demo", "--out", str(out)]) == 0  # an empty directory
    (out / "stale.txt").write_text("from before")
    assert main(["release", "--study", "demo", "--out", str(out), "--force"]) == 0
    assert not (out / "stale.txt").exists() and (out / "pairs.parquet").exists()
    assert sorted(p.name for p in out.iterdir()) == [
        "README.md", "controls.parquet", "minari", "pairs.parquet", "participants.parquet", "release.json"]  # fmt: skip
    with app.state.sessionmaker() as s:
        assert s.scalar(select(func.count()).select_from(FeedbackSession)) == 2  # the release changed no study data


def test_release_has_the_control_pairs_and_the_cards_agreement(client, app, cli_env, tmp_path):
    """Gold pairs (one due after every label) are released in controls.parquet as the server holds them, and the
    card's agreement figures are the participant's: agreeing gold answers over gold answers with a side."""
    body = study_body(controls={"gold_rate": 1.0, "gold_margin": 0.5}, feedback_budget=10)
    assert client.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 4}, headers=h).status_code == 201
    for pos in range(4):
        put_pair(client, base, h, 0, pos, pos + 1)
    answered = 0
    while (nxt := client.get("/api/me/next").json())["state"] == "query":
        # left every time: a gold pair agrees when its higher-return clip is on the left
        r = client.post(
            "/api/me/labels", json={"query_id": nxt["query"]["query_id"], "choice": "left", "response_ms": 9}
        )
        assert r.status_code in (200, 201), r.text
        answered += 1
    from server.core.all_models import ControlPair

    with app.state.sessionmaker() as s:
        ctl = s.scalars(select(ControlPair).order_by(ControlPair.id)).all()
        returns = {}  # clip -> the true return its pair was uploaded with (put_pair: the sum of its rewards)
        for qp in s.scalars(select(QueryPair)):
            returns[qp.clip0], returns[qp.clip1] = qp.true_return0, qp.true_return1
        # by hand: the answer is always "left", so it agrees when the left clip has the higher true return
        want = [
            ("gold", "left" if returns[c.clip0] > returns[c.clip1] else "right", "left",
             returns[c.clip0] > returns[c.clip1])
            for c in ctl
        ]  # fmt: skip
    assert len(ctl) >= 2 and answered == 4 + len(ctl) and {c.kind for c in ctl} == {"gold"}
    out = tmp_path / "rel"
    assert cli_env(["release", "--study", "demo", "--out", str(out)]) == 0
    got = pd.read_parquet(out / "controls.parquet")
    assert [tuple(r) for r in got[["kind", "expected_shown", "choice_shown", "agrees"]].itertuples(index=False)] == want
    agreed = sum(1 for w in want if w[3])
    people = pd.read_parquet(out / "participants.parquet")
    assert people.gold_answered.tolist() == [len(want)] and people.labels.tolist() == [4]
    assert people.gold_agreement.tolist() == [pytest.approx(agreed / len(want))]
    card = (out / "README.md").read_text()
    assert f"Gold pairs: {agreed}/{len(want)} answers with a side picked the clip with the higher true return" in card
    assert len(pd.read_parquet(out / "pairs.parquet")) == 4  # control answers are not labels


def flip_near_end(body: bytes, member: str) -> bytes:
    """``body`` with one byte of ``member``'s compressed data flipped 10 bytes before its end."""
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        info = zf.getinfo(member)
    off = info.header_offset
    name_len, extra_len = (int.from_bytes(body[off + k : off + k + 2], "little") for k in (26, 28))
    start = off + 30 + name_len + extra_len
    assert info.compress_size > 4096  # past what a header-only check reads
    at = start + info.compress_size - 10
    return body[:at] + bytes([body[at] ^ 0xFF]) + body[at + 1 :]


def test_segment_upload_reads_every_member_and_the_latest_upload_wins(client, app, cli_env, tmp_path):
    """At T = 50 (a member's data runs past the first 4 KB): damage near the end of a member, NaN or infinite
    values, repeated member names, trailing bytes and other compression methods are all refused at upload; while no
    pair exists at a place the latest upload replaces the arrays there; a pair naming other ids than the uploaded
    segments is refused."""
    long = 50
    assert client.post("/api/admin/studies", json=study_body(segment_length=long), headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h).status_code == 201
    ids = {"segment0": "e1:t0", "segment1": "e2:t3"}
    good = arrays(1, length=long)

    def put(body: bytes):
        return client.put(seg_url(base, 0, 0), params=ids, content=body, headers=h)

    nan = {**good, "reward1": good["reward1"].copy()}
    nan["reward1"][7] = np.nan
    inf = {**good, "obs0": good["obs0"].copy()}
    inf["obs0"][3, 2] = np.inf
    dup = io.BytesIO()
    with (
        zipfile.ZipFile(io.BytesIO(npz(good))) as src,
        zipfile.ZipFile(dup, "w", zipfile.ZIP_DEFLATED) as dst,
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")  # zipfile warns of the duplicate name it writes
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        dst.writestr("obs0.npy", src.read("obs0.npy"))
    lzma = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(npz(good))) as src, zipfile.ZipFile(lzma, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            kind = zipfile.ZIP_LZMA if info.filename == "act1.npy" else zipfile.ZIP_DEFLATED
            dst.writestr(info.filename, src.read(info), compress_type=kind)
    bad = {
        "obs0: unreadable member": flip_near_end(npz(good), "obs0.npy"),
        "reward1: 1 values are NaN or infinite": npz(nan),
        "obs0: 1 values are NaN or infinite": npz(inf),
        "the archive holds 7 members, not 6": dup.getvalue(),
        f"the archive is {len(npz(good)) + 1000} bytes, but its zip directory accounts for at most": npz(good)
        + bytes(1000),
        "act1.npy: compression method 14 (stored or deflated only)": lzma.getvalue(),
    }
    for why, body in bad.items():
        r = put(body)
        assert r.status_code == 422 and why in r.json()["detail"], (why, r.text)
    assert rows(app, PairSegments) == 0

    # the same ids with other arrays, no pair yet: the latest upload (the run's current worker) is kept
    assert put(npz(arrays(2, length=long))).status_code == 201
    assert put(npz(good)).status_code == 201
    assert put(npz(good)).status_code == 204  # the same archive again changes nothing
    # a pair naming other segments than those uploaded at its place is refused
    sha0, b0 = fake_mp4(1)
    sha1, b1 = fake_mp4(2)
    for sha, b in ((sha0, b0), (sha1, b1)):
        assert client.put(f"{base}/clips/{sha}", content=b, headers=h).status_code == 204
    pair = {"position": 0, "clip0": sha0, "clip1": sha1}
    r = client.post(f"{base}/sessions/0/pairs", json={**pair, "segment0": "e9:t0", "segment1": "e2:t3"}, headers=h)
    assert r.status_code == 409 and "are e1:t0, e2:t3, not e9:t0, e2:t3" in r.json()["detail"], r.text
    assert rows(app, QueryPair) == 0
    assert client.post(f"{base}/sessions/0/pairs", json={**pair, **ids}, headers=h).status_code == 204
    assert put(npz(arrays(3, length=long))).status_code == 204  # once the pair exists its arrays stay
    label_all(client, ["right"])
    out = tmp_path / "rel"
    assert cli_env(["release", "--study", "demo", "--out", str(out)]) == 0
    (row,) = pd.read_parquet(out / "pairs.parquet").itertuples()
    assert row.segment_length == long and np.array_equal(np.stack(row.segment0_obs), good["obs0"])
    assert np.array_equal(np.asarray(row.privileged_reward1), good["reward1"].astype(np.float64))
    assert np.isnan(row.margin)  # the session reported no margin


def test_release_survives_stored_segments_it_cannot_read(client, app, cli_env, tmp_path):
    """Rows stored before the upload's full check (or damaged since): a pair whose archive cannot be read back is
    released without arrays and counted, as is one whose stored ids are not the pair's; the release goes on."""
    long = 50
    assert client.post("/api/admin/studies", json=study_body(segment_length=long), headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 2}, headers=h).status_code == 201
    for pos in range(2):
        a = arrays(pos + 1, length=long)
        pids = {"segment0": f"e{pos}:t0", "segment1": f"e{pos}:t5"}
        assert client.put(seg_url(base, 0, pos), params=pids, content=npz(a), headers=h).status_code == 201
        shas = []
        for k in range(2):
            sha, b = fake_mp4(10 * pos + k)
            assert client.put(f"{base}/clips/{sha}", content=b, headers=h).status_code == 204
            shas.append(sha)
        pair = {"position": pos, **pids, "clip0": shas[0], "clip1": shas[1]}
        assert client.post(f"{base}/sessions/0/pairs", json=pair, headers=h).status_code == 204
    label_all(client, ["left", "right"])
    with app.state.sessionmaker() as s:
        first, second = s.scalars(select(PairSegments).order_by(PairSegments.position)).all()
        first.data = flip_near_end(bytes(first.data), "obs0.npy")  # a CRC error past the first 4 KB
        second.segment0 = "e-other:t0"
        s.commit()
    out = tmp_path / "rel"
    assert cli_env(["release", "--study", "demo", "--out", str(out)]) == 0
    pairs = pd.read_parquet(out / "pairs.parquet")
    assert list(pairs.has_segments) == [False, False] and pairs.segment0_obs.isna().all()
    counts = json.loads((out / "release.json").read_text())["counts"]
    assert (counts["pairs_with_segments"], counts["segments_not_uploaded"]) == (0, 0)
    assert (counts["unreadable_segments"], counts["segments_mismatched"]) == (1, 1)
    card = (out / "README.md").read_text()
    assert "0 not uploaded, 1 with other segment ids at their place, 1 unreadable" in card


def test_release_reads_one_snapshot(client, app, settings, tmp_path):
    """A participant who enters while the release is being written (after its pairs, before its participants table)
    is in none of its files: the release reads one snapshot (PostgreSQL: REPEATABLE READ, read-only; SQLite: one
    read transaction under WAL), and the server's writes go on meanwhile."""
    from server.releases.service import release

    make_study(client)
    entered = []

    def progress(msg: str) -> None:
        if msg == "pairs: 5/5" and not entered:
            enter(client, "PID-Late-55zz")  # the server's own connection, committed
            entered.append(True)

    with app.state.sessionmaker() as s:
        study = s.scalar(select(Study))
        release(session=s, study=study, out=tmp_path / "rel", clip_dir=settings.clip_dir, progress=progress)
    assert entered and rows(app, Participant) == 3  # the late participant was stored
    people = pd.read_parquet(tmp_path / "rel" / "participants.parquet")
    meta = json.loads((tmp_path / "rel" / "release.json").read_text())
    assert len(people) == 2 and meta["counts"]["participants"] == 2


def test_session_render_settings_are_typed(client, app):
    """The render settings a release publishes are the typed fields a worker reports (its RenderSettings and the
    encoder's), nothing free-form: an unknown field or a wrong type is a 422 and opens no session."""
    from trainer.render.settings import RenderSettings

    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    for render in ({**RENDER, "note": "PID-Alpha-93xk"}, {**RENDER, "fps": "fast"}, {"camera": "corner4"}):
        r = client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 1, "render": render}, headers=h)
        assert r.status_code == 422, (render, r.text)
    assert rows(app, FeedbackSession) == 0
    import dataclasses

    worker = {**dataclasses.asdict(RenderSettings()), "hold_last_s": 0.2, "codec": "h264", "env_id": "metaworld/x"}
    r = client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 1, "render": worker}, headers=h)
    assert r.status_code == 201, r.text
    with app.state.sessionmaker() as s:
        stored = s.scalar(select(FeedbackSession.render))
    assert stored == {k: v for k, v in worker.items() if v is not None}


def test_a_concurrent_first_upload_is_a_409_and_writes_nothing(client, app, monkeypatch):
    """Two uploads to one new place at once: the loser's insert fails on the unique place, and after its rollback
    neither the run's lock nor the token check holds, so it writes nothing and answers 409 (the worker retries,
    entering the checks again); the retry is stored."""
    from sqlalchemy.exc import IntegrityError
    from sqlalchemy.orm import Session as OrmSession

    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 1}, headers=h).status_code == 201
    commit = OrmSession.commit
    raced = []

    def racing_commit(self):
        if not raced and any(isinstance(o, PairSegments) for o in self.new):
            raced.append(True)
            raise IntegrityError("INSERT INTO pair_segments", {}, Exception("UNIQUE constraint failed"))
        return commit(self)

    monkeypatch.setattr(OrmSession, "commit", racing_commit)
    ids = {"segment0": "e1:t0", "segment1": "e2:t3"}
    r = client.put(seg_url(base, 0, 0), params=ids, content=npz(arrays(1)), headers=h)
    assert raced and r.status_code == 409 and "uploaded concurrently; upload them again" in r.json()["detail"], r.text
    assert rows(app, PairSegments) == 0
    assert client.put(seg_url(base, 0, 0), params=ids, content=npz(arrays(1)), headers=h).status_code == 201


def test_a_worker_goes_on_against_a_server_without_the_segment_upload(client, caplog):
    """Version skew: a new worker, an older server (no segment route: FastAPI's plain 404) -> a warning, the pair
    goes up without arrays; any other 404 (a session the server does not have) is still an error."""
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from trainer.study.client import ApiError, RunClient, TrainerClient

    def run_client(http) -> RunClient:
        parent = TrainerClient("http://testserver", "w", retry_s=0.0)
        parent.http.close()
        parent.http = http
        return RunClient(parent, 1, "tok")

    with TestClient(FastAPI()) as old:
        rc = run_client(old)
        with caplog.at_level("WARNING", logger="trainer.study.client"):
            assert rc.put_segments(0, 0, "a", "b", npz(arrays(1))) is False
            assert rc.put_segments(0, 1, "a", "b", npz(arrays(1))) is False
        assert [r.getMessage() for r in caplog.records].count(
            "the server takes no segment uploads (an older server): pairs go up without their arrays"
        ) == 1
    assert client.post("/api/admin/studies", json=study_body(), headers=ADMIN).status_code == 201
    enter(client, PIDS[0])
    base, h = claim(client)
    rc = run_client(client)
    rc.run_id, rc._base, rc._auth = int(base.rsplit("/", 1)[1]), base, h
    with pytest.raises(ApiError, match="has no session 5"):
        rc.put_segments(5, 0, "a", "b", npz(arrays(1)))
