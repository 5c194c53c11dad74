"""Read a results file's predictions as a controller would receive them, frame by frame.

For each frame: the time, whether the run is locked there, and a point's predicted deflection at
each horizon with its standard deviation, as ``membrane run`` wrote them (the spec's ``ahead_mm``
and this project's ``ahead_std_mm``).

    python examples/03_read_predictions.py RESULTS.npz [--marker 0] [--every 72]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from formats import load_results


def main(results_path: Path, marker: int = 0, every: int = 72) -> list[dict]:
    """The messages of every ``every``-th frame for ``marker`` (printed and returned)."""
    res = load_results(results_path)
    if not 0 <= marker < res.is_measurement.size:
        raise ValueError(f"--marker {marker}: the results have markers 0 .. {res.is_measurement.size - 1}")
    std = res.ahead_std_mm if res.ahead_std_mm is not None else np.full_like(res.ahead_mm, np.nan)
    messages = []
    for k in range(0, res.t.size, every):
        msg = {"frame": k, "t_s": float(res.t[k]),
               "locked": None if res.locked is None else bool(res.locked[k]),
               "ahead": [{"lead_s": float(h), "mm": float(res.ahead_mm[i, k, marker]),
                          "std_mm": float(std[i, k, marker])} for i, h in enumerate(res.horizons_s)]}
        messages.append(msg)
        leads = ", ".join(f"{a['lead_s']:g} s: {a['mm']:+.3f} ± {a['std_mm']:.3f}" for a in msg["ahead"])
        print(f"frame {k:5d}  t = {msg['t_s']:7.3f} s  {'locked' if msg['locked'] else 'not locked'}  {leads}")
    return messages


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results_path", type=Path)
    ap.add_argument("--marker", type=int, default=0)
    ap.add_argument("--every", type=int, default=72)
    main(**vars(ap.parse_args()))
