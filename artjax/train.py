"""The jitted-function API: `make_train(env, config)` -> `train(key) -> (state, metrics)`.

`train` is pure, so `jax.jit(jax.vmap(train))(keys)` trains several seeds at once, and
`jax.vmap(train)(keys, stacked_params)` is a reward sweep. It is built from `init(key)` and
`run_chunk(state, plan) -> (state, metrics)` (scans over the updates of one chunk), which the
runner calls between its host-side work (progress, files, checkpoints). Metrics are stacked
per update by the scans and leave the device once per chunk.

The teaching schedule is static: which updates advise (before the cut-off), keep the
student's data (up to the last adaptation) and adapt the teacher (the ART window) is known
from the config alone. Each chunk therefore has a static *plan*, a tuple of segments
`(UpdateFlags, count)`, each a `lax.scan` of identical updates: collect, adapt, collect, ...
as nested scans, never a `lax.cond` around the adaptation (under `vmap` both branches run).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from artjax import ppo
from artjax.advising import advice_prob, mix_actions
from artjax.config import RunConfig
from artjax.methods import NoAdvice, make_method
from artjax.nn.networks import ActorCritic

# Per-update metrics written by the runner, in this order.
METRIC_NAMES = (
    "env_steps", "return_mean", "episode_length_mean", "episodes", "total_loss", "policy_loss",
    "vf_loss", "kl", "kl_coeff", "entropy", "clip_fraction", "grad_norm", "lr", "entropy_coef",
)
ADVICE_METRICS = ("advice_prob", "advised_fraction")


class UpdateFlags(NamedTuple):
    """What one student update does besides PPO (static: part of the compiled program)."""

    advise: bool = False  # the teacher acts: advice mixed in, or an extra loss (kickstarting)
    record: bool = False  # the method uses the batch (ART: D_S; IAA: fits V_tgt)
    adapt: bool = False  # after the update, the teacher adapts


PLAIN = UpdateFlags()
Plan = tuple  # ((UpdateFlags, count), ...): the segments of one chunk


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    env_state: Any
    obs: jax.Array
    mask: jax.Array
    key: jax.Array  # raw uint32 key (checkpointable as a plain array)
    kl_coeff: jax.Array
    update: jax.Array  # updates done
    env_steps: jax.Array  # student env steps taken
    method_state: Any = None  # the teaching method's per-seed state ({} when stateless)


@dataclass(frozen=True)
class Trainer:
    """The pieces of one training run; every function is pure and vmappable over seeds."""

    env: Any
    config: RunConfig
    network: ActorCritic
    optimizer: Any
    method: Any = NoAdvice()

    @property
    def num_chunks(self) -> int:
        return self.config.num_chunks

    @property
    def total_updates(self) -> int:
        """Updates actually run: total_steps rounded up to whole chunks."""
        return self.config.num_chunks * self.config.chunk_updates

    @property
    def metric_names(self) -> tuple[str, ...]:
        extra = ADVICE_METRICS if self.method.advises else ()
        return METRIC_NAMES + extra + tuple(self.method.metric_names)

    # --- the static schedule ------------------------------------------------------------
    def flags(self, update: int) -> UpdateFlags:
        """The flags of update `update` (1-based): its batch covers student steps
        [(update - 1) B, update B)."""
        m, cfg = self.method, self.config
        b = cfg.ppo.batch_size
        advise = (update - 1) * b < m.teaching_steps(cfg)
        adapt_at = self.adaptation_updates()
        if m.record_window == "advice":
            record = m.records and advise
        else:
            record = m.records and bool(adapt_at) and update <= max(adapt_at)
        return UpdateFlags(advise=advise, record=record, adapt=update in adapt_at)

    def adaptation_updates(self) -> tuple[int, ...]:
        """Updates after which the teacher adapts. As the authors' inner loop: an update
        whose step count t exceeds the last trigger by more than ILTF resets the trigger, and
        adapts if TTST < t < TTST + window (so USAR, batch 8192: 106k, 115k, 123k)."""
        return self._adaptation_updates

    @cached_property
    def _adaptation_updates(self) -> tuple[int, ...]:
        # Computed once: `flags` asks for it for every update of every chunk plan.
        if not self.method.adapts:
            return ()
        a, b = self.config.adapt, self.config.ppo.batch_size
        out, last = [], 0
        for u in range(1, self.total_updates + 1):
            t = u * b
            if t - last > a.every:
                last = t
                if a.start < t < a.start + a.window:
                    out.append(u)
        return tuple(out)

    def chunk_plan(self, chunk: int) -> Plan:
        """The segments of chunk `chunk` (0-based): runs of updates with equal flags."""
        n = self.config.chunk_updates
        plan: list[list] = []
        for u in range(chunk * n + 1, (chunk + 1) * n + 1):
            f = self.flags(u)
            if plan and plan[-1][0] == f:
                plan[-1][1] += 1
            else:
                plan.append([f, 1])
        return tuple((f, c) for f, c in plan)

    # --- the run --------------------------------------------------------------------------
    def init(self, key: jax.Array, env_params=None) -> TrainState:
        env_params = self.env.default_params if env_params is None else env_params
        cfg = self.config.ppo
        k_net, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, None))(
            jax.random.split(k_env, cfg.num_envs), env_params
        )
        mask = jax.vmap(self.env.action_mask, in_axes=(0, None))(env_state, env_params)
        params = self.method.init_student(self.network.init(k_net, obs[:1], mask[:1]))
        # The method's key is derived apart, so the student's stream is the same under
        # every method.
        method_state = self.method.init(jax.random.fold_in(key, 7), env_params)
        return TrainState(
            params=params,
            opt_state=self.optimizer.init(params),
            env_state=env_state,
            obs=obs,
            mask=mask,
            key=k_run,
            kl_coeff=jnp.float32(cfg.kl_coeff),
            update=jnp.int32(0),
            env_steps=jnp.int32(0),
            method_state=method_state,
        )

    def update(self, state: TrainState, env_params=None, flags: UpdateFlags = PLAIN):
        """One PPO iteration: collect a batch (with advice), update, adapt the KL
        coefficient; then, where the schedule says, the teacher adapts."""
        env_params = self.env.default_params if env_params is None else env_params
        cfg = self.config.ppo
        net = self.network
        method = self.method
        key, k_roll, k_upd = jax.random.split(state.key, 3)
        mstate = state.method_state

        action_fn = extra_loss = None
        if flags.advise and method.advises:
            advice_cfg = self.config.advice

            def action_fn(k, obs, mask, logits, sampled, step):
                p = advice_prob(advice_cfg, state.env_steps + step * cfg.num_envs)
                t_logits = method.teacher_logits(mstate, obs, mask)
                adv = mix_actions(k, p, logits, sampled, t_logits, advice_cfg,
                                  gate=method.advice_gate(mstate, obs),
                                  log_prob=method.log_prob)
                return adv.action, adv.log_prob, adv.advised

        if flags.advise:
            extra_loss = method.extra_loss(mstate, state.env_steps)
        learner, traj, last_obs, m = ppo.iteration(
            self.env, env_params, net, self.optimizer, cfg, state, state.env_steps, k_roll,
            k_upd, action_fn=action_fn, reward_fn=method.student_reward_fn(mstate),
            extra_loss=extra_loss,
        )
        if extra_loss is None:
            m = {**method.empty_extra_metrics(), **m}
        if flags.record:
            mstate = method.record(mstate, traj, last_obs)
        if flags.adapt:
            k_adapt = jax.random.fold_in(key, 11)
            mstate, adapt_metrics = method.adapt(mstate, k_adapt, env_params)
        else:
            adapt_metrics = method.empty_adapt_metrics()
        env_steps = state.env_steps + cfg.batch_size
        episodes = traj.episode_done.sum()
        denom = jnp.maximum(episodes, 1)
        nan = jnp.float32(jnp.nan)
        metrics = {
            "env_steps": env_steps,
            "return_mean": jnp.where(episodes > 0, traj.episode_return.sum() / denom, nan),
            "episode_length_mean": jnp.where(
                episodes > 0, traj.episode_length.sum() / denom, nan
            ),
            "episodes": episodes,
            "kl_coeff": state.kl_coeff,
            "lr": ppo.piecewise(cfg.lr_schedule, cfg.lr, state.env_steps),
            **m,
            **adapt_metrics,
            **method.state_metrics(mstate),
        }
        if method.advises:
            metrics["advice_prob"] = (
                advice_prob(self.config.advice, state.env_steps) if flags.advise
                else jnp.float32(0.0)
            )
            metrics["advised_fraction"] = traj.advised.mean(dtype=jnp.float32)
        new_state = learner.replace(
            key=key, update=state.update + 1, env_steps=env_steps, method_state=mstate,
        )
        return new_state, {k: metrics[k] for k in self.metric_names}

    def run_chunk(self, state: TrainState, env_params=None, plan: Plan | None = None):
        """One chunk: a `lax.scan` per segment of `plan` (default: chunk 0's plan, which is
        every chunk's plan for a method without a schedule); metrics stacked per update."""
        plan = self.chunk_plan(0) if plan is None else plan
        outs = []
        for flags, count in plan:

            def body(s, _, flags=flags):
                return self.update(s, env_params, flags)

            state, m = jax.lax.scan(body, state, None, length=count)
            outs.append(m)
        return state, jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *outs)

    def plans(self) -> list[tuple[Plan, int]]:
        """The run's chunk plans grouped into runs of equal consecutive plans:
        `[(plan, number_of_chunks), ...]`."""
        groups: list[list] = []
        for c in range(self.num_chunks):
            p = self.chunk_plan(c)
            if groups and groups[-1][0] == p:
                groups[-1][1] += 1
            else:
                groups.append([p, 1])
        return [(p, n) for p, n in groups]

    def train(self, key: jax.Array, env_params=None):
        """The whole run as one pure function: `(final_state, metrics)` with metrics of
        shape (total_updates,) each (scans of chunks, flattened)."""
        state = self.init(key, env_params)
        outs = []
        for plan, count in self.plans():

            def chunk(s, _, plan=plan):
                return self.run_chunk(s, env_params, plan)

            state, m = jax.lax.scan(chunk, state, None, length=count)
            outs.append(jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), m))
        return state, jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *outs)

    __call__ = train


def make_network(env, config: RunConfig) -> ActorCritic:
    return ActorCritic(config.ppo.network, env.num_actions, len(env.observation_shape))


def make_train(env, config: RunConfig, teacher=None) -> Trainer:
    """Build the trainer of `config` for `env` (validate the config first). Advising
    methods need a `teacher` (`artjax.run.teachers.load_teacher`)."""
    source = env.task(teacher.task) if teacher is not None else None
    return Trainer(
        env=env, config=config, network=make_network(env, config),
        optimizer=ppo.make_optimizer(config.ppo),
        method=make_method(env, config, teacher, source),
    )
