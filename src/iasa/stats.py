"""Statistics over seeds: the mean and the interquartile mean, with bootstrap intervals.

As rliable reports them (Agarwal et al. 2021, its ``metrics.aggregate_iqm`` and
``library.get_interval_estimates``): the interquartile mean (IQM) is the mean
of the middle 50% of runs, and intervals are percentile intervals of a
stratified bootstrap, which for one setting (one stratum) resamples its seeds.
rliable itself is not a dependency: it pins ``arch<8``, whose 7.x releases do
not import with pandas 3. SciPy computes the same (rliable's IQM is
``scipy.stats.trim_mean(x, 0.25)``), with a fixed seed so reports repeat exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

Statistic = Callable[..., np.ndarray | float]


def interquartile_mean(values: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Mean of the middle 50% of ``values`` (a quarter cut from each end; fewer than
    four values cut nothing, so the IQM of two or three seeds is their mean)."""
    return stats.trim_mean(np.asarray(values, dtype=np.float64), 0.25, axis=axis)


def bootstrap_ci(
    values: np.ndarray,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
    statistic: Statistic = np.mean,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``statistic`` (mean by default) of ``values``,
    one value per seed, ``[n]``.

    ``statistic(array, axis=-1)`` must reduce along ``axis``. A single value (or
    equal values) gives a zero-width interval at it; none, or any NaN, gives NaNs.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0 or np.isnan(values).any():
        return (float("nan"), float("nan"))
    if np.all(values == values[0]):
        return (float(values[0]), float(values[0]))
    result = stats.bootstrap(
        (values,),
        statistic,
        n_resamples=resamples,
        confidence_level=confidence,
        method="percentile",
        vectorized=True,
        axis=-1,
        rng=np.random.default_rng(seed),
    )
    interval = result.confidence_interval
    return (float(interval.low), float(interval.high))
