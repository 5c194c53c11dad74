"""Fault injection: a writer killed during its save, or given a full disk, leaves the previous
output intact (writes go to a temporary file, fsync, rename)."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from formats import read_npz, write_npz_atomic

_SLOW_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from formats import npz
    real = np.savez
    def slow(f, **arrays):
        class Slow:
            def __init__(self, f): self.f = f
            def write(self, b):
                for i in range(0, len(b), 65536):
                    self.f.write(b[i:i + 65536]); self.f.flush(); time.sleep(0.01)
                return len(b)
            def __getattr__(self, k): return getattr(self.f, k)
        real(Slow(f), **arrays)
    print("writing", flush=True)
    npz._atomic(sys.argv[1], lambda f: slow(f, big=np.random.default_rng(0).normal(size=4_000_000)))
""")


def _env():
    return {**os.environ, "PYTHONPATH": os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_a_writer_killed_during_its_save_leaves_the_previous_file(tmp_path):
    out = tmp_path / "results.npz"
    write_npz_atomic(out, {"a": np.arange(5.0)})
    p = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(out)], stdout=subprocess.PIPE, env=_env())
    assert p.stdout.readline().strip() == b"writing"
    time.sleep(0.5)                                     # well inside the ~32 MB slow write
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    np.testing.assert_array_equal(read_npz(out)["a"], np.arange(5.0))
    # what is left is a temporary file beside it, never the output itself
    assert all(f.name == "results.npz" or f.name.endswith(".partial") for f in tmp_path.iterdir())


_FULL_DISK = textwrap.dedent("""
    import resource, signal, sys, numpy as np
    from formats import write_npz_atomic
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
    try:
        write_npz_atomic(sys.argv[1], {"big": np.random.default_rng(0).normal(size=1_000_000)}, compress=False)
    except OSError as e:
        print(e)
        sys.exit(3)
""")


def test_a_full_disk_leaves_the_previous_file_and_names_it(tmp_path):
    out = tmp_path / "results.npz"
    write_npz_atomic(out, {"a": np.arange(5.0)})
    r = subprocess.run([sys.executable, "-c", _FULL_DISK, str(out)], capture_output=True, env=_env(), timeout=60)
    assert r.returncode == 3, r.stderr.decode()
    msg = r.stdout.decode()
    assert str(out) in msg and "previous file" in msg, msg
    np.testing.assert_array_equal(read_npz(out)["a"], np.arange(5.0))
    assert sorted(f.name for f in tmp_path.iterdir()) == ["results.npz"]    # the partial file was removed
