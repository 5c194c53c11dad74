"""Reading and writing the ``.npz`` files of the spec: checked reads, atomic writes.

Every ``.npz`` of the spec (tracks, results, truth) is read through :func:`read_npz`, which
turns every way a file can be unreadable into a :class:`FormatError` naming the file, and
checked array by array with :func:`require`. Every output is written by
:func:`write_npz_atomic`: into a temporary file in the target's folder, flushed to disk,
then renamed over the target, so that an interrupted or failed write (a signal, a full
disk) leaves the previous file intact and no partial file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

__all__ = ["FormatError", "KIND_KEYS", "npz_kind", "read_npz", "require", "check_times", "output_mode", "strict_json", "write_npz_atomic", "write_text_atomic",
           "write_bytes_atomic"]


class FormatError(ValueError):
    """A file that does not follow the recording/tracks/results format."""


def read_npz(path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file (no pickles); a :class:`FormatError` when it cannot be read."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FormatError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(6)
    if head.startswith(b"\x93NUMPY"):
        raise FormatError(f"{path}: a single .npy array, not an .npz archive of named arrays")
    if not head.startswith(b"PK"):
        raise FormatError(f"{path}: not an .npz file (an .npz is a zip archive of arrays; this file does not start "
                          f"like one: {head!r})")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a .npy file holds one unnamed array
            raise FormatError(f"{path}: a single .npy array, not an .npz archive of named arrays")
        with z:
            return {k: z[k] for k in z.files}
    except FormatError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, KeyError, RuntimeError,
            MemoryError) as e:
        raise FormatError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from e


#: The array that makes an .npz a results file, and a tracks file (the spec's required ones).
KIND_KEYS = {"results": "prior_mm", "tracks": "position_mm"}


def npz_kind(path) -> str:
    """``'results'`` or ``'tracks'``: what an ``.npz`` of the spec is, by its required arrays; a
    :class:`FormatError` naming what it lacks when it is neither (a results file without
    ``prior_mm`` is named as one, not read as broken tracks)."""
    keys = set(read_npz(path))
    for kind, key in KIND_KEYS.items():
        if key in keys:
            return kind
    looks = "results" if keys & {"ahead_mm", "posterior_mm", "measured_mm", "horizons_s"} else None
    if looks:
        raise FormatError(f"{path}: looks like a results file but lacks its required array 'prior_mm'")
    raise FormatError(f"{path}: neither a tracks file (no 'position_mm') nor a results file (no 'prior_mm'); it has "
                      f"{sorted(keys)}")


def require(path, data: dict, key: str, ndim: int, kinds: str = "fiu") -> np.ndarray:
    """Array ``key`` of ``data``: present, with ``ndim`` dimensions and a dtype kind in ``kinds``."""
    if key not in data:
        raise FormatError(f"{path}: required array '{key}' missing")
    a = data[key]
    if a.ndim != ndim:
        raise FormatError(f"{path}: '{key}' has shape {a.shape}, expected {ndim} dimensions")
    if a.dtype.kind not in kinds:
        raise FormatError(f"{path}: '{key}' has dtype {a.dtype}, expected a numeric array")
    return a


def check_times(path, t: np.ndarray) -> np.ndarray:
    """Frame times as float64: non-empty, finite and strictly increasing."""
    t = np.asarray(t).astype(np.float64)
    if t.ndim != 1 or t.size == 0:
        raise FormatError(f"{path}: 't' is empty or not 1-D (shape {t.shape})")
    if not np.all(np.isfinite(t)):
        raise FormatError(f"{path}: 't' has non-finite values")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise FormatError(f"{path}: 't' is not strictly increasing (t[{k}]={t[k]}, t[{k + 1}]={t[k + 1]})")
    return t


def _atomic(path, write) -> Path:
    """Run ``write(file object)`` into a temporary file beside ``path``, fsync, rename over ``path``."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise OSError(f"{path}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=folder)
    try:
        os.fchmod(fd, output_mode(path))
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and not str(path) in str(e):
            raise OSError(e.errno, f"{path}: could not be written ({e.strerror or e}); the previous file, if any, "
                                   f"is unchanged") from e
        raise
    return path


#: Float arrays from this size on are stored, not deflated, by :func:`write_npz_atomic`: a filter's
#: float64 results deflate by 10-20 % at about 40 ms a megabyte (a 160 s run's results: 101 MB
#: instead of 119 MB, in 4.5 s, four times the run itself).
STORE_FLOATS_FROM_BYTES = 1 << 20


def _savez_mixed(f, arrays: dict[str, np.ndarray], compress: bool) -> None:
    """``np.savez_compressed`` with each member's compression chosen: deflated (when ``compress``)
    unless a float or complex array of :data:`STORE_FLOATS_FROM_BYTES` or more, which is stored.
    The file is a standard ``.npz`` (``np.load`` reads either kind of member)."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, val in arrays.items():
            val = np.asanyarray(val)
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            deflate = compress and not (val.dtype.kind in "fc" and val.nbytes >= STORE_FLOATS_FROM_BYTES)
            info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
            with zf.open(info, "w", force_zip64=True) as member:   # numpy forces zip64 too (gh-10776)
                np.lib.format.write_array(member, val, allow_pickle=False)


def write_npz_atomic(path, arrays: dict[str, np.ndarray], *, compress: bool = True) -> Path:
    """Write ``arrays`` to exactly ``path`` (no ``.npz`` appended), atomically; returns the path.
    ``compress``: deflate the members that are worth it (:func:`_savez_mixed`)."""
    return _atomic(path, lambda f: _savez_mixed(f, arrays, compress))


def write_text_atomic(path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return _atomic(path, lambda f: f.write(text.encode("utf-8")))


def strict_json(obj, **kwargs) -> str:
    """``json.dumps`` of ``obj`` as strict JSON: a NaN or an infinity (which Python writes as bare
    ``NaN`` / ``Infinity``, refused by strict parsers) is ``null``; numpy scalars and arrays as numbers
    and lists. The one JSON writer of every output."""
    def clean(v):
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, (np.integer, np.bool_)):
            return v.item()
        if isinstance(v, (float, np.floating)):
            return float(v) if np.isfinite(v) else None
        return v
    return json.dumps(clean(obj), allow_nan=False, **kwargs)


def output_mode(path) -> int:
    """The permissions an atomic write gives ``path``: the replaced file's, or what a plain open()
    would give (``mkstemp``'s temporary file is owner-only): the one rule of every output file."""
    path = Path(path)
    if path.exists():
        return path.stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return _atomic(path, lambda f: f.write(data))
