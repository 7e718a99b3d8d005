"""H.264 encoding of frames (libx264 through imageio-ffmpeg) and the content hash a clip is stored under."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import imageio_ffmpeg
import numpy as np

from trainer.render.settings import HOLD_LAST_S, hold_frames


def encode_mp4(
    frames: np.ndarray, path: str | Path, fps: int = 25, hold_last_s: float = HOLD_LAST_S, *, crf: int = 23
) -> Path:
    """Write ``frames`` [n, h, w, 3] uint8 as an H.264 (libx264, yuv420p, ``+faststart``) mp4; returns the path.

    The last frame is held for ``hold_last_s`` seconds (``hold_frames(fps)`` extra frames), so a clip of an
    ``n``-step segment has ``clip_frame_count(n, fps)`` frames. Written to a temporary name and renamed, so a
    partial file never appears under ``path``.
    """
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"frames must be an array [n, height, width, 3]; got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8; got {arr.dtype}")
    n, h, w, _ = arr.shape
    if n < 1:
        raise ValueError("a clip needs at least one frame; got 0")
    if h % 2 or w % 2:
        raise ValueError(f"H.264 with yuv420p needs even frame sizes; got {w}x{h}")
    if not isinstance(fps, int) or not 1 <= fps <= 120:
        raise ValueError(f"fps must be an integer between 1 and 120; got {fps!r}")
    if hold_last_s < 0:
        raise ValueError(f"hold_last_s must be >= 0; got {hold_last_s}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.part")
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (w, h),
        fps=fps,
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out="yuv420p",
        quality=None,
        macro_block_size=2,
        output_params=["-crf", str(crf), "-preset", "fast", "-movflags", "+faststart", "-f", "mp4"],
    )
    writer.send(None)  # start ffmpeg
    try:
        for frame in arr:
            writer.send(np.ascontiguousarray(frame))
        last = np.ascontiguousarray(arr[-1])
        for _ in range(hold_frames(fps, hold_last_s)):
            writer.send(last)
    except BaseException:
        writer.close()
        tmp.unlink(missing_ok=True)
        raise
    writer.close()
    os.replace(tmp, out)
    return out


def clip_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a clip's bytes (the server stores each clip once, by this hash)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
