"""Sweeps: many inputs × many model settings, run (or fitted) on Dask, one table at the end.

``membrane sweep SPEC --out DIR`` reads a TOML spec::

    inputs = ["data/*.npz", "recordings/rig1"]      # tracks files or recording folders, globs
    horizons_s = [0.05, 0.1, 0.2]                    # errors scored at these leads (the default)
    skip_s = 3.0                                     # start-up not scored
    n_measurement = 30                               # measurement markers (optional), seed
    task = "run"                                     # or "fit": one fit per input and setting

    [grid]                                           # every combination
    M = [1, 2, 3]
    method = ["augmented", "setpoint"]
    fitted = [false, true]                           # fitted-or-default: fit, then run

    [random]                                         # and/or n random settings
    n = 8
    sigma_v_mm = { log_uniform = [0.05, 0.5] }
    sigma_w = { uniform = [0.1, 2.0] }
    n_tp = [3, 5, 8]                                 # a list: a random choice

    [fit]                                            # for fitted = true and task = "fit"
    free = ["mu", "d", "sigma_w", "sigma_v_mm"]
    train_until = 12.0
    objective = "innovations"

Each task is one input and one setting: the run over the input (the whole-run compiled path;
a recording goes through the vision stage), scored at the held-out markers and the
measurement markers at each horizon (against the truth when the recording has one, else the
measurements), and one row: the setting, the input's name and checksum, the errors, the
log-likelihood and the runtime.

Workers read the inputs from their paths (a shared filesystem on a cluster); only the path
and the setting travel through the scheduler, and only the row comes back. Every finished
task's row is cached in ``DIR/cache/KEY.json`` (the key: the input's checksum, the setting,
the scoring options and the code version), created exclusively, so a stopped sweep or a
killed worker re-runs only what is missing and no task counts twice.

The package: :mod:`.spec` (the spec), :mod:`.tasks` (a task and its cached row), :mod:`.runner`
(the sweep on Dask), :mod:`.report` (tables and report).
"""

from .report import write_sweep_report, write_tables
from .runner import run_sweep
from .spec import MAX_TASKS, TASKS, SweepSpec, read_spec, setting_options
from .tasks import code_version, input_checksum, run_task, sweep_tasks, task_key

__all__ = ["SweepSpec", "read_spec", "setting_options", "sweep_tasks", "run_task", "run_sweep", "code_version",
           "input_checksum", "task_key", "write_tables", "write_sweep_report", "TASKS", "MAX_TASKS"]
