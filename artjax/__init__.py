"""artjax: Adaptive Reward Teaching (action advising with different rewards) in JAX."""

__version__ = "0.1.0"
