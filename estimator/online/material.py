"""The membrane's material identified from the first seconds of measurements, and the filter
re-run over them (:class:`estimator.online.acquisition.Acquisition` calls both at an acquisition).

``mu`` (with ``rho`` fixed: ``mu / rho``, the squared wave speed, sets every mode's frequency)
is the one material constant an acquisition span pins down; the damping ``d`` is biased by
occluding instruments and left as given (the measurements are in ``docs/results.md``). It is
identified at the provisional look (3 s) where that look is taken, and again at the final
acquisition (6 s), which corrects a short span's mistake. The search is bounded (a factor
:data:`MU_SEARCH_FACTOR` either side): on short, heavily occluded spans an unbounded search can
run far off, and a maximum at the bound is refused as not identified.

A model is switched only where the data identify ``mu`` (:func:`identify_mu`) and beyond
:data:`MU_SWITCH` of its own: on a membrane of the model's own material the run is unchanged.

:func:`refilter` is the filter re-run over a span with a new model (new fundamentals, a new
``mu``): the state at the span's end that a filter of that model would have, from the same
measurements (causal: the span ends at the frame where it is computed). A restart from it
has the oscillators learnt over the span, not reset to their prior::

    mu, gain, n = identify_mu(config, ts, us)
    other = refilter(config.replace(mu=mu), ts, us, backend="numba")
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from estimator.filter.loop import filter_span

__all__ = ["MU_EVIDENCE", "MU_SEARCH_FACTOR", "MU_SWITCH", "identify_mu", "refilter", "span_deflections"]

#: The relative change of ``mu`` beyond which an identified one replaces the model's.
MU_SWITCH = 0.10
#: The identification searches ``mu`` within this factor either side of the model's.
MU_SEARCH_FACTOR = 4.0
#: The log-likelihood gain an identified ``mu`` needs: half the chi-square(1) 99.9 % point.
MU_EVIDENCE = 0.5 * 10.828


def span_deflections(config, us: np.ndarray) -> np.ndarray:
    """The span's measurements ``us`` (F, n_measurement) as deflections of every marker (NaN elsewhere)."""
    full = np.full((us.shape[0], config.n_markers), np.nan)
    full[:, list(config.measurement)] = us
    return full


def identify_mu(config, ts: np.ndarray, us: np.ndarray) -> tuple[float | None, float, int]:
    """The ``mu`` that maximises the innovation likelihood of the measurements ``us`` (F,
    n_measurement; NaN where missing) at times ``ts`` under ``config`` (its fundamentals as they
    are, no acquisition, no gate: a gate that depends on the model would reject what contradicts
    it), within :data:`MU_SEARCH_FACTOR` of ``config.mu`` (scipy's bounded scalar search on
    ``log mu``, to 0.5 %).

    Returns ``(mu, gain, evaluations)``: ``gain`` the log-likelihood it adds to ``config.mu``'s
    (a switch needs :data:`MU_EVIDENCE`: a likelihood ratio test of the one parameter at 0.1 %);
    ``mu`` None where the maximum lies at the search's bound (not identified: a model whose
    excitation absorbs the material, e.g. one mode driven by its own series)."""
    base = config.replace(acquire_s=None, gate_probability=None, identify_mu=False)
    full = span_deflections(config, us)
    n = [0]

    def negative_ll(log_mu: float) -> float:
        n[0] += 1
        try:
            _, record = filter_span(base.replace(mu=math.exp(log_mu)), ts, full)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            return math.inf
        ll = float(record.log_likelihood.sum())
        return -ll if math.isfinite(ll) else math.inf

    l0, w = math.log(config.mu), math.log(MU_SEARCH_FACTOR)
    res = optimize.minimize_scalar(negative_ll, bounds=(l0 - w, l0 + w), method="bounded", options={"xatol": 0.005})
    gain = negative_ll(l0) - res.fun
    if not (math.isfinite(res.fun) and math.isfinite(gain)) or abs(abs(res.x - l0) - w) < 0.01:
        return None, (gain if math.isfinite(gain) else 0.0), n[0]
    return float(math.exp(res.x)), gain, n[0]


def refilter(config, ts: np.ndarray, us: np.ndarray, backend: str):
    """A new :class:`estimator.MembraneEstimator` of ``config`` (no acquisition) run over the
    span's measurements ``us`` (F, n_measurement) at ``ts``: its state is the one at ``ts[-1]``."""
    est, _ = filter_span(config.replace(acquire_s=None, identify_mu=False), ts, span_deflections(config, us),
                         backend=backend)
    return est
