"""A pair's segment arrays as a worker uploads them: one ``np.savez_compressed`` archive of :data:`ARRAYS`, checked
by its headers alone (the zip directory and each ``.npy`` header: names, dtypes, shapes, sizes) and stored as it
came; :func:`decode` reads it back at release time.

The archive holds, for segment ``i`` in 0 and 1 (segment 0 is the pair's first, as the trainer asked it):
``obs{i}`` float32 [T, obs_dim], ``act{i}`` float32 [T, act_dim] and ``reward{i}`` float32 [T] (the per-step true
rewards: privileged, read only by the admin side and the release). T is the run's segment length. Checking costs
no decompression of the data: each member's header is in its first few hundred bytes, and the sizes the zip
directory declares must be those the headers imply (a member that would inflate past them is refused, so a zip
bomb is refused before anything is inflated). Only then is the member read in full (its CRC checked), and every
value must be finite: an archive the release could not read back is refused at upload. Each member is read once.

The archive must be exactly six members (no duplicate names), each stored or deflated (no LZMA or bzip2), with no
bytes beyond what its zip directory accounts for.

All of this runs before the upload's write transaction (:func:`server.queries.uploads.store_segments`): no lock is
held while an archive is read."""

from __future__ import annotations

import io
import math
import re
import zipfile
import zlib
from dataclasses import dataclass
from typing import IO

import numpy as np
from numpy.lib import format as npy_format

ARRAYS = ("obs0", "act0", "reward0", "obs1", "act1", "reward1")
MAX_DIM = 4096
"""Largest observation or action dimension accepted."""
MAX_HEADER = 4096
"""Largest ``.npy`` header accepted (numpy writes 118 bytes for these arrays)."""
ZIP_MAGIC = b"PK\x03\x04"
NPY_MAGIC = b"\x93NUMPY"


class BadSegments(ValueError):
    """The archive is not the segments of this pair: the message says what is wrong."""


@dataclass(frozen=True)
class SegmentShapes:
    length: int
    obs_dim: int
    act_dim: int


_FLOAT32_HEADER = re.compile(
    rb"\{'descr': '<f4', 'fortran_order': False, 'shape': \((\d{1,9}),(?: (\d{1,9}))?\), \} *\n"
)
"""The header numpy writes for a C-ordered float32 array of one or two dimensions (what a worker sends): read
without numpy's parser, which evaluates the header as a Python literal (about 40 us each). Any other header is
read by numpy's parser."""


