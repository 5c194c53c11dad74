"""Sweep scaling on Dask: 2 workers against 1, and the scheduler's overhead per task.

    python benchmarks/sweep_speed.py [--inputs 4] [--settings 10]

Synthetic tracks (``--seconds`` 20: 1440 frames at 72 fps; 40 markers, half missing), ``inputs`` x
``settings`` tasks (the first of a grid over M, N and sigma_w), each a whole run (the compiled path) and
its scoring. Each configuration starts from an empty cache. Reported: wall time with 1 and
with 2 LocalCluster workers, the speed-up, the mean task runtime (measured inside the task),
and the overhead per task: ``(wall x workers - sum of task runtimes) / tasks``, relative to the
mean task.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.sweep import read_spec, run_sweep  # noqa: E402
from simulator.tracks import write_fundamental_mode_tracks as write_synthetic_tracks  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", type=int, default=4)
    ap.add_argument("--settings", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each input's tracks")
    ap.add_argument("--repeats", type=int, default=3, help="sweeps per configuration (the fastest is kept: this "
                                                          "VM's timings vary by tens of per cent)")
    a = ap.parse_args()
    from dask.distributed import Client, LocalCluster

    work = Path(tempfile.mkdtemp())
    for i in range(a.inputs):
        write_synthetic_tracks(work / f"in{i}.npz", F=int(72 * a.seconds), n=40, seed=i)
    spec_text = ('inputs = ["*.npz"]\nhorizons_s = [0.05, 0.1]\nn_measurement = 30\n[grid]\n'
                 'M = [2, 3]\nN = [1, 2, 3]\nsigma_w = [0.5, 1.0]\n')
    (work / "spec.toml").write_text(spec_text)
    spec = read_spec(work / "spec.toml")
    spec = type(spec)(**{**spec.__dict__, "settings": spec.settings[: a.settings]})
    results = {}
    for workers in (1, 2):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0")
        client = Client(cluster)
        best = None
        try:
            # warm the workers (imports, numba's cache) outside the timing
            client.run(lambda: __import__("estimator.filter.kernel"))
            for rep in range(a.repeats):
                out = work / f"out{workers}_{rep}"
                shutil.rmtree(out, ignore_errors=True)          # an empty cache: every task runs
                t0 = time.perf_counter()
                rows = run_sweep(spec, out, client=client, log=lambda *x: None)
                wall = time.perf_counter() - t0
                if best is None or wall < best[0]:
                    best = (wall, rows)
        finally:
            client.close()
            cluster.close()
        wall, rows = best
        busy = sum(r["runtime_s"] for r in rows)
        results[workers] = dict(wall=wall, tasks=len(rows), mean_task=busy / len(rows),
                                overhead=(wall * workers - busy) / len(rows))
    r1, r2 = results[1], results[2]
    print(f"{r1['tasks']} tasks ({a.inputs} inputs x {len(spec.settings)} settings), mean task {r1['mean_task']:.3f} s")
    for w, r in results.items():
        print(f"  {w} worker(s): {r['wall']:.1f} s wall; overhead per task {1000 * r['overhead']:.0f} ms = "
              f"{100 * r['overhead'] / r['mean_task']:.1f} % of a task")
    print(f"speed-up with 2 workers: {r1['wall'] / r2['wall']:.2f}x (target >= 1.8x)")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
