"""The segment archive's ``.npy`` headers (server/queries/segments.py): the headers numpy writes for float32 arrays
are read by a pattern instead of numpy's parser, and read the same; every other header still goes to numpy's
parser, with the same answers and refusals as before."""

from __future__ import annotations

import io

import numpy as np
import pytest
from numpy.lib import format as npy_format

from server.queries import segments


def header_of(array: np.ndarray) -> bytes:
    """The bytes numpy writes before an array's data (its magic, length and header)."""
    buf = io.BytesIO()
    npy_format.write_array_header_1_0(buf, npy_format.header_data_from_array_1_0(array))
    return buf.getvalue()


def numpys_reading(head: bytes) -> tuple:
    buf = io.BytesIO(head)
    npy_format.read_magic(buf)
    return npy_format.read_array_header_1_0(buf)


SHAPES = [(50,), (1,), (50, 39), (1, 1), (500, 4096), (123456789, 7)]


@pytest.mark.parametrize("shape", SHAPES)
def test_numpys_float32_headers_are_read_without_its_parser_and_read_the_same(shape, monkeypatch):
    head = header_of(np.lib.stride_tricks.as_strided(np.zeros(1, np.float32), shape, [0] * len(shape)))
    expected = numpys_reading(head)

    def refuse(*_a, **_k):
        raise AssertionError("numpy's parser was used")

    monkeypatch.setattr(npy_format, "read_array_header_1_0", refuse)
    shape_read, dtype, length = segments._header(io.BytesIO(head + b"data"), "obs0.npy")
    assert (shape_read, dtype, length) == (expected[0], expected[2], len(head))
    assert len(head) % 64 == 0  # numpy pads the header to 64 bytes: the pattern takes its padding


@pytest.mark.parametrize(
    ("array", "answer"),
    [
        (np.zeros((3, 2), np.float64), ((3, 2), np.dtype("<f8"))),  # read, and refused by its dtype later
        (np.zeros((3, 2, 2), np.float32), ((3, 2, 2), np.dtype("<f4"))),  # read, refused by its dimensions later
        (np.zeros(3, ">f4"), ((3,), np.dtype(">f4"))),
    ],
)
def test_other_headers_go_to_numpys_parser(array, answer):
    head = header_of(array)
    assert segments._FLOAT32_HEADER.fullmatch(head, 10) is None
    shape, dtype, length = segments._header(io.BytesIO(head), "obs0.npy")
    assert (shape, dtype, length) == (*answer, len(head))


def test_a_version_2_header_and_a_fortran_ordered_array():
    array = np.zeros((4, 3), np.float32)
    buf = io.BytesIO()
    npy_format.write_array_header_2_0(buf, npy_format.header_data_from_array_1_0(array))
    shape, dtype, length = segments._header(io.BytesIO(buf.getvalue()), "obs0.npy")
    assert (shape, dtype, length) == ((4, 3), np.dtype("<f4"), len(buf.getvalue()))
    with pytest.raises(segments.BadSegments, match=r"obs0\.npy: Fortran-ordered arrays are not accepted"):
        segments._header(io.BytesIO(header_of(np.asfortranarray(array))), "obs0.npy")
    # the pattern's shape is only what numpy writes: spaces elsewhere go to numpy's parser, which reads them
    odd = header_of(array).replace(b"'shape': (4, 3)", b"'shape': (4,3) ")
    assert segments._FLOAT32_HEADER.fullmatch(odd, 10) is None
    assert segments._header(io.BytesIO(odd), "obs0.npy")[:2] == ((4, 3), np.dtype("<f4"))
