"""The sweep on Dask (:func:`run_sweep`): tasks submitted to a cluster, cached rows reused."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

from .spec import SweepSpec
from .tasks import run_task, sweep_tasks

#: How long a sweep waits for the scheduler it is given, s.
SCHEDULER_TIMEOUT_S = 10.0


def connect_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S):
    """A ``dask.distributed.Client`` of the scheduler at ``address``, the whole handshake bounded by
    ``timeout_s`` (a listener that accepts the connection and never answers is named as unreachable,
    not waited for): the client is made in a thread that is left behind if it does not finish."""
    from dask.distributed import Client

    box: dict = {}

    def connect():
        try:
            box["client"] = Client(address, timeout=timeout_s)
        except BaseException as e:           # reported below, in the caller's thread
            box["error"] = e

    worker = threading.Thread(target=connect, name="membrane-dask-connect", daemon=True)
    worker.start()
    worker.join(timeout_s + 1.0)
    if worker.is_alive() or ("client" not in box and "error" not in box):
        raise ValueError(f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s (the connection "
                         "was accepted but the handshake never completed: is it a Dask scheduler?)")
    e = box.get("error")
    if isinstance(e, (ValueError, TypeError)):
        raise ValueError(f"--scheduler {address}: not a Dask scheduler's address ({e}); e.g. tcp://host:8786") from None
    if isinstance(e, (OSError, TimeoutError)):
        raise ValueError(f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s ({e})") from None
    if e is not None:
        raise e
    return box["client"]


def run_sweep(spec: SweepSpec, out_dir, *, scheduler: str | None = None, n_workers: int | None = None,
              progress=None, log=print, client=None) -> list[dict]:
    """Run every task not yet cached, on Dask; returns all the sweep's rows (cached and new).

    ``scheduler``: the address of an existing cluster; default a LocalCluster with one
    single-threaded worker process per core (``n_workers``). ``client``: an existing
    ``dask.distributed.Client`` (tests)."""
    from dask.distributed import Client, LocalCluster, as_completed

    out = Path(out_dir)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    tasks = sweep_tasks(spec)
    for t in tasks:                              # a damaged row is reported by file and run again
        row_file = cache / f"{t['key']}.json"
        if row_file.exists():
            try:
                json.loads(row_file.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                log(f"sweep: cache row {row_file} is unreadable ({type(e).__name__}: {str(e)[:120]}): moved to "
                    f"{row_file.name}.corrupt, its task runs again")
                row_file.replace(row_file.with_name(row_file.name + ".corrupt"))
    todo = [t for t in tasks if not (cache / f"{t['key']}.json").exists()]
    for t in todo:                               # a claim left by a worker killed mid-write
        claim = cache / f"{t['key']}.json.claim"
        if claim.exists():
            claim.unlink()
    log(f"sweep: {len(tasks)} tasks ({len(spec.inputs)} inputs x {len(spec.settings)} settings), "
        f"{len(tasks) - len(todo)} cached, {len(todo)} to run")
    own = None
    failed: dict = {}
    if todo:
        if client is None:
            if scheduler:
                own = client = connect_scheduler(scheduler)
            else:
                cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                                       processes=True, dashboard_address=":0")
                own = client = Client(cluster)
            log(f"dask dashboard: {client.dashboard_link}")
        try:
            futures = [client.submit(run_task, t, spec, str(cache), key=f"membrane-task-{t['key']}", pure=False,
                                     retries=3) for t in todo]
            done = 0
            for fut in as_completed(futures):
                done += 1
                row = fut.result()
                if "error" in row:
                    failed[row["key"]] = row
                    log(f"sweep: task {row['input']} {row['key'][:10]} failed: {row['error']}")
                if progress is not None:
                    progress(done, len(futures))
        finally:
            if own is not None:
                cluster = getattr(own, "cluster", None)
                own.close()
                if cluster is not None:
                    cluster.close()
    rows = []
    for t in tasks:                                      # the table: one row per task, from the cache
        row_file = cache / f"{t['key']}.json"
        rows.append(json.loads(row_file.read_text()) if row_file.exists() else failed.get(t["key"], {
            "input": Path(t["input"]).name, "path": t["input"], "key": t["key"],
            "error": "no result (the task did not finish)"}))
    if failed:
        log(f"sweep: {len(failed)} of {len(tasks)} tasks failed (their rows' 'error' says why)")
    return rows

