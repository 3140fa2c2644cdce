"""ART (Algorithm 1) and ART with a joint-data reward model (appendix D).

The source teacher fits the reward model M on its own data D_T at init (paper eq. 2); in
the adaptation window it fits the error model E on the student's D_S (eq. 3), runs PPO in
the real environment dynamics with the reward M + E (eq. 4), and advises from the adapted
policy.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from artjax import ppo, reward_model, source_data
from artjax.config import ConfigError, RunConfig
from artjax.methods.base import FixedTeacher, Teacher
from artjax.nn.authors import authors_reward_model

NAN = np.float32(np.nan)  # numpy: no JAX work at import (`envs.xla_flags`)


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
    d_t: Any = None  # D_T itself, kept where M is refit on D_T and D_S (art_joint, refit_m)
    d_t_valid: Any = None  # which of D_T's slots hold samples (None: all)


# The diagnostics of an adaptation (`ART.diagnose`), NaN where `adapt.eval_episodes` is 0.
DIAGNOSTICS = (
    "teacher_target_return_before", "teacher_target_return_after", "teacher_adapted_return",
    "teacher_kl_from_start", "spurious_reward", "spurious_reward_m", "spurious_reward_e",
    "spurious_steps",
)
ADAPT_METRICS = (
    "e_train_loss", "e_holdout_loss", "e_holdout_nonzero_loss", "m_on_student_loss",
    "teacher_model_return", "teacher_target_return", "teacher_kl",
) + DIAGNOSTICS
M_METRICS = ("m_train_loss", "m_holdout_loss", "m_holdout_nonzero_loss", "m_holdout_target_var",
             "d_t_samples", "d_t_dropped")


class ART(FixedTeacher):
    """Adaptive Reward Teaching (paper Algorithm 1)."""

    adapts = True
    records = True
    keeps_d_t = False
    metric_names = M_METRICS + ("teacher_env_steps",) + ADAPT_METRICS

    def __init__(self, env, config: RunConfig, teacher: Teacher, source_params,
                 name: str = "art"):
        super().__init__(name, teacher)
        self.env = env
        self.config = config
        self.source_params = source_params
        rm = config.reward_model
        obs_rank = len(env.observation_shape)
        # E's network, and M's unless M is one of the authors' shipped models
        self.reward_net = reward_model.RewardNet(rm, env.num_actions, obs_rank)
        self.m_net, self.m_pretrained = self.reward_net, None
        if rm.pretrained:
            try:
                self.m_net, self.m_pretrained, spec = authors_reward_model(rm.pretrained,
                                                                           obs_rank)
            except FileNotFoundError as e:
                raise ConfigError(f"reward_model.pretrained: {e}") from None
            if spec["env"] != config.env:
                raise ConfigError(f"reward_model.pretrained: {rm.pretrained!r} is the authors' "
                                  f"{spec['env']} model, not {config.env}'s")
        self.e_sign = -1.0 if rm.error_target == "m_minus_r" else 1.0
        # The authors' CNN M scores whole datasets in blocks (`reward_model.predict`).
        self.m_block = 2048 if self.m_pretrained is not None else 0
        # D_T built as the authors built theirs (`source_data`), pure JAX envs only.
        self.authors_d_t = bool(rm.random_steps or rm.near_misses
                                or rm.teacher_samples != "all")
        if self.authors_d_t and getattr(env, "pipelined", False):
            raise ConfigError(f"reward_model.random_steps / near_misses / teacher_samples: "
                              f"{config.env}'s emulators step on the host; D_T there is the "
                              "teacher's own rollouts (leave these at 0, 0, 'all')")
        self.keeps_d_t = self.keeps_d_t or rm.refit_m
        self.teacher_cfg = config.adapt.teacher_ppo
        self.teacher_optimizer = ppo.make_optimizer(self.teacher_cfg)
        task_params = env.task(config.task)
        a = config.adapt
        if (a.time_limit or (a.eval_episodes and not a.eval_length)) and not hasattr(
                task_params, "max_steps"):
            raise ConfigError(f"adapt.time_limit / adapt.eval_length: {config.env}'s task has "
                              "no step limit to change or read; set adapt.eval_length")
        self.eval_length = a.eval_length or (int(task_params.max_steps)
                                             if a.eval_episodes else 0)

    def teacher_logits(self, mstate: ARTState, obs, mask):
        logits, _ = self.teacher.network.apply(mstate.params, obs, mask)
        return logits

    def _teacher_policy(self, params):
        net = self.teacher.network

        def policy(obs, mask):
            return net.apply(params, obs, mask)[0]

        return policy

    def init(self, key, env_params) -> ARTState:
        """Collect D_T with the teacher in its own task and fit M on it (eq. 2); set up the
        teacher's PPO learner in the student's environment (its dynamics, not its reward)."""
        rm = self.config.reward_model
        tc = self.teacher_cfg
        env = self.env
        k_dt, k_m, k_fit, k_env, k_e, k_run, k_efit = jax.random.split(key, 7)
        params = self.teacher.params
        policy = self._teacher_policy(params)

        def reset(k, p, n):
            obs, st = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k, n), p)
            return obs, st, jax.vmap(env.action_mask, in_axes=(0, None))(st, p)

        n = tc.num_envs
        if self.authors_d_t:  # random coverage + rewarded steps + near misses
            d_t, d_t_valid = source_data.collect(
                env, self.source_params, policy, k_dt, n, teacher_steps=rm.teacher_steps,
                random_steps=rm.random_steps, rewarded_only=rm.teacher_samples == "rewarded",
                near_miss_prob=rm.near_misses)
            # slots: the random steps, and the teacher's (all, or room for its rewarded
            # steps and their near misses up to a quarter of them)
            size = rm.random_steps + (rm.teacher_steps if rm.teacher_samples == "all"
                                      else max(1, rm.teacher_steps // 4))
            count = jnp.sum(d_t_valid)
            d_t, d_t_valid = source_data.pack(d_t, d_t_valid, size)
            dropped = count - jnp.sum(d_t_valid)
            d_t = d_t._replace(reward=self._targets(d_t.reward))
        else:  # D_T: omega steps of the teacher in its source task.
            k_dt_reset, k_dt_roll = jax.random.split(k_dt)
            obs, st, mask = reset(k_dt_reset, self.source_params, n)
            length = max(1, -(-rm.teacher_steps // n))
            _, traj = ppo.rollout(env, self.source_params, policy, None, st, obs, mask,
                                  k_dt_roll, length)
            d_t = reward_model.Samples(
                obs=traj.obs.reshape((-1, *traj.obs.shape[2:])),
                action=traj.action.reshape(-1), reward=self._targets(traj.reward.reshape(-1)),
            )
            d_t_valid, dropped = None, jnp.int32(0)
        if self.m_pretrained is not None:  # the authors' M as shipped, scored on D_T
            m_params = self.m_pretrained
            m_metrics = reward_model.scores(self.m_net, m_params, d_t, d_t_valid,
                                            block=self.m_block)
        else:
            m_params = reward_model.init_params(self.m_net, k_m, d_t.obs[:1])
            m_params, m_metrics = reward_model.fit(self.m_net, m_params, d_t, d_t_valid,
                                                   k_fit, rm, loss_weights=rm.m_loss)
        # E starts at exactly 0 (a zero output layer): before its first fit, M + E = M. A
        # ReLU'd E starts just above 0 instead, where its gradient is not 0.
        e_params = reward_model.scale_head(
            reward_model.init_params(self.reward_net, k_e, d_t.obs[:1]),
            0.01 if rm.nonnegative else 0.0)
        obs, st, mask = reset(k_env, env_params, n)
        buffer = reward_model.buffer_init(rm.buffer_size, env.observation_shape, obs.dtype)
        return ARTState(
            params=params, opt_state=self.teacher_optimizer.init(params), env_state=st,
            obs=obs, mask=mask, kl_coeff=jnp.float32(tc.kl_coeff), key=k_run,
            env_steps=jnp.int32(0), m_params=m_params, e_params=e_params, buffer=buffer,
            e_key=k_efit, d_t=d_t if self.keeps_d_t else None,
            d_t_valid=d_t_valid if self.keeps_d_t else None,
            m_metrics={**{f"m_{k}": m_metrics[k] for k in
                          ("train_loss", "holdout_loss", "holdout_nonzero_loss",
                           "holdout_target_var")},
                       "d_t_samples": (jnp.float32(d_t.reward.size) if d_t_valid is None
                                       else jnp.sum(d_t_valid).astype(jnp.float32)),
                       "d_t_dropped": dropped.astype(jnp.float32)},
        )

    def record(self, mstate: ARTState, traj: ppo.Transition, last_obs=None) -> ARTState:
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
        """The learned correction of M toward the student's reward as added to M: E(s, a)
        (eq. 3), or -E(s, a) where E was fit to M - r (`error_target` "m_minus_r")."""
        return self.e_sign * self.reward_net.apply(mstate.e_params, obs, action)

    def model(self, mstate: ARTState, obs, action):
        """M(s, a), the teacher's model of its own reward."""
        return self.m_net.apply(mstate.m_params, obs, action)

    def adapted_reward(self, mstate: ARTState, obs, action):
        """M(s, a) + E(s, a) (M - E for `error_target` "m_minus_r"; rounded where
        `reward_model.rounding` says): the reward the teacher adapts to (eq. 4)."""
        r = self.model(mstate, obs, action) + self.error(mstate, obs, action)
        return jnp.round(r) if self.config.reward_model.rounding == "round" else r

    def reward_fn(self, mstate: ARTState):
        """The rollout's reward transform in adaptation: the env's reward is replaced by
        M + E of the (s, a) taken; the env supplies only the dynamics."""

        def fn(reward, obs, action, next_obs, info):
            return self.adapted_reward(mstate, obs, action)

        return fn

    def adapt(self, mstate: ARTState, key, env_params):
        """Fit the reward models on the student's data, then TTI teacher PPO iterations in
        the real dynamics with the adapted reward (eq. 4); the diagnostics (`diagnose`)
        from `key`, which nothing else uses."""
        k_before, k_after = jax.random.split(key)
        before = self.diagnose(mstate, mstate.params, env_params, k_before)
        mstate, fit_metrics = self.fit_reward(mstate)
        mstate, ppo_metrics = self._teacher_ppo(mstate, env_params)
        after = self.diagnose(mstate, mstate.params, env_params, k_after)
        diagnostics = {f"teacher_target_return_{when}": d["true_return"]
                       for when, d in (("before", before), ("after", after))}
        diagnostics.update({k: after[k] for k in DIAGNOSTICS if k in after})
        return mstate, {**fit_metrics, **ppo_metrics, **diagnostics}

    def diagnose(self, mstate: ARTState, params, env_params, key) -> dict:
        """The teacher `params` on the student's task, one episode in each of
        `adapt.eval_episodes` fresh envs (each env's first episode, at most `eval_length`
        steps): its mean return under the true reward (`true_return`) and under the adapted
        reward of `mstate` (`teacher_adapted_return`), the mean KL of its policy from the
        original teacher's on the states it visits (`teacher_kl_from_start`), and per
        episode the adapted reward summed over the steps whose true reward is 0
        (`spurious_reward`; M's and E's parts `spurious_reward_m`, `spurious_reward_e`,
        before any rounding) and the count of those steps where it is not 0
        (`spurious_steps`). NaN without episodes. Evaluation only: nothing trains on it."""
        n = self.config.adapt.eval_episodes
        if n == 0:
            return {"true_return": NAN, **{k: NAN for k in DIAGNOSTICS}}
        k_reset, k_roll = jax.random.split(key)
        obs, st = jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(k_reset, n),
                                                               env_params)
        mask = jax.vmap(self.env.action_mask, in_axes=(0, None))(st, env_params)
        _, traj = ppo.rollout(self.env, env_params, self._teacher_policy(params), None, st,
                              obs, mask, k_roll, self.eval_length)
        done = traj.episode_done
        first = (jnp.cumsum(done, axis=0) - done) == 0  # (T, n): each env's first episode
        ended = done.any(axis=0)
        count = jnp.maximum(ended.sum(), 1)

        def per_episode(x):  # mean over the ended first episodes of the sum of x over steps
            total = jnp.sum(jnp.where(first, x, 0.0), axis=0)
            return jnp.where(ended.any(), jnp.sum(jnp.where(ended, total, 0.0)) / count, NAN)

        m = self.model(mstate, traj.obs, traj.action)
        e = self.error(mstate, traj.obs, traj.action)
        adapted = self.adapted_reward(mstate, traj.obs, traj.action)
        zero = jnp.abs(traj.reward) <= reward_model.NONZERO_EPS
        orig = jax.nn.log_softmax(self.teacher.network.apply(self.teacher.params, traj.obs,
                                                            traj.mask)[0])
        new = jax.nn.log_softmax(traj.logits)
        kl = jnp.sum(jnp.exp(new) * (new - orig), axis=-1)
        visited = first & ended[None]
        return {
            "true_return": per_episode(traj.reward),
            "teacher_adapted_return": per_episode(adapted),
            "teacher_kl_from_start": jnp.where(
                visited.any(), jnp.sum(jnp.where(visited, kl, 0.0)) /
                jnp.maximum(visited.sum(), 1), NAN),
            "spurious_reward": per_episode(jnp.where(zero, adapted, 0.0)),
            "spurious_reward_m": per_episode(jnp.where(zero, m, 0.0)),
            "spurious_reward_e": per_episode(jnp.where(zero, e, 0.0)),
            "spurious_steps": per_episode(
                (zero & (jnp.abs(adapted) > reward_model.NONZERO_EPS)).astype(jnp.float32)),
        }

    def fit_reward(self, mstate: ARTState):
        """ART: fit E on D_S to r - M(s, a) (eq. 3; M - r for `error_target` "m_minus_r");
        M stays the source model unless `refit_m` refits it on D_T + D_S afterwards."""
        rm = self.config.reward_model
        data = reward_model.buffer_samples(mstate.buffer)
        data = data._replace(reward=self._targets(data.reward))
        valid = reward_model.buffer_valid(mstate.buffer)
        m_pred = reward_model.predict(self.m_net, mstate.m_params, data.obs, data.action,
                                      self.m_block)
        residual = data.reward - m_pred
        w = valid.astype(jnp.float32)
        m_on_student = jnp.sum(w * residual**2) / jnp.maximum(w.sum(), 1.0)
        # The same split every adaptation (a fixed per-seed key), so E's held-out samples
        # were never trained on by an earlier fit.
        e_params, e_metrics = reward_model.fit(
            self.reward_net, mstate.e_params, data, valid, mstate.e_key, rm,
            targets=self.e_sign * residual, rewards=data.reward, loss_weights=rm.e_loss,
            epochs=rm.e_epochs or None, lr=rm.e_lr or None,
        )
        mstate = mstate.replace(e_params=e_params)
        if rm.refit_m:
            joint, joint_valid = self.joint_samples(mstate)
            m_params, _ = reward_model.fit(
                self.m_net, mstate.m_params, joint, joint_valid,
                jax.random.fold_in(mstate.e_key, 1), rm, loss_weights=rm.m_loss,
                epochs=rm.refit_epochs, lr=rm.refit_lr, block=self.m_block)
            mstate = mstate.replace(m_params=m_params)
        return mstate, {
            "e_train_loss": e_metrics["train_loss"],
            "e_holdout_loss": e_metrics["holdout_loss"],
            "e_holdout_nonzero_loss": e_metrics["holdout_nonzero_loss"],
            "m_on_student_loss": m_on_student,
        }

    def joint_samples(self, mstate: ARTState):
        """D_T and D_S as one dataset: `(samples, valid)` (D_S's unfilled slots invalid)."""
        d_s = reward_model.buffer_samples(mstate.buffer)
        d_s = d_s._replace(reward=self._targets(d_s.reward))
        data = jax.tree.map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]),
                            mstate.d_t, d_s)
        d_t_valid = (jnp.ones(mstate.d_t.reward.shape, bool) if mstate.d_t_valid is None
                     else mstate.d_t_valid)
        valid = jnp.concatenate([d_t_valid, reward_model.buffer_valid(mstate.buffer)])
        return data, valid

    def adaptation_params(self, env_params):
        """The student's task as the teacher adapts in it: its episodes end at
        `adapt.time_limit` steps where that is set (the authors' teachers' own limit)."""
        if self.config.adapt.time_limit:
            return env_params.replace(max_steps=jnp.int32(self.config.adapt.time_limit))
        return env_params

    def _teacher_ppo(self, mstate: ARTState, env_params):
        """TTI teacher PPO iterations in the real dynamics with the reward M + E."""
        tc = self.teacher_cfg
        reward_fn = self.reward_fn(mstate)
        env_params = self.adaptation_params(env_params)

        def iteration(ms: ARTState, _):
            k_roll, k_upd, k_next = jax.random.split(ms.key, 3)
            ms, traj, _, m = ppo.iteration(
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
            "teacher_model_return": model_ret[-last:].mean(),
            "teacher_target_return": jnp.nanmean(true_ret[-last:]),
            "teacher_kl": kl.mean(),
        }
        return mstate, metrics

    def empty_adapt_metrics(self):
        return {k: NAN for k in ADAPT_METRICS}

    def state_metrics(self, mstate: ARTState):
        return {**mstate.m_metrics, "teacher_env_steps": mstate.env_steps}


