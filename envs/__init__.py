"""Pure-JAX environments for action advising with different rewards.

    env = envs.make("usar")
    params = env.default_params          # the target task; env.task("source") the teacher's
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The gymnasium adapters (`to_gymnasium`, `to_gymnasium_vector`) are imported on first use:
the environments themselves are pure JAX, so a machine with JAX but no gymnasium (a GPU
image, say: `benchmarks/gpu_check.sh`) can still make, step and train on them.
"""

from envs.core import Environment
from envs.registry import make, names

__all__ = ["Environment", "make", "names", "to_gymnasium", "to_gymnasium_vector"]

_ADAPTERS = ("to_gymnasium", "to_gymnasium_vector")


def __getattr__(name: str):
    if name not in _ADAPTERS:
        raise AttributeError(f"module 'envs' has no attribute {name!r}")
    try:
        from envs import adapters
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] != "gymnasium":
            raise
        raise ModuleNotFoundError(
            f"envs.{name} needs gymnasium, which is not installed: `pip install "
            f"'gymnasium>=1.2'` (a dependency of the artjax package; `make install` "
            f"installs it)", name="gymnasium") from e
    return getattr(adapters, name)
