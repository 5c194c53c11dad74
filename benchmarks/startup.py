"""Start-up of the ``membrane`` command (issue 23: <= 0.5 s for --help and for argument errors).

    python benchmarks/startup.py [--repeat 7]

Wall time of fresh processes (best and median of the repeats), and the modules the command
imports before it parses its arguments (scipy, numba, OpenCV, viser must not be among them).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time

CASES = {"membrane --help": ["--help"], "an argument error (run without --out)": ["run", "x.npz"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    code = "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"
    print(f"{os.cpu_count()} cores; {args.repeat} fresh processes per case")
    print("| case | best (s) | median (s) |")
    print("| --- | ---: | ---: |")

    script = shutil.which("membrane")
    runners = [("python -c", [sys.executable, "-c", code])] + ([("console script", [script])] if script else [])
    for how, cmd in runners:
        for name, argv_ in CASES.items():
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                subprocess.run([*cmd, *argv_], capture_output=True)
                times.append(time.perf_counter() - t0)
            print(f"| {name} ({how}) | {min(times):.3f} | {statistics.median(times):.3f} |")
    out = subprocess.run([sys.executable, "-c", "import sys, app.cli; print(' '.join(sorted(m for m in sys.modules "
                          "if m.split('.')[0] in ('scipy', 'numba', 'cv2', 'viser', 'matplotlib', 'dask'))))"],
                         capture_output=True, text=True).stdout.strip()
    print(f"heavy modules imported at start: {out or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
