"""Pure-JAX environments for action advising with different rewards.

    env = envs.make("usar")
    params = env.default_params          # the target task; env.task("source") the teacher's
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)
"""

from envs.adapters import to_gymnasium, to_gymnasium_vector
from envs.core import Environment
from envs.registry import make, names

__all__ = ["Environment", "make", "names", "to_gymnasium", "to_gymnasium_vector"]
