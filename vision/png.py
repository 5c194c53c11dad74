"""Fast path of reading a frame: an 8-bit grayscale, non-interlaced PNG (what the recording
format prefers and what most recordings hold) decoded here, the rest by OpenCV.

On this project's 2-core machine decoding is the largest cost of ``membrane run REC`` after the
tracking: OpenCV's libpng (and libspng through pyspng or imagecodecs, and Pillow) take 1.2-1.7 ms
for a 320 x 320 frame, of which inflating the data with zlib takes 0.6 ms. This module reads the
chunks (each one's CRC checked), inflates the image data with the standard library's zlib and
undoes the five PNG row filters in one compiled pass (numba, without the GIL): the same pixels
as OpenCV's decoder (tested on every filter type), in 0.55-0.65 ms. Both zlib and the compiled
pass release the GIL, so frames decode on the reading threads beside the tracking. (ISA-L's
inflate, ``isal``, is twice as fast alone but holds the GIL: in two threads it gained little.)

:func:`read_gray8` returns None for any file it does not decode itself (another colour type
or bit depth, interlaced, transparency, an unknown critical chunk, a bad CRC, truncated or
excess data): the caller then reads it with ``cv2.imread``, which decodes it or reports it
unreadable.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["decode_gray8", "read_gray8"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Larger images are left to OpenCV (whose own limit, ``OPENCV_IO_MAX_IMAGE_PIXELS``, is 2^30).
MAX_PIXELS = 1 << 30


def read_gray8(path) -> np.ndarray | None:
    """The image of the PNG file ``path`` (H, W) uint8, when it is 8-bit grayscale and not
    interlaced; None otherwise (decode it another way)."""
    with open(path, "rb") as f:
        return decode_gray8(f.read())


def decode_gray8(data: bytes) -> np.ndarray | None:
    """:func:`read_gray8` of a PNG file's bytes."""
    if data[:8] != _SIGNATURE:
        return None
    view = memoryview(data)                               # the chunks' bodies without copies
    pos, end = 8, len(data)
    idat = []
    size = None
    while True:
        if pos + 12 > end:
            return None                                   # truncated: no IEND
        n, kind = struct.unpack_from(">I4s", data, pos)
        if pos + 12 + n > end:
            return None
        body = view[pos + 8 : pos + 8 + n]
        (crc,) = struct.unpack_from(">I", data, pos + 8 + n)
        if zlib.crc32(body, zlib.crc32(kind)) != crc:
            return None
        pos += 12 + n
        if size is None:
            if kind != b"IHDR" or n != 13:
                return None
            w, h, depth, colour, method, filt, interlace = struct.unpack(">IIBBBBB", body)
            if (depth, colour, method, filt, interlace) != (8, 0, 0, 0, 0) or not (w and h):
                return None                               # only 8-bit grayscale, not interlaced
            size = (h, w)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        elif kind == b"tRNS" or kind[0] & 0x20 == 0:      # transparency, or a critical chunk unknown here
            return None
    h, w = size
    if h * w > MAX_PIXELS:
        return None                                       # OpenCV's own limit decides
    want = h * (w + 1)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(b"".join(idat), want + 1)   # never more than the image holds (+1: too much data)
    except zlib.error:
        return None
    if len(raw) != want or not inflater.eof:
        return None
    out = np.empty((h, w), np.uint8)
    if _unfilter(np.frombuffer(raw, np.uint8).reshape(h, w + 1), out) != 0:
        return None                                       # a filter type that PNG does not have
    return out


def _unfilter_py(rows, out):  # pragma: no cover - compiled
    """Undo the PNG row filters of one-byte pixels: ``rows`` (H, W + 1), each row's filter type
    then its bytes, into ``out`` (H, W). Returns 0, or 1 for an unknown filter type."""
    h, w1 = rows.shape
    w = w1 - 1
    for y in range(h):
        ft = rows[y, 0]
        r = rows[y]
        o = out[y]
        if ft == 0:
            for x in range(w):
                o[x] = r[x + 1]
        elif ft == 1:                                     # Sub
            left = 0
            for x in range(w):
                left = (r[x + 1] + left) & 0xFF
                o[x] = left
        elif ft == 2:                                     # Up
            if y == 0:
                for x in range(w):
                    o[x] = r[x + 1]
            else:
                up = out[y - 1]
                for x in range(w):
                    o[x] = (r[x + 1] + up[x]) & 0xFF
        elif ft == 3:                                     # Average
            left = 0
            for x in range(w):
                above = np.int32(out[y - 1, x]) if y else np.int32(0)
                left = (r[x + 1] + ((left + above) >> 1)) & 0xFF
                o[x] = left
        elif ft == 4:                                     # Paeth
            left = np.int32(0)
            for x in range(w):
                b = np.int32(out[y - 1, x]) if y else np.int32(0)
                c = np.int32(out[y - 1, x - 1]) if (y and x) else np.int32(0)
                p = left + b - c
                pa, pb, pc = abs(p - left), abs(p - b), abs(p - c)
                pred = left if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                left = np.int32((r[x + 1] + pred) & 0xFF)
                o[x] = left
        else:
            return 1
    return 0


try:
    from numba import njit

    _unfilter = njit(cache=True, nogil=True)(_unfilter_py)
except ImportError:  # pragma: no cover - exercised only without numba
    _unfilter = _unfilter_py
