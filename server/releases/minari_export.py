"""The released segments as Minari datasets (HDF5, written by Minari's own storage so that ``minari.load_dataset``
reads them): one dataset per env id of the Minari-style form ``namespace/name`` (all of prefstudy's:
``metaworld/<task>``, ``dmc/<task>``), under ``minari/prefstudy/<study>-<env name>-v<definition version>/data``.

Each released segment is one episode (each (run, segment id) once, however many pairs showed it). A segment holds
T observations and T actions, but a Minari episode has one observation more than actions, so an episode is the
segment's T observations with its first T - 1 actions and rewards (the per-step true rewards: privileged, as in
``pairs.parquet``); its last step is a truncation, never a termination (a segment is cut out of an episode).
``episodes.parquet`` beside ``data/`` maps each episode id to its run, segment id, arm and participant hash.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from server.studies.models import Study

MINARI_ENV_ID = re.compile(r"^[a-z0-9-]+/[a-z0-9-]+$")
NAMESPACE = "prefstudy"


def dataset_id(study: Study, env: str) -> str:
    return f"{NAMESPACE}/{study.slug}-{env.split('/', 1)[1]}-v{study.definition_version}"


def write(*, root: Path, study: Study, segments: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Write one Minari dataset per env of ``segments``; returns their ids, env ids and sizes."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    by_env: dict[str, list[dict[str, Any]]] = {}
    for seg in segments:
        if MINARI_ENV_ID.match(seg["env"]) and seg["obs"].shape[0] >= 2:
            by_env.setdefault(seg["env"], []).append(seg)
    made = []
    for env, segs in sorted(by_env.items()):
        ds_id = dataset_id(study, env)
        path = root / ds_id / "data"
        path.mkdir(parents=True)
        obs_dim, act_dim = segs[0]["obs"].shape[1], segs[0]["act"].shape[1]
        acts = np.concatenate([s["act"] for s in segs])
        bound = 1.0 if float(np.abs(acts).max(initial=0.0)) <= 1.0 else np.inf
        storage = MinariStorage.new(
            path,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            action_space=gym.spaces.Box(-bound, bound, (act_dim,), np.float32),
            data_format="hdf5",
            jpeg_encoding=False,
        )
        storage.update_metadata(
            {
                "dataset_id": ds_id,
                "minari_version": minari.__version__,
                "author": {f"prefstudy study {study.slug}"},
                "algorithm_name": "people's preference study (prefstudy)",
                "description": f"Segments that participants compared in study {study.slug!r} on {env}: each episode "
                "is one segment (T observations, T - 1 actions and true rewards). See the release's README.md.",
            }
        )
        buffers = []
        for s in segs:
            t = s["obs"].shape[0]
            buffers.append(
                EpisodeBuffer(
                    observations=np.asarray(s["obs"], np.float32),
                    actions=np.asarray(s["act"][: t - 1], np.float32),
                    rewards=[float(r) for r in s["reward"][: t - 1]],
                    terminations=[False] * (t - 1),
                    truncations=[False] * (t - 2) + [True],
                )
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            storage.update_episodes(buffers)
        pq.write_table(
            pa.table(
                {
                    "episode_id": pa.array(range(len(segs)), pa.int64()),
                    "run_id": pa.array([s["run_id"] for s in segs], pa.int64()),
                    "segment_id": pa.array([s["segment_id"] for s in segs], pa.string()),
                    "arm": pa.array([s["arm"] for s in segs], pa.string()),
                    "participant": pa.array([s["participant"] for s in segs], pa.string()),
                }
            ),
            root / ds_id / "episodes.parquet",
        )
        made.append({"dataset_id": ds_id, "env": env, "episodes": len(segs), "path": f"minari/{ds_id}"})
    return made
