"""The paper's transfer baselines (section 5.2), behind the method hooks of `methods.py`.

None of them is in the authors' released code; each follows its own paper, with the choices
those papers leave open written down here and in `config.py`:

- `finetune`: the student starts from the source teacher's actor and critic, no advice.
- `kickstarting` (Schmitt et al. 2018): PPO loss + lambda_k(t) * H(pi_T, pi_S) on the
  student's states, lambda_k on a fixed schedule (`KickstartConfig`).
- `distill_reward` (Czarnecki et al. 2019): potential-based shaping with the teacher's critic,
  its scale normalised (`DistillConfig`).
- `iaa` (Campbell et al. 2023): decaying advice gated per state by the gap between the
  teacher's critic and a copy of it fine-tuned on the student's returns; advised steps carry
  the importance ratio pi_S / pi_T (`IAAConfig`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from artjax import ppo
from artjax.config import ConfigError, RunConfig
from artjax.methods.base import FixedTeacher, NoAdvice, Teacher
from artjax.nn.networks import ActorCritic


def _check_same_network(config: RunConfig, teacher: Teacher, method: str) -> None:
    if teacher.network.cfg != config.ppo.network:
        raise ConfigError(
            f"ppo.network: {method} starts the student from the teacher's weights, so the "
            f"student's network must be the teacher's ({teacher.network.cfg}); got "
            f"{config.ppo.network}. Use the teacher's preset network or another teacher."
        )


class Finetune(NoAdvice):
    """The student's initial actor and critic are the source teacher's; then plain PPO on the
    target task (a fresh optimiser state and KL coefficient)."""

    def __init__(self, env, config: RunConfig, teacher: Teacher):
        _check_same_network(config, teacher, "finetune")
        self.name = "finetune"
        self.teacher = teacher

    def init_student(self, params):
        same = jax.tree.structure(params) == jax.tree.structure(self.teacher.params) and all(
            a.shape == b.shape for a, b in zip(jax.tree.leaves(params),
                                               jax.tree.leaves(self.teacher.params),
                                               strict=False)
        )
        if not same:
            raise ConfigError("finetune: the teacher's parameters do not fit the student's "
                              "network (different observation or action shapes)")
        return jax.tree.map(lambda t, p: jnp.asarray(t, p.dtype), self.teacher.params, params)


class Kickstarting(NoAdvice):
    """Kickstarting: the student's PPO loss plus lambda_k(t) times the cross-entropy from the
    teacher's policy to the student's, H(pi_T, pi_S) = -sum_a pi_T(a|s) log pi_S(a|s), on the
    student's own minibatch states. The student acts alone; the extra term is compiled only
    into the updates before lambda_k reaches 0 (`teaching_steps`)."""

    metric_names = ("kick_lambda", "kick_ce")

    def __init__(self, env, config: RunConfig, teacher: Teacher):
        self.name = "kickstarting"
        self.teacher = teacher
        self.config = config

    def teaching_steps(self, config: RunConfig) -> int:
        k = config.kickstart
        if k.schedule == "linear":
            return k.steps or config.advice.cutoff
        return config.advice.cutoff

    def lambda_k(self, t):
        """lambda_k at student env step `t`: linear from lambda_0 to 0 at `steps`, or
        exponential halving every `steps` until the cut-off (`steps` 0: advice.cutoff)."""
        k, cutoff = self.config.kickstart, self.config.advice.cutoff
        t = jnp.asarray(t, jnp.float32)
        steps = jnp.float32(k.steps or cutoff)
        if k.schedule == "linear":
            lam = k.lambda_0 * jnp.maximum(0.0, 1.0 - t / steps)
        else:
            lam = jnp.where(t < cutoff, k.lambda_0 * jnp.exp2(-t / steps), 0.0)
        return lam.astype(jnp.float32)

    def extra_loss(self, mstate, env_steps):
        lam = self.lambda_k(env_steps)
        net, t_params = self.teacher.network, self.teacher.params

        def loss(params, batch, logits):
            t_logits, _ = net.apply(t_params, batch.obs, batch.mask)
            p_t = jax.nn.softmax(t_logits)
            ce = -jnp.sum(p_t * jax.nn.log_softmax(logits), axis=-1).mean()
            return lam * ce, {"kick_ce": ce, "kick_lambda": lam}

        return loss

    def empty_extra_metrics(self):
        return {"kick_ce": jnp.float32(jnp.nan), "kick_lambda": jnp.float32(0.0)}


@struct.dataclass
class DistillState:
    scale: jax.Array  # c: Phi = c * V_T


class DistillReward(NoAdvice):
    """Distillation reward: the student learns from r + gamma * Phi(s') - Phi(s) with
    Phi = c * V_T. At a termination Phi(s') = 0; at a truncation s' is the episode's final
    observation (the shaping continues past the clock, as the value bootstrap does). The
    shaping telescopes along an episode to gamma^T Phi(s_T) - Phi(s_0): potential-based, so
    it changes how fast the student learns, not what is optimal. Reported returns are the
    env's own (unshaped) episode returns."""

    metric_names = ("distill_scale",)

    def __init__(self, env, config: RunConfig, teacher: Teacher):
        self.name = "distill_reward"
        self.env = env
        self.teacher = teacher
        self.config = config

    def _value(self, obs):
        return self.teacher.network.apply(self.teacher.params, obs, method=ActorCritic.value)

    def init(self, key, env_params) -> DistillState:
        """c from the RMS of V_T over states the teacher visits in the student's env."""
        env, d = self.env, self.config.distill
        n = self.config.ppo.num_envs
        k_reset, k_roll = jax.random.split(key)
        obs, st = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n),
                                                         env_params)
        mask = jax.vmap(env.action_mask, in_axes=(0, None))(st, env_params)

        def policy(o, m):
            return self.teacher.network.apply(self.teacher.params, o, m)[0]

        _, traj = ppo.rollout(env, env_params, policy, self._value, st, obs, mask, k_roll,
                              max(1, -(-d.samples // n)))
        rms = jnp.sqrt(jnp.mean(jnp.square(traj.value)))
        return DistillState(scale=jnp.float32(d.scale) / jnp.maximum(rms, 1e-8))

    def potential(self, mstate: DistillState, obs):
        return mstate.scale * self._value(obs)

    def shaping(self, mstate: DistillState, obs, final_obs, terminated):
        """gamma * Phi(s') - Phi(s) with Phi(terminal) = 0."""
        gamma = self.config.ppo.gamma
        phi_next = jnp.where(terminated, 0.0, self.potential(mstate, final_obs))
        return gamma * phi_next - self.potential(mstate, obs)

    def student_reward_fn(self, mstate: DistillState):
        def fn(reward, obs, action, next_obs, info):
            return reward + self.shaping(mstate, obs, info["final_obs"], info["terminated"])

        return fn

    def state_metrics(self, mstate: DistillState):
        return {"distill_scale": mstate.scale}


@struct.dataclass
class IAAState:
    v_params: Any  # V_tgt: a copy of the teacher's actor-critic; only its critic is trained
    opt_state: Any
    gate_open: jax.Array  # fraction of the last recorded batch's states with the gate open
    value_loss: jax.Array  # V_tgt's mean squared error on that batch before its fit
    key: jax.Array  # V_tgt's minibatch shuffling


class IAA(FixedTeacher):
    """Introspective Action Advising: decaying advice (under `advice`), given in a state
    only where the teacher's source value V_src(s) and its target-value estimate V_tgt(s)
    agree within `iaa.tau`. V_tgt starts as the teacher's critic (so at first the gate is
    open everywhere, as the non-adaptive teacher) and after every advising update is fitted
    to the student's lambda-returns of that batch, bootstrapped with V_tgt itself (at a
    truncation with V_tgt of the last state observed, one step short of the final
    observation, which the batch does not keep). The actor is frozen: Adam on the critic's
    loss moves no actor weight (their gradients are exactly 0)."""

    log_prob = "teacher"
    records = True
    record_window = "advice"
    metric_names = ("iaa_gate_open", "iaa_value_loss")

    def __init__(self, env, config: RunConfig, teacher: Teacher):
        super().__init__("iaa", teacher)
        self.config = config
        c = config.iaa
        self.optimizer = optax.chain(optax.clip_by_global_norm(config.ppo.grad_clip),
                                     optax.adam(c.lr))

    def _v(self, params, obs):
        return self.teacher.network.apply(params, obs, method=ActorCritic.value)

    def init(self, key, env_params) -> IAAState:
        p = self.teacher.params
        return IAAState(v_params=p, opt_state=self.optimizer.init(p),
                        gate_open=jnp.float32(1.0), value_loss=jnp.float32(jnp.nan), key=key)

    def value_gap(self, mstate: IAAState, obs):
        return jnp.abs(self._v(mstate.v_params, obs) - self._v(self.teacher.params, obs))

    def advice_gate(self, mstate: IAAState, obs):
        return self.value_gap(mstate, obs) <= self.config.iaa.tau

    def record(self, mstate: IAAState, traj: ppo.Transition, last_obs) -> IAAState:
        """Fit V_tgt to the batch's lambda-returns (`iaa.epochs` shuffled minibatch passes)."""
        cfg = self.config.ppo
        t, n = traj.reward.shape
        flat_obs = traj.obs.reshape((t * n, *traj.obs.shape[2:]))
        values = self._v(mstate.v_params, flat_obs).reshape(t, n)
        _, returns = ppo.gae(traj.reward, values, traj.terminated, traj.truncated, values,
                             self._v(mstate.v_params, last_obs), cfg.gamma, cfg.gae_lambda)
        returns = jax.lax.stop_gradient(returns.reshape(-1))
        gap = jnp.abs(values.reshape(-1) - self._v(self.teacher.params, flat_obs))
        gate_open = jnp.mean(gap <= self.config.iaa.tau)
        value_loss = jnp.mean(jnp.square(values.reshape(-1) - returns))

        def loss(params, obs, target):
            return jnp.mean(jnp.square(self._v(params, obs) - target))

        grad = jax.grad(loss)

        def step(carry, mb):
            params, opt_state = carry
            updates, opt_state = self.optimizer.update(grad(params, *mb), opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        def epoch(carry, k):
            perm = jax.random.permutation(k, t * n)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size,
                                           *x.shape[1:])),
                (flat_obs, returns),
            )
            return jax.lax.scan(step, carry, mbs)[0], None

        key, k_epochs = jax.random.split(mstate.key)
        (v_params, opt_state), _ = jax.lax.scan(
            epoch, (mstate.v_params, mstate.opt_state),
            jax.random.split(k_epochs, self.config.iaa.epochs),
        )
        return mstate.replace(v_params=v_params, opt_state=opt_state, gate_open=gate_open,
                              value_loss=value_loss, key=key)

    def state_metrics(self, mstate: IAAState):
        return {"iaa_gate_open": mstate.gate_open, "iaa_value_loss": mstate.value_loss}


BASELINES = {
    "finetune": Finetune,
    "kickstarting": Kickstarting,
    "distill_reward": DistillReward,
    "iaa": IAA,
}