class ARTJoint(ART):
    """ART with one reward model fitted on the teacher's and the student's data together
    and no error model (paper appendix D): at each adaptation M is refitted (warm-started
    from the current M) on D_T (source rewards) and D_S (target rewards) at once; E stays
    exactly 0, so the teacher adapts to M alone. Metrics keep ART's names: `e_*` are the
    joint fit's losses on the joint data, `m_on_student_loss` the refitted M on D_S."""

    keeps_d_t = True

    def __init__(self, env, config: RunConfig, teacher: Teacher, source_params):
        super().__init__(env, config, teacher, source_params, name="art_joint")

    def error(self, mstate: ARTState, obs, action):
        return jnp.zeros(jnp.shape(action), jnp.float32)

    def fit_reward(self, mstate: ARTState):
        rm = self.config.reward_model
        data, valid = self.joint_samples(mstate)
        m_params, m = reward_model.fit(self.m_net, mstate.m_params, data, valid,
                                       mstate.e_key, rm, loss_weights=rm.m_loss,
                                       block=self.m_block)
        d_s = reward_model.buffer_samples(mstate.buffer)
        w = reward_model.buffer_valid(mstate.buffer).astype(jnp.float32)
        err = self._targets(d_s.reward) - reward_model.predict(
            self.m_net, m_params, d_s.obs, d_s.action, self.m_block)
        return mstate.replace(m_params=m_params), {
            "e_train_loss": m["train_loss"],
            "e_holdout_loss": m["holdout_loss"],
            "e_holdout_nonzero_loss": m["holdout_nonzero_loss"],
            "m_on_student_loss": jnp.sum(w * err**2) / jnp.maximum(w.sum(), 1.0),
        }
