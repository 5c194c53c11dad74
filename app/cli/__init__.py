"""The ``membrane`` command, one module per command group.

    membrane run TRACKS.npz|REC --out results.npz [--preset paper] [model options]
    membrane evaluate RESULTS.npz|TRACKS.npz|REC [--truth truth.npz] --report DIR
    membrane fit TRACKS.npz|REC --params-out fitted.json [--select-order]
    membrane simulate --preset paper --out DIR [--seconds 20] [--seed 0]
    membrane calibrate REC [--out FILE]
    membrane track REC --out tracks.npz
    membrane sweep SPEC.toml --out DIR
    membrane export REC --out DIR
    membrane app [REC|TRACKS.npz] [--port 8080]

- :mod:`.parser`: the parser (:func:`build_parser`);
- :mod:`.options`: the shared options, parsed into the run plan's options (:func:`run_options`,
  :func:`plan_for`; what they mean is decided in :mod:`app.pipeline.plan`);
- :mod:`.outputs`: the output policy (:func:`check_output`);
- :mod:`.run` (run, evaluate), :mod:`.fit`, :mod:`.data` (simulate, calibrate, track),
  :mod:`.serve` (app, export, sweep): the commands, each a ``cmd_*`` function.

Each command imports its heavy modules when it runs, so ``membrane --help`` starts fast.
"""

from __future__ import annotations

import signal
import sys
import threading

from .options import plan_for, run_options
from .outputs import check_output
from .parser import build_parser
from .serve import app_model

__all__ = ["main", "build_parser", "run_options", "plan_for", "check_output", "app_model", "Terminated"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C: every atomic write under way removes its
    partial file (the previous file stays), and the command ends with 143."""


#: Set by SIGTERM: a Terminated raised where Python cannot raise it (a finalizer, a thread's
#: callback: "Exception ignored") still ends the command as terminated.
_TERMINATED = [False]


def _on_sigterm(signum, frame):
    _TERMINATED[0] = True
    raise Terminated()


def _unraisable(hook):
    """``sys.unraisablehook`` for a command: a Ctrl-C or SIGTERM that landed in a finalizer is not
    printed as "Exception ignored"; it ends the command when the command returns."""
    def on_unraisable(u):
        if isinstance(u.exc_value, Terminated):
            _TERMINATED[0] = True
        elif isinstance(u.exc_value, KeyboardInterrupt):
            _INTERRUPTED[0] = True
        else:
            hook(u)
    return on_unraisable


_INTERRUPTED = [False]


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    _TERMINATED[0] = _INTERRUPTED[0] = False
    unraisable, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    try:
        rc = args.func(args)
        if _TERMINATED[0]:                      # the signal was swallowed on the way: it still ends the run
            raise Terminated()
        if _INTERRUPTED[0]:
            raise KeyboardInterrupt
        return rc
    except (ValueError, OSError) as e:
        print(f"membrane {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"membrane {args.command}: terminated (SIGTERM); partial files removed", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"membrane {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        sys.unraisablehook = unraisable
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
