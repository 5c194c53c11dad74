"""The evaluation of ``membrane evaluate``: metrics, the per-point baselines and the report.

- :mod:`app.evaluation.metrics`: errors by method and horizon, against the truth or the
  measurements (:func:`evaluate` returns an :class:`Evaluation`);
- :mod:`app.evaluation.baselines`: last value, mean value, per-point Fourier and AR;
- :mod:`app.evaluation.report`: ``report.md``, ``metrics.json`` and the figures.
"""

from .baselines import BASELINE_NAMES, baseline_predictions
from .metrics import (
                      DEFAULT_SKIP_S,
                      ErrorStats,
                      Evaluation,
                      HorizonScores,
                      error_stats,
                      evaluate,
                      reference_deflection,
                      scored_frames,
)
from .report import print_table, write_report

__all__ = ["BASELINE_NAMES", "DEFAULT_SKIP_S", "ErrorStats", "Evaluation", "HorizonScores", "baseline_predictions",
           "error_stats", "evaluate", "print_table", "reference_deflection", "scored_frames", "write_report"]
