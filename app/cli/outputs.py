"""The one output policy of every command (:func:`check_output`), and the inputs' first check
(:func:`check_inputs_exist`)."""

from __future__ import annotations

import os
import tempfile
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
