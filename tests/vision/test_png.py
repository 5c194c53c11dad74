"""The fast path of reading 8-bit grayscale PNG frames (vision/png.py) against OpenCV's decoder."""

import struct
import zlib

import cv2
import numpy as np
import pytest

from vision.png import decode_gray8, read_gray8


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def _encode(img: np.ndarray, filters, *, depth=8, colour=0, interlace=0, extra=(), idat_parts=1, raw=None,
            size=None) -> bytes:
    """A PNG of the 8-bit grayscale ``img`` with row ``y`` filtered by ``filters[y % len]``
    (PNG's definitions, written out here: the reference decoder is OpenCV's)."""
    h, w = img.shape
    x = img.astype(np.int64)
    rows = []
    for y in range(h):
        ft = filters[y % len(filters)]
        up = x[y - 1] if y else np.zeros(w, np.int64)
        out = []
        for i in range(w):
            a = x[y, i - 1] if i else 0
            b = up[i]
            c = up[i - 1] if (i and y) else 0
            pred = (0, a, b, (a + b) // 2, _paeth(a, b, c))[ft]
            out.append((x[y, i] - pred) % 256)
        rows.append(bytes([ft]) + bytes(out))
    data = zlib.compress(b"".join(rows) if raw is None else raw, 6)
    parts = np.array_split(np.frombuffer(data, np.uint8), idat_parts)
    ihdr = struct.pack(">IIBBBBB", *(size or (w, h)), depth, colour, 0, 0, interlace)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + b"".join(_chunk(k, b) for k, b in extra)
            + b"".join(_chunk(b"IDAT", p.tobytes()) for p in parts) + _chunk(b"IEND", b""))


def _cv2(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.mark.parametrize("filters", [(0,), (1,), (2,), (3,), (4,), (0, 1, 2, 3, 4), (4, 3, 2, 1, 0)])
def test_every_row_filter_decodes_as_opencv_does(filters):
    rng = np.random.default_rng(len(filters) * 7 + filters[0])
    img = rng.integers(0, 256, (23, 37), dtype=np.uint8)
    img[5:9] = 255                                               # runs that wrap around 256
    img[:, 3] = 0
    data = _encode(img, filters, idat_parts=3)
    want = _cv2(data)
    np.testing.assert_array_equal(want, img)                     # the encoder is right
    got = decode_gray8(data)
    assert got is not None and got.dtype == np.uint8 and got.shape == img.shape
    np.testing.assert_array_equal(got, want)


def test_opencvs_own_pngs_decode_the_same(tmp_path):
    """Files written by OpenCV (libpng's own choice of filters) at several compression levels."""
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (64, 80), dtype=np.uint8), (5, 5), 2)
    for level in (0, 1, 6, 9):
        path = tmp_path / f"f{level}.png"
        cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, level])
        np.testing.assert_array_equal(read_gray8(path), cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


def test_what_the_fast_path_does_not_decode_is_left_to_opencv():
    """None (the caller then uses cv2.imread) for other formats and for anything malformed."""
    img = np.arange(12 * 10, dtype=np.uint8).reshape(12, 10)
    good = _encode(img, (1,))
    assert decode_gray8(good) is not None
    _, bgr = cv2.imencode(".png", np.dstack([img] * 3))
    _, g16 = cv2.imencode(".png", img.astype(np.uint16) * 200)
    bad_crc = bytearray(good)
    bad_crc[40] ^= 0xFF                                          # inside the IDAT data
    cases = {
        "BGR": bgr.tobytes(), "16-bit": g16.tobytes(), "interlaced": _encode(img, (0,), interlace=1),
        "transparency": _encode(img, (0,), extra=[(b"tRNS", b"\x00\x05")]),
        "unknown critical chunk": _encode(img, (0,), extra=[(b"ABCD", b"x")]),
        "bad CRC": bytes(bad_crc), "truncated": good[:-20], "not a PNG": b"GIF89a" + good[6:],
        "filter type 5": _encode(img, (0,), raw=b"".join(bytes([5]) + r.tobytes() for r in img)),
        "too little data": _encode(img, (0,), size=(10, 13)),
        "too much data": _encode(img, (0,), size=(10, 11)),
        "empty": b"",
    }
    for name, data in cases.items():
        assert decode_gray8(data) is None, name
    # an ancillary chunk is skipped, as libpng skips it
    with_text = _encode(img, (2,), extra=[(b"tEXt", b"Comment\x00hello")])
    np.testing.assert_array_equal(decode_gray8(with_text), _cv2(with_text))


def test_a_hostile_file_costs_no_more_memory_than_its_image():
    """Image data that inflates far beyond what the header declares (a zip bomb) is not inflated
    past it, and a header beyond OpenCV's pixel limit is left to OpenCV: both None."""
    import tracemalloc

    img = np.zeros((10, 10), np.uint8)
    bomb = _encode(img, (0,), raw=bytes(50_000_000))            # 50 MB of zeros, about 50 kB deflated
    tracemalloc.start()
    assert decode_gray8(bomb) is None
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 5_000_000
    huge = _chunk(b"IHDR", struct.pack(">IIBBBBB", 1 << 16, 1 << 15, 8, 0, 0, 0, 0))
    assert decode_gray8(b"\x89PNG\r\n\x1a\n" + huge + _chunk(b"IDAT", zlib.compress(b"\x00")) + _chunk(b"IEND", b"")) is None
