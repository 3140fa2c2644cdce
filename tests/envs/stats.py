"""A chi-square check of uniform counts, for the tests of random choices."""

import numpy as np


def assert_uniform(counts) -> None:
    """Counts (any shape) of a uniform choice over their cells: the chi-square statistic
    within 6 standard deviations of its mean (dof = cells - 1)."""
    counts = np.asarray(counts, np.float64)
    expected = counts.sum() / counts.size
    chi2, dof = ((counts - expected) ** 2 / expected).sum(), counts.size - 1
    assert chi2 < dof + 6 * np.sqrt(2 * dof), chi2
