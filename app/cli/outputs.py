"""The one output policy of every command: a file or folder output checked before any work
(:func:`check_output`), a folder output written whole (:func:`folder_written_whole`), and the inputs'
first check (:func:`check_inputs_exist`)."""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path


def check_output(path, option: str, *, inputs=(), folder: bool = False, allow=()) -> None:
    """Refuse, before any work, an output that cannot be written or would replace an input
    (the one output policy of every command): its folder must exist and be writable; a file
    output must be a regular file or not exist yet (never a directory, a device, a FIFO or a
    link to one); it must not be one of ``inputs`` (files or recording directories) nor lie
    inside an input directory, except the paths in ``allow`` (a recording's own calibration
    file, which ``calibrate`` writes); a folder output must not contain an input either."""
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"{option} {out}: the folder {parent} does not exist")
    if not folder and out.is_dir():
        raise ValueError(f"{option} {out}: is a directory; give a file name")
    if folder and out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out}: exists and is not a directory")
    if not folder and (out.exists() or out.is_symlink()) and not out.is_file():
        raise ValueError(f"{option} {out}: exists and is not a regular file (a device, a FIFO, or a link to one): "
                         "choose a file name")
    target = out.resolve()
    allowed = {Path(a).resolve() for a in allow}
    for i in inputs:
        if i is None:
            continue
        src = Path(i).resolve()
        if target == src:
            raise ValueError(f"{option} {out} would overwrite the input {i}: choose another output")
        if src.is_dir() and src in target.parents and target not in allowed:
            raise ValueError(f"{option} {out} lies inside the input {i}: choose an output outside it")
        if folder and target in src.parents:
            raise ValueError(f"{option} {out} contains the input {i}: choose another folder")
    probe_dir = target if (folder and target.is_dir()) else parent
    try:
        fd, probe = tempfile.mkstemp(dir=probe_dir, prefix=".membrane-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{option} {out}: the folder {probe_dir} is not writable ({e.strerror})") from None


def check_inputs_exist(*paths) -> None:
    """Refuse at once an input path that does not exist (before a command loads its heavy
    modules: an argument error is answered in the time the command takes to start). ``None``
    entries are skipped; what an existing input holds is each reader's to check."""
    for p in paths:
        if p is not None and not Path(p).exists():
            raise ValueError(f"{p}: no such file or folder")


#: The files that make a folder one command's output (it may then be replaced whole).
REPORT_FILES = ("report.md", "metrics.json", "results.npz")
EXPORT_FILES = ("membrane.viser", "index.html", "viewer.html")
RECORDING_PARTS = ("left", "right", "calibration")
#: Hidden siblings of an output folder while it is being written, and of the old one being replaced.
PARTIAL, REPLACED = ".partial-", ".replaced-"


def check_replaceable(path, option: str, ours) -> None:
    """Refuse (before any work) an output folder that exists, is not empty, and holds none of the
    files ``ours`` of the command that would replace it: it is not ours to replace."""
    out = Path(path)
    if out.is_dir() and any(out.iterdir()) and not any((out / name).exists() for name in ours):
        raise ValueError(f"{option} {out}: exists and holds files that are not this command's output "
                         f"(none of {', '.join(ours)}): choose a new folder, or empty it")


@contextmanager
def _signals_held():
    """SIGINT and SIGTERM held back (delivered when the block ends), in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


@contextmanager
def folder_written_whole(path, option: str, *, ours=()):
    """An output folder written as one unit: the block writes into a new hidden sibling
    (``.NAME.partial-XXXX``), which replaces ``path`` whole when the block ends; an interrupted or
    failed block removes it, and ``path`` stays as it was (the old folder, or nothing). Never a mix.

    An existing ``path`` is replaced only where it is empty or one of this command's outputs (it
    holds one of the files ``ours``, e.g. ``recording.json``); a folder of other files is refused,
    before any work, with a ValueError naming ``option``. Siblings left by a killed process are
    removed first."""
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    check_replaceable(out, option, ours)
    for stale in parent.glob(f".{out.name}{REPLACED}*"):
        if not out.exists():               # killed between the two renames of a swap: the old folder back
            os.rename(stale, out)
        else:
            shutil.rmtree(stale, ignore_errors=True)
    for stale in parent.glob(f".{out.name}{PARTIAL}*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{out.name}{PARTIAL}"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)                       # as a folder made by mkdir (mkdtemp's is 0700)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    with _signals_held():                  # the swap's two renames are not parted by Ctrl-C or SIGTERM
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=parent, prefix=f".{out.name}{REPLACED}"))
            os.rmdir(old)
            os.rename(out, old)
        os.rename(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
