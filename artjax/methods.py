"""Teaching methods behind one small interface, so the run loop has no `if method == ...`.

Each method has the hooks the student's update calls:

- `init(key, env_params) -> method_state`: per-seed state (a pytree; `{}` when stateless).
- `teacher_logits(method_state, obs, mask)`: the advising policy's masked logits (only
  called by methods with `advises`).
- `record(method_state, traj)`: keep the student's (s, a, r) (D_S) where the method needs it.
- `adapt(method_state, key, env_params) -> (method_state, metrics)`: the teacher's
  adaptation (only called on the updates of the static adaptation schedule).

`no_advice` (alias `random`): a randomly initialised student, no teacher. `non_adaptive`:
decaying advice from the source-task teacher. `ideal`: the same from a teacher trained on the
student's own task. `art`: the source teacher fits the reward model M on its own data D_T at
init (paper eq. 2), and in the adaptation window fits the error model E on D_S (eq. 3) and
runs PPO in the real environment dynamics with the reward M + E (eq. 4), then advises from the
adapted policy (Algorithm 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from artjax import ppo, reward_model
from artjax.config import RunConfig
from artjax.networks import ActorCritic

NAN = jnp.float32(jnp.nan)


@dataclass(frozen=True)
class Teacher:
    """A trained policy loaded on the host: its network, one seed's params, its task."""

    network: ActorCritic
    params: Any
    task: str
    run_dir: str = ""


class NoAdvice:
    name = "no_advice"
    advises = False
    adapts = False
    records = False
    metric_names: tuple[str, ...] = ()

    def init(self, key, env_params):
        return {}

    def teacher_logits(self, mstate, obs, mask):  # pragma: no cover - never called
        raise NotImplementedError

    def record(self, mstate, traj):
        return mstate

    def adapt(self, mstate, key, env_params):
        return mstate, {}

    def empty_adapt_metrics(self):
        return {}

    def state_metrics(self, mstate):
        """Metrics read off the state on every update (e.g. the teacher's env steps)."""
        return {}


class FixedTeacher(NoAdvice):
    """Decaying advice from a fixed teacher (`non_adaptive`: the source teacher; `ideal`: a
    teacher trained on the student's task). The teacher's params are a constant of the
    compiled program, shared by the seeds."""

    advises = True

    def __init__(self, name: str, teacher: Teacher):
        self.name = name
        self.teacher = teacher

    def teacher_logits(self, mstate, obs, mask):
        logits, _ = self.teacher.network.apply(self.teacher.params, obs, mask)
        return logits


@struct.dataclass
class ARTState:
    """One seed's adaptive teacher: a PPO learner of its own plus the reward models."""

    params: Any
    opt_state: Any
    env_state: Any
    obs: jax.Array
    mask: jax.Array
    kl_coeff: jax.Array
    key: jax.Array
    env_steps: jax.Array  # the teacher's env steps in adaptation (not the student's)
    m_params: Any
    e_params: Any
    buffer: reward_model.Buffer
    m_metrics: dict  # M's fit on D_T (constant after init)
    e_key: jax.Array  # E's fitting key: one held-out split for all of a seed's adaptations


ADAPT_METRICS = (
    "e_train_loss", "e_holdout_loss", "e_holdout_nonzero_loss", "m_on_student_loss",
    "teacher_model_return", "teacher_target_return", "teacher_kl",
)
M_METRICS = ("m_train_loss", "m_holdout_loss", "m_holdout_nonzero_loss", "m_holdout_target_var")