def _header(f: IO[bytes], filename: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """A member's shape, dtype and header length, from its first bytes only (the magic, the header's length, the
    header: a zip member is inflated only as far as it is read), read from the member's open file ``f``."""
    head = f.read(10)
    if len(head) < 10 or not head.startswith(NPY_MAGIC):
        raise BadSegments(f"{filename}: not a .npy array")
    if head[6] == 1:
        size = int.from_bytes(head[8:10], "little")
    elif head[6] in (2, 3):
        head += f.read(2)
        size = int.from_bytes(head[8:12], "little")
    else:
        raise BadSegments(f"{filename}: .npy version {head[6]} is not supported")
    if size > MAX_HEADER:
        raise BadSegments(f"{filename}: a .npy header of {size} bytes")
    start = len(head)
    head += f.read(size)
    simple = _FLOAT32_HEADER.fullmatch(head, start)
    if simple is not None:
        shape = tuple(int(n) for n in simple.groups() if n is not None)
        return shape, np.dtype("<f4"), len(head)
    buf = io.BytesIO(head)
    try:
        version = npy_format.read_magic(buf)
        read = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
        shape, fortran, dtype = read(buf)
    except (ValueError, EOFError, SyntaxError) as e:
        raise BadSegments(f"{filename}: not a .npy array ({e})") from None
    if fortran:
        raise BadSegments(f"{filename}: Fortran-ordered arrays are not accepted")
    return tuple(int(n) for n in shape), dtype, len(head)


def check(body: bytes, *, length: int) -> SegmentShapes:
    """The shapes of a valid archive of a pair's segments of ``length`` steps; :class:`BadSegments` otherwise."""
    if not body.startswith(ZIP_MAGIC):
        raise BadSegments("the segments are not an .npz archive (np.savez_compressed)")
    try:
        zf = zipfile.ZipFile(io.BytesIO(body))
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise BadSegments(f"the segments are not a readable .npz archive ({e})") from None
    with zf:
        infos = zf.infolist()
        members = {i.filename: i for i in infos}
        want = {f"{n}.npy" for n in ARRAYS}
        if len(infos) != len(ARRAYS) and set(members) == want:
            raise BadSegments(f"the archive holds {len(infos)} members, not {len(ARRAYS)} (a name is repeated)")
        if set(members) != want:
            missing, extra = sorted(want - set(members)), sorted(set(members) - want)
            raise BadSegments(
                "the archive must hold exactly " + ", ".join(ARRAYS) + f" (missing {missing or 'none'}, "
                f"unexpected {extra or 'none'})"
            )
        if len(infos) != len(ARRAYS):
            raise BadSegments(f"the archive holds {len(infos)} members, not {len(ARRAYS)}")
        for info in infos:
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise BadSegments(f"{info.filename}: compression method {info.compress_type} (stored or deflated only)")
        implied = _implied_size(body, infos, zf.comment)
        if len(body) > implied:
            raise BadSegments(
                f"the archive is {len(body)} bytes, but its zip directory accounts for at most {implied} (trailing "
                "or hidden data)"
            )
        shapes = {name: _check_member(zf, members[f"{name}.npy"], name, length) for name in ARRAYS}
    for kind in ("obs", "act"):
        if shapes[f"{kind}0"] != shapes[f"{kind}1"]:
            raise BadSegments(
                f"{kind}0 and {kind}1 differ in shape: {list(shapes[kind + '0'])}, {list(shapes[kind + '1'])}"
            )
    return SegmentShapes(length=length, obs_dim=shapes["obs0"][1], act_dim=shapes["act0"][1])


def _check_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, length: int) -> tuple[int, ...]:
    """The shape of member ``name``, in one pass over it: its header (inflated only that far), its dtype, shape and
    the size the zip directory declares for it checked against the header, and only then the rest of it read (no
    more than the declared size: zipfile stops there; its CRC checked at the end) and every value checked finite."""
    try:
        with zf.open(info) as f:
            shape, dtype, header_len = _header(f, info.filename)
            if dtype != np.dtype("<f4"):
                raise BadSegments(f"{name}: dtype {dtype} (float32 expected)")
            ndim = 1 if name.startswith("reward") else 2
            if len(shape) != ndim:
                raise BadSegments(f"{name}: shape {list(shape)} has {len(shape)} dimensions, not {ndim}")
            if shape[0] != length:
                raise BadSegments(f"{name}: {shape[0]} steps, but the run's segments have {length}")
            if ndim == 2 and not 1 <= shape[1] <= MAX_DIM:
                raise BadSegments(f"{name}: dimension {shape[1]} outside 1..{MAX_DIM}")
            if info.file_size != header_len + 4 * math.prod(shape):
                raise BadSegments(f"{name}: the archive declares {info.file_size} bytes, the header implies others")
            data = f.read()
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, RuntimeError, NotImplementedError) as e:
        raise BadSegments(f"{name}: unreadable member ({e})") from None
    values = np.frombuffer(data, dtype="<f4")
    if values.size * 4 != len(data) or values.size != math.prod(shape):
        raise BadSegments(f"{name}: unreadable member ({len(data)} bytes of data, the header implies others)")
    if not np.isfinite(values).all():
        raise BadSegments(f"{name}: {int((~np.isfinite(values)).sum())} values are NaN or infinite")
    return shape


def _implied_size(body: bytes, infos: list[zipfile.ZipInfo], comment: bytes) -> int:
    """The most bytes an archive of these members can take: each local header (its name and extra field as the
    body has them), data and data descriptor, the central directory, the (zip64) end records and the comment."""
    total = 22 + 56 + 20 + len(comment)
    for info in infos:
        off = info.header_offset
        local = body[off + 26 : off + 30]
        if off < 0 or len(local) < 4:
            raise BadSegments(f"{info.filename}: its local header is outside the archive")
        name_len, extra_len = int.from_bytes(local[:2], "little"), int.from_bytes(local[2:], "little")
        total += 30 + name_len + extra_len + info.compress_size + (24 if info.flag_bits & 0x08 else 0)
        total += 46 + len(info.orig_filename.encode()) + len(info.extra) + len(info.comment)
    return total


def _load_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> np.ndarray:
    try:
        raw = zf.read(info)  # CRC-32 checked at its end
        array = npy_format.read_array(io.BytesIO(raw), allow_pickle=False)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, RuntimeError, NotImplementedError) as e:
        raise BadSegments(f"{name}: unreadable member ({e})") from None
    if not np.isfinite(array).all():
        raise BadSegments(f"{name}: {int((~np.isfinite(array)).sum())} values are NaN or infinite")
    return array


def decode(body: bytes) -> dict[str, np.ndarray]:
    """The arrays of a stored archive (release time); :class:`BadSegments` if it cannot be read back (a row
    stored before the upload's full check, or damaged since)."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(body))
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise BadSegments(f"not a readable .npz archive ({e})") from None
    with zf:
        try:
            return {k: _load_member(zf, zf.getinfo(f"{k}.npy"), k) for k in ARRAYS}
        except KeyError as e:
            raise BadSegments(f"member {e} is missing") from None
