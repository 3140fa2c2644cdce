"""The authors' shipped networks: their reward models' forward against the JSON's test
vectors, their policies as trainable teachers with `make_sampler`'s logits."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs
from artjax import authors_files, ppo, presets, reward_model
from artjax import config as C
from artjax.nn.authors import authors_reward_model
from artjax.paper import authors_teachers
from artjax.run import teachers

MODELS = ("usar_wgt10-15", "usar10", "usar10_1", "pacman")  # skiing's reads stacked frames


def _need(kind, name):
    if name not in authors_files.names(kind):
        pytest.skip(f"the authors' {name} is not in {authors_files.default_dir(kind)} "
                    f"(set {authors_files.ENV_VARS[kind]})")


@pytest.mark.parametrize("name", MODELS)
def test_a_shipped_reward_model_gives_its_test_vectors(name):
    _need(authors_files.REWARD_MODELS, name)
    spec, _ = authors_files.load(name, authors_files.REWARD_MODELS)
    obs_rank = 1 if spec["env"] == "pacman" else 3
    net, params, _ = authors_reward_model(name, obs_rank)
    tv = spec["test_vectors"]
    obs = np.asarray(tv["obs"], np.float32)
    obs = obs.reshape(len(obs), -1) if obs_rank == 1 else obs
    want = np.asarray(tv["output"], np.float64)
    got = np.asarray(jax.jit(net.apply)(params, jnp.asarray(obs),
                                        jnp.asarray(tv["action"], jnp.int32)))
    # the JSON's tolerance: within 1e-4 relative or 1e-5 absolute
    assert np.all(np.abs(got - want) <= 1e-5 + 1e-4 * np.abs(want)), (got, want)
    # leading batch dims as our RewardNet takes them
    two = jax.jit(net.apply)(params, jnp.asarray(np.stack([obs, obs])),
                             jnp.asarray(np.stack([tv["action"]] * 2), jnp.int32))
    np.testing.assert_allclose(two[1], got, rtol=1e-6)
    # in blocks (`reward_model.predict`, how ART scores D_T and D_S with it): the test
    # vectors again, within the JSON's tolerance (the convolutions' rounding follows the
    # batch size), in their order
    many = jnp.asarray(np.concatenate([obs] * 3))
    actions = jnp.asarray(np.concatenate([tv["action"]] * 3), jnp.int32)
    blocked = np.asarray(jax.jit(lambda o, a: reward_model.predict(net, params, o, a,
                                                                   block=5))(many, actions))
    want3 = np.concatenate([want] * 3)
    assert np.all(np.abs(blocked - want3) <= 1e-5 + 1e-4 * np.abs(want3)), (blocked, want3)


@struct.dataclass
class Learner:
    params: dict
    opt_state: dict
    env_state: dict
    obs: jax.Array
    mask: jax.Array
    kl_coeff: jax.Array


@pytest.mark.parametrize("env_name,name", [("navigation", "bidirection_tl"),
                                           ("pacman", "pacman_chaser")])
def test_a_shipped_policy_is_a_teacher_with_make_samplers_logits_that_trains(env_name, name):
    _need(authors_files.TEACHERS, name)
    env = envs.make(env_name)
    p = env.default_params
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), 8), p)
    mask = jax.vmap(env.action_mask, in_axes=(0, None))(state, p)
    teacher = teachers.load_teacher(authors_files.PREFIX + name)
    assert teacher.task == authors_files.TEACHER_TASKS[name]
    assert teacher.run_dir == authors_files.PREFIX + name
    logits, value = jax.jit(teacher.network.apply)(teacher.params, obs, mask)
    ref_logits, ref_value = authors_teachers.make_policy(*authors_teachers.load(name))(obs, mask)
    legal = np.asarray(mask)
    np.testing.assert_allclose(np.where(legal, logits, 0), np.where(legal, ref_logits, 0),
                               atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(value, ref_value, atol=1e-4, rtol=1e-4)
    # one PPO iteration of the shipped network: finite, and it moves the parameters
    cfg = replace(presets.preset(env_name).ppo, num_envs=8, rollout_length=16,
                  minibatch_size=64, num_epochs=1)
    opt = ppo.make_optimizer(cfg)
    learner = Learner(teacher.params, opt.init(teacher.params), state, obs, mask,
                      jnp.float32(cfg.kl_coeff))
    step = jax.jit(lambda ln, k1, k2: ppo.iteration(env, p, teacher.network, opt, cfg, ln,
                                                    jnp.int32(0), k1, k2))
    new, _, _, m = step(learner, jax.random.key(1), jax.random.key(2))
    assert np.isfinite(float(m["total_loss"]))
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new.params, teacher.params)
    assert max(jax.tree.leaves(moved)) > 0


def test_an_unknown_or_foreign_shipped_teacher_is_refused_before_anything_runs():
    _need(authors_files.TEACHERS, "bidirection_tl")
    base = replace(presets.preset("navigation"), method="non_adaptive")
    with pytest.raises(C.ConfigError, match="teacher: no shipped policy 'nope'.*known: "):
        C.validate(replace(base, teacher="authors:nope"))
    with pytest.raises(C.ConfigError, match="'14room_ignore_rubble' is a usar policy"):
        C.validate(replace(base, teacher="authors:14room_ignore_rubble"))
    C.validate(replace(base, teacher="authors:bidirection_tl"))
    with pytest.raises(C.ConfigError, match="reward_model.pretrained: no shipped reward model"):
        C.validate(replace(base, reward_model=replace(base.reward_model, pretrained="nope")))
