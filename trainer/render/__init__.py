"""Clips of stored segments, rendered after the fact, off-screen, as H.264 mp4.

Only the segments a query shows are rendered, never every rollout frame: the trainer stores each step's
``env.physics_state()`` (and the episode's ``env.episode_context()``), and a query's two segments are drawn later from
those. ``settings.py`` says how clips look, ``renderer.py`` draws frames, ``encode.py`` writes the mp4 and its hash,
``pool.py`` renders a session's pairs on all cores.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
