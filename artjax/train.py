"""The jitted-function API: `make_train(env, config)` -> `train(key) -> (state, metrics)`.

`train` is pure, so `jax.jit(jax.vmap(train))(keys)` trains several seeds at once, and
`jax.vmap(train)(keys, stacked_params)` is a reward sweep. It is built from `init(key)` and
`run_chunk(state) -> (state, metrics)` (a `lax.scan` over `chunk_updates` updates), which the
runner calls between its host-side work (progress, files, checkpoints). Metrics are stacked
per update by the scan and leave the device once per chunk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from artjax import ppo
from artjax.config import RunConfig
from artjax.networks import ActorCritic

# Per-update metrics written by the runner, in this order.
METRIC_NAMES = (
    "env_steps", "return_mean", "episode_length_mean", "episodes", "total_loss", "policy_loss",
    "vf_loss", "kl", "kl_coeff", "entropy", "clip_fraction", "grad_norm", "lr", "entropy_coef",
)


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


@dataclass(frozen=True)
class Trainer:
    """The pieces of one training run; every function is pure and vmappable over seeds."""

    env: Any
    config: RunConfig
    network: ActorCritic
    optimizer: Any

    @property
    def num_chunks(self) -> int:
        return self.config.num_chunks

    @property
    def total_updates(self) -> int:
        """Updates actually run: total_steps rounded up to whole chunks."""
        return self.config.num_chunks * self.config.chunk_updates

    def init(self, key: jax.Array, env_params=None) -> TrainState:
        env_params = self.env.default_params if env_params is None else env_params
        cfg = self.config.ppo
        k_net, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, None))(
            jax.random.split(k_env, cfg.num_envs), env_params
        )
        mask = jax.vmap(self.env.action_mask, in_axes=(0, None))(env_state, env_params)
        params = self.network.init(k_net, obs[:1], mask[:1])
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
        )

    def update(self, state: TrainState, env_params=None):
        """One PPO iteration: collect a batch, update, adapt the KL coefficient."""
        env_params = self.env.default_params if env_params is None else env_params
        cfg = self.config.ppo
        net = self.network
        key, k_roll, k_upd = jax.random.split(state.key, 3)

        def policy(obs, mask):
            return net.apply(state.params, obs, mask)

        def value_fn(obs):
            return net.apply(state.params, obs, method=ActorCritic.value)

        (env_state, obs, mask), traj = ppo.rollout(
            self.env, env_params, policy, value_fn, state.env_state, state.obs, state.mask,
            k_roll, cfg.rollout_length,
        )
        batch = ppo.make_batch(traj, value_fn(obs), cfg)
        entropy_coef = ppo.piecewise(cfg.entropy_schedule, cfg.entropy_coef, state.env_steps)
        params, opt_state, m = ppo.ppo_update(
            state.params, state.opt_state, self.optimizer, net.apply, batch, k_upd, cfg,
            state.kl_coeff, entropy_coef,
        )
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
            "entropy_coef": entropy_coef,
            **m,
        }
        new_state = state.replace(
            params=params, opt_state=opt_state, env_state=env_state, obs=obs, mask=mask,
            key=key, kl_coeff=ppo.adapt_kl_coeff(state.kl_coeff, m["kl"], cfg),
            update=state.update + 1, env_steps=env_steps,
        )
        return new_state, {k: metrics[k] for k in METRIC_NAMES}

    def run_chunk(self, state: TrainState, env_params=None):
        """`chunk_updates` updates in one `lax.scan`; metrics stacked per update."""

        def body(s, _):
            return self.update(s, env_params)

        return jax.lax.scan(body, state, None, length=self.config.chunk_updates)

    def train(self, key: jax.Array, env_params=None):
        """The whole run as one pure function: `(final_state, metrics)` with metrics of
        shape (total_updates,) each (chunks of scans, flattened)."""
        state = self.init(key, env_params)

        def chunk(s, _):
            return self.run_chunk(s, env_params)

        state, metrics = jax.lax.scan(chunk, state, None, length=self.num_chunks)
        return state, jax.tree.map(lambda m: m.reshape((-1, *m.shape[2:])), metrics)

    __call__ = train


def make_network(env, config: RunConfig) -> ActorCritic:
    return ActorCritic(config.ppo.network, env.num_actions, len(env.observation_shape))


def make_train(env, config: RunConfig) -> Trainer:
    """Build the trainer of `config` for `env` (validate the config first)."""
    return Trainer(
        env=env, config=config, network=make_network(env, config),
        optimizer=ppo.make_optimizer(config.ppo),
    )
