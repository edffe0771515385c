"""The statistics of the paper's Table 1: mean ± std over seeds, Welch's t-test.

Conventions (the paper's, and :mod:`orchestration.results`'): a cell is the mean and the
*population* standard deviation (``numpy.std``, ``ddof=0``) of the final % of mastered
test tasks over the seeds that finished; a condition is marked ``*`` when it is better
than the reference (ALP-GMM) and ``-`` when worse, by Welch's unequal-variance t-test
(``scipy.stats.ttest_ind(equal_var=False)``, two-sided) at p < 0.05. Learning curves
show the mean ± the standard error of the mean (sample std / sqrt(n), ``ddof=1``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["ALPHA", "Cell", "cell", "sem", "welch_mark", "welch_p"]

ALPHA = 0.05
"""Significance level of the ``*`` / ``-`` marks."""


def _finite(values: np.ndarray | list[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    return array[np.isfinite(array)]


def welch_p(values: np.ndarray | list[float], reference: np.ndarray | list[float]) -> float:
    """Two-sided p-value of Welch's t-test; NaN when it is undefined (< 2 seeds a side,
    or both samples constant)."""
    from scipy import stats

    a, b = _finite(values), _finite(reference)
    if a.size < 2 or b.size < 2:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.ttest_ind(a, b, equal_var=False)
    p = float(result.pvalue)
    return p if math.isfinite(p) else math.nan


def welch_mark(
    values: np.ndarray | list[float], reference: np.ndarray | list[float], alpha: float = ALPHA
) -> str:
    """``"*"`` significantly better than ``reference``, ``"-"`` worse, ``""`` neither."""
    a, b = _finite(values), _finite(reference)
    if a.size == b.size and np.array_equal(a, b):
        return ""  # the reference against itself
    p = welch_p(a, b)
    if not p < alpha:
        return ""
    return "*" if a.mean() > b.mean() else "-"


def sem(values: np.ndarray | list[float]) -> float:
    """Standard error of the mean (sample std, ``ddof=1``); 0 for a single value."""
    a = _finite(values)
    if a.size == 0:
        return math.nan
    if a.size == 1:
        return 0.0
    return float(np.std(a, ddof=1) / math.sqrt(a.size))


@dataclass(frozen=True)
class Cell:
    """One cell of Table 1."""

    mean: float
    std: float
    """Population standard deviation over seeds (``ddof=0``)."""
    n: int
    mark: str = ""
    p: float = math.nan
    """Welch's p-value against the reference (NaN for the reference itself)."""

    def text(self, plus_minus: str = "±") -> str:
        if self.n == 0:
            return "—"
        return f"{self.mean:.1f} {plus_minus} {self.std:.1f}{self.mark}"


def cell(
    values: np.ndarray | list[float],
    reference: np.ndarray | list[float] | None = None,
    alpha: float = ALPHA,
) -> Cell:
    """Mean, population std and (against ``reference``) Welch's mark of ``values``."""
    a = _finite(values)
    if a.size == 0:
        return Cell(math.nan, math.nan, 0)
    mean, std = float(np.mean(a)), float(np.std(a))
    if reference is None:
        return Cell(mean, std, int(a.size))
    return Cell(mean, std, int(a.size), welch_mark(a, reference, alpha), welch_p(a, reference))