class ART(FixedTeacher):
    """Adaptive Reward Teaching (paper Algorithm 1)."""

    adapts = True
    records = True
    metric_names = M_METRICS + ("teacher_env_steps",) + ADAPT_METRICS

    def __init__(self, env, config: RunConfig, teacher: Teacher, source_params):
        super().__init__("art", teacher)
        self.env = env
        self.config = config
        self.source_params = source_params
        self.reward_net = reward_model.RewardNet(
            config.reward_model, env.num_actions, len(env.observation_shape)
        )
        self.teacher_cfg = config.adapt.teacher_ppo
        self.teacher_optimizer = ppo.make_optimizer(self.teacher_cfg)

    def teacher_logits(self, mstate: ARTState, obs, mask):
        logits, _ = self.teacher.network.apply(mstate.params, obs, mask)
        return logits

    def _teacher_fns(self, params):
        net = self.teacher.network

        def policy(obs, mask):
            return net.apply(params, obs, mask)

        def value_fn(obs):
            return net.apply(params, obs, method=ActorCritic.value)

        return policy, value_fn

    def init(self, key, env_params) -> ARTState:
        """Collect D_T with the teacher in its own task and fit M on it (eq. 2); set up the
        teacher's PPO learner in the student's environment (its dynamics, not its reward)."""
        rm = self.config.reward_model
        tc = self.teacher_cfg
        env = self.env
        k_dt, k_m, k_fit, k_env, k_e, k_run, k_efit = jax.random.split(key, 7)
        params = self.teacher.params
        policy, value_fn = self._teacher_fns(params)

        def reset(k, p, n):
            obs, st = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k, n), p)
            return obs, st, jax.vmap(env.action_mask, in_axes=(0, None))(st, p)

        # D_T: omega steps of the teacher in its source task.
        k_dt_reset, k_dt_roll = jax.random.split(k_dt)
        n = tc.num_envs
        obs, st, mask = reset(k_dt_reset, self.source_params, n)
        length = max(1, -(-rm.teacher_steps // n))
        _, traj = ppo.rollout(env, self.source_params, policy, value_fn, st, obs, mask,
                              k_dt_roll, length)
        d_t = reward_model.Samples(
            obs=traj.obs.reshape((-1, *traj.obs.shape[2:])), action=traj.action.reshape(-1),
            reward=self._targets(traj.reward.reshape(-1)),
        )
        m_params = reward_model.init_params(self.reward_net, k_m, d_t.obs[:1])
        m_params, m_metrics = reward_model.fit(self.reward_net, m_params, d_t, None, k_fit, rm)
        # E starts at exactly 0 (a zero output layer): before its first fit, M + E = M.
        e_params = reward_model.scale_head(
            reward_model.init_params(self.reward_net, k_e, d_t.obs[:1]), 0.0
        )
        obs, st, mask = reset(k_env, env_params, n)
        buffer = reward_model.buffer_init(rm.buffer_size, env.observation_shape, obs.dtype)
        return ARTState(
            params=params, opt_state=self.teacher_optimizer.init(params), env_state=st,
            obs=obs, mask=mask, kl_coeff=jnp.float32(tc.kl_coeff), key=k_run,
            env_steps=jnp.int32(0), m_params=m_params, e_params=e_params, buffer=buffer,
            e_key=k_efit,
            m_metrics={f"m_{k}": m_metrics[k] for k in
                       ("train_loss", "holdout_loss", "holdout_nonzero_loss",
                        "holdout_target_var")},
        )

    def record(self, mstate: ARTState, traj: ppo.Transition) -> ARTState:
        samples = reward_model.Samples(
            obs=traj.obs.reshape((-1, *traj.obs.shape[2:])), action=traj.action.reshape(-1),
            reward=traj.reward.reshape(-1),
        )
        return mstate.replace(buffer=reward_model.buffer_add(mstate.buffer, samples))

    def _targets(self, reward):
        """The reward models' regression targets: the rewards, or with `binarize` (the
        authors' USAR variant) 1 where r > 0 and 0 elsewhere."""
        if self.config.reward_model.binarize:
            return (reward > 0).astype(jnp.float32)
        return reward

    def error(self, mstate: ARTState, obs, action):
        """E(s, a), the learned correction of M toward the student's reward (eq. 3)."""
        return self.reward_net.apply(mstate.e_params, obs, action)

    def adapted_reward(self, mstate: ARTState, obs, action):
        """M(s, a) + E(s, a) (rounded where `reward_model.rounding` says): the reward the
        teacher adapts to (eq. 4)."""
        r = self.reward_net.apply(mstate.m_params, obs, action) + self.error(mstate, obs, action)
        return jnp.round(r) if self.config.reward_model.rounding == "round" else r

    def reward_fn(self, mstate: ARTState):
        """The rollout's reward transform in adaptation: the env's reward is replaced by
        M + E of the (s, a) taken; the env supplies only the dynamics."""

        def fn(reward, obs, action, next_obs, info):
            return self.adapted_reward(mstate, obs, action)

        return fn

    def adapt(self, mstate: ARTState, key, env_params):
        """Fit E on D_S to r - M(s, a) (eq. 3), then TTI teacher PPO iterations in the real
        dynamics with the reward M + E (eq. 4)."""
        rm = self.config.reward_model
        tc = self.teacher_cfg
        data = reward_model.buffer_samples(mstate.buffer)
        data = data._replace(reward=self._targets(data.reward))
        valid = reward_model.buffer_valid(mstate.buffer)
        m_pred = self.reward_net.apply(mstate.m_params, data.obs, data.action)
        residual = data.reward - m_pred
        w = valid.astype(jnp.float32)
        m_on_student = jnp.sum(w * residual**2) / jnp.maximum(w.sum(), 1.0)
        # The same split every adaptation (a fixed per-seed key), so E's held-out samples
        # were never trained on by an earlier fit.
        e_params, e_metrics = reward_model.fit(
            self.reward_net, mstate.e_params, data, valid, mstate.e_key, rm, targets=residual,
            rewards=data.reward,
        )
        mstate = mstate.replace(e_params=e_params)
        reward_fn = self.reward_fn(mstate)

        def iteration(ms: ARTState, _):
            k_roll, k_upd, k_next = jax.random.split(ms.key, 3)
            ms, traj, m = ppo.iteration(
                self.env, env_params, self.teacher.network, self.teacher_optimizer, tc, ms,
                ms.env_steps, k_roll, k_upd, reward_fn=reward_fn,
            )
            episodes = traj.episode_done.sum()
            # Returns under the model reward M + E and, for the record, under the true
            # target reward (the env's own episode statistic; the teacher never sees it).
            model_return = traj.reward.sum() / jnp.maximum(episodes, 1)
            true_return = jnp.where(
                episodes > 0, traj.episode_return.sum() / jnp.maximum(episodes, 1), NAN
            )
            ms = ms.replace(key=k_next, env_steps=ms.env_steps + tc.batch_size)
            return ms, (model_return, true_return, m["kl"])

        mstate, (model_ret, true_ret, kl) = jax.lax.scan(
            iteration, mstate, None, length=self.config.adapt.iterations
        )
        last = max(1, self.config.adapt.iterations // 10)  # the last 10% of the iterations
        metrics = {
            "e_train_loss": e_metrics["train_loss"],
            "e_holdout_loss": e_metrics["holdout_loss"],
            "e_holdout_nonzero_loss": e_metrics["holdout_nonzero_loss"],
            "m_on_student_loss": m_on_student,
            "teacher_model_return": model_ret[-last:].mean(),
            "teacher_target_return": jnp.nanmean(true_ret[-last:]),
            "teacher_kl": kl.mean(),
        }
        return mstate, metrics

    def empty_adapt_metrics(self):
        return {k: NAN for k in ADAPT_METRICS}

    def state_metrics(self, mstate: ARTState):
        return {**mstate.m_metrics, "teacher_env_steps": mstate.env_steps}


def make_method(env, config: RunConfig, teacher: Teacher | None, source_params=None):
    """The method of `config.method`; advising methods need their `teacher`."""
    name = config.method
    if name in ("no_advice", "random"):
        m = NoAdvice()
        m.name = name
        return m
    if teacher is None:
        raise ValueError(f"method {name!r} needs a teacher (see artjax.teachers)")
    if name in ("non_adaptive", "ideal"):
        return FixedTeacher(name, teacher)
    if name == "art":
        return ART(env, config, teacher, source_params)
    raise ValueError(f"unknown method {name!r}")
