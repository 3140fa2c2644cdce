"""ALE Skiing: the RAM map on the real emulator, events, the host bridge and its faults.

Most tests share one env (one pool of 2 worker processes); the fault tests make their own
small pools, since a failed pool is closed. Rollouts are jitted `lax.scan`s, as in training.
"""

import functools
import os
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("ale_py")

import envs  # noqa: E402
from envs import ale_pool  # noqa: E402
from envs import skiing as sk  # noqa: E402

NOOP, RIGHT, LEFT = 0, 1, 2
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def env():
    e = envs.make("skiing")
    yield e
    e.close()


def steering(obs):
    """Aim at the next gate: turn toward an orientation proportional to the gate's dx."""
    orientation = obs[..., 1] * 8 + 8
    dx = obs[..., 4] * sk.DX_SCALE
    target = 8 + jnp.clip(dx / 4, -3, 3)
    return jnp.where(
        orientation < target - 0.5, RIGHT, jnp.where(orientation > target + 0.5, LEFT, NOOP)
    ).astype(jnp.int32)


def noop(obs):
    return jnp.zeros(obs.shape[:-1], jnp.int32)


@functools.cache
def _player(env, num_envs, num_steps, policy, auto_reset):
    """Jitted `reset(key, params)` and `play(key, obs, state, params) -> ((obs, state),
    trajectory)`, compiled once per configuration: tests that share sizes share the compile.
    `play` only reads the pool handle from the state, so it also steps other envs' states."""
    move = env.step if auto_reset else env.transition

    def body(params, carry, k):
        obs, state = carry
        obs, state, r, te, tr, info = jax.vmap(move, in_axes=(0, 0, 0, None))(
            jax.random.split(k, num_envs), state, policy(obs), params
        )
        out = dict(info=info, reward=r, obs=obs, ram=state.ram, terminated=te, truncated=tr)
        return (obs, state), out

    @jax.jit
    def reset(key, params):
        return jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

    @jax.jit
    def play(key, obs, state, params):
        keys = jax.random.split(key, num_steps)
        return jax.lax.scan(functools.partial(body, params), (obs, state), keys)

    return reset, play


def rollout(env, params, key, num_envs=4, num_steps=300, policy=steering, auto_reset=True):
    """A scan of `policy` from a reset; numpy (T, N, ...) info, reward, obs, ram."""
    reset, play = _player(env, num_envs, num_steps, policy, auto_reset)
    k0, k1 = jax.random.split(key)
    obs, state = reset(k0, params)
    return jax.tree.map(np.asarray, play(k1, obs, state, params)[1])


def bcd(b):
    b = np.asarray(b).astype(int)
    return (b >> 4) * 10 + (b & 15)


# --- the RAM map, on the emulator itself -------------------------------------------------
@pytest.mark.timeout(30)
def test_ram_map_on_the_emulator():
    ale_py = ale_pool.require_ale()
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(ale_py.roms.get_rom_path("skiing"))
    acts = ale.getMinimalActionSet()
    assert [a.name for a in acts] == list(sk.ACTION_NAMES)
    r = ale.getRAM()
    assert r[sk.RAM_PLAYER_X] == 76 and r[sk.RAM_FLAGS] & 15 == 8 and r[sk.RAM_GATES_LEFT] == 0x20
    assert set(r[70:78].tolist()) <= {sk.FLAG, sk.MOGUL, sk.TREE}

    def clock(r):
        m, s, c = bcd(r[list(sk.RAM_CLOCK)])
        return 6000 * m + 100 * s + c

    start = ale.cloneState()
    for action, end in ((RIGHT, 15), (LEFT, 0)):  # orientation saturates at 15 / 0
        ale.restoreState(start)
        x0, c0, total = int(ale.getRAM()[sk.RAM_PLAYER_X]), clock(ale.getRAM()), 0
        for _ in range(25 * 4):
            total += ale.act(acts[action])
        r = ale.getRAM()
        assert r[sk.RAM_FLAGS] & 15 == end
        assert (int(r[sk.RAM_PLAYER_X]) - x0) * (1 if action == RIGHT else -1) > 10
        assert clock(r) - c0 == -total  # native reward = -(clock increase), BCD
    # Straight down from the start: speed rises to 224; a tree at x 152 is never hit.
    ale.restoreState(start)
    for _ in range(40 * 4):
        ale.act(acts[NOOP])
    assert ale.getRAM()[sk.RAM_SPEED] == 224 and not ale.getRAM()[sk.RAM_FLAGS] & 0x40
    # Steering the full course: the gate counter decreases on passes only, the game-over
    # byte is ALE's terminal flag, and the course end adds 500 cs per gate never passed.
    ale.restoreState(start)
    env_like = jax.jit(lambda ram: steering(sk.observe_ram(ram)))
    passes, steps = 0, 0
    while not ale.game_over() and steps < 1500:
        before = bcd(ale.getRAM()[sk.RAM_GATES_LEFT])
        a = int(env_like(jnp.asarray(ale.getRAM())))
        for _ in range(4):
            ale.act(acts[a])
        passes += before - bcd(ale.getRAM()[sk.RAM_GATES_LEFT])
        steps += 1
        assert (ale.getRAM()[sk.RAM_GAME_OVER] == 0xFF) == ale.game_over()
    assert ale.game_over() and passes == 20 and steps < 700


def test_observation_features_of_a_hand_built_ram():
    ram = np.zeros(128, np.uint8)
    ram[sk.RAM_PLAYER_X] = 76
    ram[sk.RAM_FLAGS] = 8 | 0x40
    ram[sk.RAM_SPEED] = 224
    ram[sk.RAM_GATES_LEFT] = 0x15
    # x, type, y: a gate behind the player (ignored), the next gate, a tree, a far mogul.
    objs = [(41, sk.FLAG, 150), (60, sk.FLAG, 100), (90, sk.TREE, 120), (20, sk.MOGUL, 10)]
    for i, (x, t, y) in enumerate(objs):
        ram[62 + i], ram[70 + i], ram[86 + i] = x, t, y
    obs = np.asarray(jax.jit(sk.observe_ram)(jnp.asarray(ram)))
    assert obs.dtype == np.float32 and obs.shape == (len(sk.OBS_NAMES),)
    px = 76 + sk.PLAYER_CX
    expected = [
        (px - sk.X_CENTRE) / sk.X_SCALE, 0.0, 1.0, 1.0,
        (60 + sk.GATE_CX - px) / sk.DX_SCALE, (sk.Y_PLAYER - 100) / sk.Y_PLAYER,
        (90 + sk.TREE_CX - px) / sk.DX_SCALE, (sk.Y_PLAYER - 120) / sk.Y_PLAYER,
        15 / 20,
    ]
    np.testing.assert_allclose(obs, expected, atol=1e-6)


def test_gates_resolved_follows_the_table_shift():
    def ram(xs, types, ys):
        r = np.zeros(128, np.uint8)
        r[62:70], r[70:78], r[86:94] = xs, types, ys
        return jnp.asarray(r)

    xs = np.array([10, 20, 30, 40, 50, 60, 70, 80])
    ty = np.array([85, 5, 2, 85, 85, 5, 2, 85])
    ys = np.array([240, 230, 168, 150, 120, 90, 60, 20])
    before = ram(xs, ty, ys)
    assert int(sk.gates_resolved(before, ram(xs, ty, ys + 4))) == 1  # the flag at 168 -> 172
    assert int(sk.gates_resolved(before, ram(xs, ty, ys + 1))) == 0
    # The oldest object left: everything moves down one entry, a new object arrives.
    shifted = ram(np.r_[xs[1:], 99], np.r_[ty[1:], 5], np.r_[ys[1:] + 4, 2])
    assert int(sk.gates_resolved(before, shifted)) == 1


# --- tasks and params --------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_tasks_and_params(env):
    assert env.num_actions == 3 and env.observation_shape == (9,)
    assert env.observation_dtype == jnp.float32 and not env.has_action_mask
    assert set(env.task_names()) == {"source", "target", "source_v4", "target_v4"}
    assert env.stat_names == ("gates_passed_fraction", "falls", "native_return")
    src, tgt = env.task("source"), env.task("target")
    np.testing.assert_array_equal(src.reward_weights, [10000, 0, -1000, 1])
    np.testing.assert_array_equal(tgt.reward_weights, [100000, 0, -1000, 1])
    assert int(tgt.num_gates) == 8 and int(tgt.max_steps) == 1500
    assert (int(tgt.frameskip_min), int(tgt.frameskip_max)) == (4, 4)
    assert float(tgt.sticky_prob) == pytest.approx(0.25)
    v4 = env.task("target_v4")
    assert (int(v4.frameskip_min), int(v4.frameskip_max), float(v4.sticky_prob)) == (2, 4, 0.0)
    with pytest.raises(ValueError, match="unknown Skiing events"):
        sk.skiing_params({"tree": -1})
    with pytest.raises(ValueError, match="max_frameskip"):
        sk.skiing_params({}, frameskip=(2, 6))
    with pytest.raises(ValueError, match="num_gates"):
        sk.skiing_params({}, num_gates=21)


# --- play ---------------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_scripted_steering_passes_most_gates_and_events_match_the_ram(env):
    out = rollout(env, env.task("target"), jax.random.key(0))
    info = out["info"]
    done = info["episode_done"]
    assert done.sum() >= 4  # every env finished an 8-gate episode
    fraction = info["gates_passed_fraction"][done]
    assert fraction.mean() >= 0.75, fraction
    # Per episode: passes counted from the events equal the RAM counter's decrease.
    remaining_at_end = np.rint(info["final_obs"][..., 8] * 20)[done]
    assert np.array_equal(np.rint(fraction * 8), 20 - remaining_at_end)
    ev = info["events"]
    for n in range(4):
        ends = np.flatnonzero(done[:, n])
        first = ends[0]
        assert ev[: first + 1, n, 0].sum() == np.rint(info["gates_passed_fraction"][first, n] * 8)
        passed_plus_missed = ev[: first + 1, n, 0].sum() + ev[: first + 1, n, 1].sum()
        assert passed_plus_missed == 8  # the episode ended at its 8th gate
    # Reward is events @ weights; time is ALE's native -6 / -7 centiseconds per step.
    w = np.asarray(env.task("target").reward_weights)
    np.testing.assert_allclose(out["reward"], ev @ w, rtol=1e-6)
    assert set(np.unique(ev[..., 3]).tolist()) <= {-7.0, -6.0}
    lengths = info["episode_length"][done]
    assert 150 < lengths.mean() < 400


@pytest.mark.timeout(60)
def test_straight_down_the_full_course_misses_gates_one_by_one(env):
    params = sk.skiing_params(sk.TARGET_WEIGHTS, num_gates=20, sticky_prob=0.0)
    out = rollout(env, params, jax.random.key(1), num_envs=1, num_steps=560,
                  policy=noop, auto_reset=False)
    ram, ev, te = out["ram"][:, 0], out["info"]["events"][:, 0], out["terminated"][:, 0]
    end = int(np.argmax(te))
    assert te[end] and ram[end, sk.RAM_GAME_OVER] == 0xFF and not te[:end].any()
    passed, missed = ev[: end + 1, 0].sum(), ev[: end + 1, 1].sum()
    assert passed == 20 - bcd(ram[end, sk.RAM_GATES_LEFT]) and 0 < passed < 20
    assert passed + missed == 20
    # Misses are found as the gates scroll past, one at a time, not only at the course end.
    assert ev[:end, 1].max() == 1 and ev[:end, 1].sum() >= missed - 1
    # The course end's lump (-500 cs per gate never passed) is not in `time`, but is in
    # ALE's native return.
    assert ev[: end + 1, 3].min() >= -7
    native = out["info"]["native_return"][end, 0]
    assert native == ev[: end + 1, 3].sum() - 500 * bcd(ram[end, sk.RAM_GATES_LEFT])


@pytest.mark.timeout(60)
def test_same_key_same_trajectories_other_key_other_ones(env):
    p = env.task("target")
    a = rollout(env, p, jax.random.key(3))
    b = rollout(env, p, jax.random.key(3))  # other emulators (slots), same trajectories
    c = rollout(env, p, jax.random.key(4))
    np.testing.assert_array_equal(a["ram"], b["ram"])
    np.testing.assert_array_equal(a["reward"], b["reward"])
    assert not np.array_equal(a["ram"], c["ram"])  # sticky actions differ


# --- the host bridge ----------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_one_host_call_per_step_under_nested_vmap_inside_scan(env):
    p = env.task("source")
    seeds, num_envs, steps = 2, 3, 25
    pool = env.pool

    def run(keys):
        def one_seed(key):
            k0, k1 = jax.random.split(key)
            obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, num_envs), p)

            def body(carry, k):
                obs, state = carry
                obs, state, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                    jax.random.split(k, num_envs), state, steering(obs), p
                )
                return (obs, state), None

            (obs, state), _ = jax.lax.scan(body, (obs, state), jax.random.split(k1, steps))
            return state

        return jax.vmap(one_seed)(keys)

    calls, allocs, host_steps = pool.host_calls, pool.allocate_calls, pool.host_steps
    state = jax.jit(run)(jax.random.split(jax.random.key(5), seeds))
    jax.block_until_ready(state)
    assert pool.allocate_calls - allocs == 1  # all 6 emulators allocated in one call
    assert pool.host_calls - calls == steps  # one host call per agent step for all 6
    assert pool.host_steps - host_steps == steps * seeds * num_envs
    slots = np.asarray(state.slot)
    assert slots.shape == (seeds, num_envs) and np.unique(slots).size == 6
    # The workers' own counters: every emulator emulated exactly `steps` steps.
    np.testing.assert_array_equal(pool.emulator_steps(slots.reshape(-1)), steps)
    assert (np.asarray(state.seq) == np.asarray(state.seq).flat[0]).all()


@pytest.mark.timeout(60)
def test_a_batch_of_states_from_two_pools_steps_as_each_alone(env):
    # The callback groups a batch by pool handle (the packed rows carry it).
    other = envs.make("skiing", num_workers=1)
    try:
        p = env.task("target")
        reset, play = _player(env, 4, 300, steering, True)
        obs, alone = reset(jax.random.key(11), p)
        _, mixed = reset(jax.random.key(11), p)
        slot, seq, _ = other.pool.allocate(2)
        mixed = mixed.replace(
            handle=mixed.handle.at[2:].set(other.pool.handle),
            slot=mixed.slot.at[2:].set(jnp.asarray(slot, jnp.int32)),
            seq=mixed.seq.at[2:].set(jnp.asarray(seq, jnp.int32)),
        )
        calls = other.pool.host_calls
        _, a = play(jax.random.key(12), obs, alone, p)
        _, b = play(jax.random.key(12), obs, mixed, p)
        np.testing.assert_array_equal(np.asarray(a["ram"]), np.asarray(b["ram"]))
        np.testing.assert_array_equal(np.asarray(a["reward"]), np.asarray(b["reward"]))
        assert other.pool.host_calls - calls == 300
        np.testing.assert_array_equal(other.pool.emulator_steps(slot), 300)
    finally:
        other.close()


@pytest.mark.timeout(60)
def test_a_state_cannot_be_stepped_twice(env):
    p = env.task("target")
    reset, play = _player(env, 4, 300, steering, True)
    obs, s0 = reset(jax.random.key(0), p)
    jax.block_until_ready(play(jax.random.key(1), obs, s0, p))
    with pytest.raises(Exception, match="stale"):  # a host emulator cannot branch
        jax.block_until_ready(play(jax.random.key(2), obs, s0, p))


@pytest.mark.timeout(60)
def test_checkpoint_restores_the_emulators_exactly(env):
    p = env.task("target")
    reset, play = _player(env, 4, 300, steering, True)
    obs, state = reset(jax.random.key(7), p)
    (obs, state), _ = play(jax.random.key(8), obs, state, p)
    saved = env.host_state(state)
    assert saved["emulator"].shape[0] == 4 and saved["emulator"].dtype == np.uint8
    _, traj_a = play(jax.random.key(9), obs, state, p)
    restored = env.restore_host_state(state, saved)
    assert not np.array_equal(np.asarray(restored.slot), np.asarray(state.slot))
    _, traj_b = play(jax.random.key(9), obs, restored, p)
    np.testing.assert_array_equal(traj_a["ram"], traj_b["ram"])
    np.testing.assert_array_equal(traj_a["reward"], traj_b["reward"])
    assert traj_a["info"]["episode_done"].any()  # across an auto-reset too
    # The original state is now stale (its emulators moved on).
    with pytest.raises(Exception, match="stale"):
        jax.block_until_ready(play(jax.random.key(9), obs, state, p))


@pytest.mark.timeout(30)
def test_slots_of_batches_no_longer_stepped_are_recycled():
    pool = ale_pool.AlePool(num_workers=1, max_emulators=4)
    try:
        old, old_seq, _ = pool.allocate(2)
        live, live_seq, _ = pool.allocate(2)
        frames = np.zeros((2, 4), np.int8)
        pool.step(live, live_seq, np.zeros(2, bool), frames)  # `live` is stepped, `old` not
        new, new_seq, ram = pool.allocate(2)
        assert sorted(new.tolist()) == sorted(old.tolist())  # the least recently stepped
        assert (ram == ram[0]).all()  # back at the course start
        with pytest.raises(ale_pool.StaleStateError, match="stale"):
            pool.step(old, old_seq, np.zeros(2, bool), frames)  # the old owner is refused
        pool.step(new, new_seq, np.zeros(2, bool), frames)
        pool.step(live, live_seq + 1, np.zeros(2, bool), frames)
        with pytest.raises(ValueError, match="max_emulators=4"):
            pool.allocate(5)
    finally:
        pool.close()


# --- faults -------------------------------------------------------------------------------
def test_missing_ale_py_says_which_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ale_py", None)  # import ale_py now raises ImportError
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'artjax\[atari\]'"):
        envs.make("skiing")


@pytest.mark.timeout(60)
def test_import_envs_never_needs_ale_py():
    code = textwrap.dedent("""
        import sys
        sys.modules["ale_py"] = None
        import envs, envs.skiing, envs.ale_pool
        assert "skiing" in envs.names()
        try:
            envs.make("skiing")
        except ModuleNotFoundError as e:
            assert "artjax[atari]" in str(e)
            print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=50, env={**os.environ, "PYTHONPATH": REPO})
    assert out.stdout.strip() == "ok", out.stderr


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pids, seconds=10.0):
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


@pytest.mark.timeout(60)
def test_closing_leaves_no_worker_processes():
    env = envs.make("skiing", num_workers=2, inline=False)
    env.pool.allocate(2)  # what a reset does: starts the workers and their emulators
    pids = env.pool.worker_pids
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    env.close()
    assert _wait_gone(pids) == []
    with pytest.raises(ale_pool.AlePoolError, match="closed"):
        env.pool.allocate(1)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("ending", ["exit", "sigkill"])
def test_the_process_ending_leaves_no_worker_processes(ending):
    code = textwrap.dedent(f"""
        import os, signal, jax, envs
        env = envs.make("skiing", num_workers=2, inline=False)
        env.reset(jax.random.key(0))
        print(*env.pool.worker_pids, flush=True)
        if {ending!r} == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=60, env={**os.environ, "PYTHONPATH": REPO})
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2, out.stderr
    assert _wait_gone(pids) == []


@pytest.mark.timeout(60)
def test_workers_ignore_ctrl_c_so_the_trainer_can_checkpoint():
    # A terminal's Ctrl-C reaches the workers too; the trainer, not they, handles it.
    import signal

    env = envs.make("skiing", num_workers=1)
    slots, seq, _ = env.pool.allocate(1)
    os.kill(env.pool.worker_pids[0], signal.SIGINT)
    time.sleep(0.5)
    ram, _ = env.pool.step(slots, seq, np.zeros(1, bool), np.zeros((1, 4), np.int8))
    assert ram.shape == (1, 128)
    assert len(env.pool.get_states(slots)) == 1
    env.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "fault, message",
    [
        ("raise", r"(?s)skiing.*worker 0.*host step 2.*injected emulator fault in slot 1"),
        ("exit", r"(?s)skiing.*worker 0.*host step 2.*exited \(exit code 3\)"),
        ("hang", r"(?s)skiing.*worker 0.*host step 2.*no reply within timeout_s=2"),
    ],
)
def test_an_emulator_fault_is_a_clear_error_not_a_hang(env, fault, message):
    faulty = envs.make("skiing", num_workers=1, timeout_s=2.0)
    p = faulty.default_params
    reset, play = _player(env, 4, 300, steering, True)  # steps `faulty`'s states by handle
    obs, state = jax.vmap(faulty.reset, in_axes=(0, None))(
        jax.random.split(jax.random.key(0), 4), p
    )
    assert int(state.handle[0]) == faulty.pool.handle
    faulty.pool.step(state.slot, state.seq, np.zeros(4, bool), np.zeros((4, 4), np.int8))
    state = state.replace(seq=state.seq + 1)  # host step 1 was taken directly
    faulty.pool.inject_fault(1, fault)
    pids = faulty.pool.worker_pids
    with pytest.raises(Exception, match=message):
        jax.block_until_ready(play(jax.random.key(1), obs, state, p))
    assert faulty.pool.closed and _wait_gone(pids) == []
    with pytest.raises(Exception, match="closed"):
        jax.block_until_ready(play(jax.random.key(1), obs, state, p))


@pytest.mark.timeout(30)
def test_an_action_out_of_range_is_named_and_the_pool_stays_usable():
    fresh = envs.make("skiing", num_workers=1)
    slots, seq, _ = fresh.pool.allocate(1)
    with pytest.raises(ale_pool.InvalidActionError, match=r"frame action 5 \(valid actions: "
                       r"0..2\); the step was refused, nothing was emulated"):
        fresh.pool.step(slots, seq, [False], [[5, -1]])
    assert not fresh.pool.closed
    fresh.pool.step(slots, seq, [False], [[1, -1]])  # the same state steps on
    fresh.close()


@pytest.mark.timeout(60)
def test_an_agent_action_out_of_range_is_one_error_eager_or_jitted(env):
    """3, -1 and 200 are each refused (not 3 closing the pool while -1 and 200 emulate
    nothing), eagerly before anything runs and under jit on the host; the env steps on."""
    p = env.default_params
    obs, state = env.reset(jax.random.key(0), p)
    step = jax.jit(env.step)
    for action in (3, -1, 200):
        with pytest.raises(ale_pool.InvalidActionError, match=f"action {action} out of range: "
                           r"Skiing has 3 actions \(0 NOOP, 1 RIGHT, 2 LEFT\)"):
            env.step(jax.random.key(1), state, action, p)
        with pytest.raises(Exception, match="an agent action outside the action set"):
            jax.block_until_ready(step(jax.random.key(1), state, jnp.int32(action), p))
    assert not env.pool.closed
    _, after, *_ = step(jax.random.key(1), state, jnp.int32(RIGHT), p)
    assert int(after.time) == 1


# --- the pipelined step: two half-batches in flight --------------------------------------
def _reset_fn(env, num_envs):
    return jax.jit(lambda key, p: jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(key, num_envs), p))


@pytest.mark.timeout(60)
def test_step_begin_then_finish_is_step(env):
    # Two pools from the same reset (the emulators are deterministic): one stepped by
    # `step`, the other by `step_begin` + `step_finish`, with the same keys.
    other = envs.make("skiing", num_workers=1)
    try:
        p = env.task("source")
        n, steps = 3, 60

        def play(e, split):
            def body(carry, k):
                obs, state = carry
                keys = jax.random.split(k, n)
                if split:
                    pending = jax.vmap(e.step_begin, in_axes=(0, 0, 0, None))(
                        keys, state, steering(obs), p)
                    out = jax.vmap(e.step_finish, in_axes=(0, None, None))(pending, p, 0)
                else:
                    out = jax.vmap(e.step, in_axes=(0, 0, 0, None))(
                        keys, state, steering(obs), p)
                obs, state, r, te, tr, info = out
                return (obs, state), dict(obs=obs, ram=state.ram, r=r, te=te, tr=tr,
                                          done=info["episode_done"], final=info["final_obs"])

            return jax.jit(lambda obs, state: jax.lax.scan(
                body, (obs, state), jax.random.split(jax.random.key(3), steps)))

        obs_a, st_a = _reset_fn(env, n)(jax.random.key(2), p)
        obs_b, st_b = _reset_fn(other, n)(jax.random.key(2), p)
        _, a = play(env, False)(obs_a, st_a)
        _, b = play(other, True)(obs_b, st_b)
        for k in a:
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
        assert np.asarray(a["r"]).any()
    finally:
        other.close()


@pytest.mark.timeout(90)
def test_pipelined_rollout_overlaps_the_halves_in_order(env):
    # The host must see: submit A, [submit B, collect A, submit A', collect B]..., i.e.
    # every collect after the other half's submit (so one half emulates while the policy
    # acts on the other), each half stepped once per agent step.
    from artjax import ppo

    p = env.task("target")
    seeds, n, steps = 2, 4, 6
    pool = env.pool

    def policy(obs, mask):
        return jnp.zeros(obs.shape[:1] + (3,))

    def value_fn(obs):
        return jnp.zeros(obs.shape[:1])

    def one_seed(key):
        k0, k1 = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n), p)
        mask = jnp.ones((n, 3), bool)
        (state, obs, _), traj = ppo.rollout(env, p, policy, value_fn, state, obs, mask, k1,
                                            steps, pipelined=True)
        return state, traj

    run = jax.jit(jax.vmap(one_seed))
    jax.block_until_ready(run(jax.random.split(jax.random.key(1), seeds)))  # compile
    calls, pool.trace = pool.host_calls, []
    try:
        state, traj = jax.block_until_ready(run(jax.random.split(jax.random.key(2), seeds)))
        trace = pool.trace
    finally:
        pool.trace = None
    assert traj.action.shape == (seeds, steps, n)
    assert pool.host_calls - calls == 2 * steps  # one submit per half-batch and step
    kinds = [k for k, _ in trace]
    assert kinds[:2] == ["submit", "submit"] and kinds[-2:] == ["collect", "collect"]
    assert kinds[2:-2] == ["collect", "submit"] * (2 * steps - 2)
    submitted = [t for k, t in trace if k == "submit"]
    collected = [t for k, t in trace if k == "collect"]
    assert collected == submitted  # in submission order, each exactly once
    for i, t in enumerate(collected[:-1]):  # collect i comes after submit i + 1
        assert trace.index(("collect", t)) > trace.index(("submit", submitted[i + 1]))
    slots = np.asarray(state.slot).reshape(-1)
    np.testing.assert_array_equal(pool.emulator_steps(slots), steps)


@pytest.mark.timeout(60)
def test_pipelined_rollout_same_key_same_trajectories(env):
    from artjax import ppo

    p = env.task("target")
    n, steps = 4, 40

    def policy(obs, mask):
        logits = jnp.stack([obs[:, 4], -obs[:, 4], obs[:, 1]], axis=1) * 3.0
        return logits

    def value_fn(obs):
        return jnp.zeros(obs.shape[:1])

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n), p)
        mask = jnp.ones((n, 3), bool)
        _, traj = ppo.rollout(env, p, policy, value_fn, state, obs, mask, k1, steps,
                              pipelined=True)
        return traj

    a, b, c = (jax.tree.map(np.asarray, run(jax.random.key(k))) for k in (4, 4, 5))
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.reward, b.reward)
    assert not np.array_equal(a.action, c.action)


@pytest.mark.timeout(120)
def test_buffer_and_pure_callbacks_give_the_same_trajectories(env):
    """The two host-call mechanisms (`ale_pool.CALLBACKS`) are one bridge: reset and step
    give the same trajectories. (The pipelined rollout's submit / collect equal `step`
    under the default one: `test_step_begin_then_finish_is_step`.)"""
    assert env.callback == "buffer"
    pure = envs.make("skiing", num_workers=1, callback="pure")
    try:
        p = env.task("target")
        a, b = (rollout(e, p, jax.random.key(11)) for e in (env, pure))
        for k in ("ram", "reward", "obs"):
            np.testing.assert_array_equal(a[k], b[k])
        assert a["info"]["episode_done"].any()  # the auto-reset's restart is covered too
    finally:
        pure.close()
    with pytest.raises(ValueError, match=r"callback must be one of \('buffer', 'pure'\)"):
        envs.make("skiing", callback="fast")


@pytest.mark.timeout(60)
def test_pool_steps_in_flight_are_ordered_and_never_mixed():
    fresh = envs.make("skiing", num_workers=2)
    pool = fresh.pool
    try:
        slots, seq, _ = pool.allocate(4)
        a, b = slots[:2], slots[2:]
        frames = np.full((2, 4), NOOP)
        no = np.zeros(2, bool)
        out_a = np.empty((2, ale_pool.RAM_SIZE + 4), np.uint8)
        out_b = out_a.copy()
        ta = pool._submit(a, seq[:2], no, frames)
        tb = pool._submit(b, seq[2:], no, frames)
        with pytest.raises(ale_pool.StaleStateError, match="not the batch submitted"):
            pool._collect(ta, b, out_a)  # the wrong slots for that ticket
        pool._collect(ta, a, out_a)
        pool._collect(tb, b, out_b)
        with pytest.raises(ale_pool.StaleStateError, match="not in flight"):
            pool._collect(ta, a, out_a)  # collected already
        np.testing.assert_array_equal(pool.emulator_steps(slots), 1)
        # Collecting the newer step first finishes the older one (an orphan: its result
        # is lost), and its state is then stale.
        ta = pool._submit(a, seq[:2] + 1, no, frames)
        tb = pool._submit(b, seq[2:] + 1, no, frames)
        pool._collect(tb, b, out_b)
        with pytest.raises(ale_pool.StaleStateError, match="not in flight"):
            pool._collect(ta, a, out_a)
        with pytest.raises(ale_pool.StaleStateError, match="stale"):
            pool.step(a, seq[:2] + 1, no, frames)  # the state that missed its result
        # A step submitted and never collected (an execution that failed in between)
        # does not block the pool: the next command finishes it first.
        pool._submit(a, seq[:2] + 2, no, frames)
        pool.step(b, seq[2:] + 2, no, frames)
        np.testing.assert_array_equal(pool.emulator_steps(slots), 3)
        pool._submit(a, seq[:2] + 3, no, frames)
        assert len(pool.get_states(slots)) == 4  # drains first; replies stay in order
        with pytest.raises(ale_pool.StaleStateError, match="stale"):
            pool._submit(a, seq[:2] + 3, no, frames)  # that state was stepped already
        assert not pool.closed
    finally:
        fresh.close()


@pytest.mark.timeout(60)
def test_pipelined_halves_get_workers_of_their_own():
    # With 2 workers the first half-batch (3 of 5 envs) lives on worker 0 and the second on
    # worker 1, for every seed: collecting one half waits for its own worker alone.
    np.testing.assert_array_equal(
        ale_pool.half_workers((2, 5), 2, 3), [0, 0, 0, 1, 1] * 2)
    np.testing.assert_array_equal(
        ale_pool.half_workers((4,), 3, 2), [0, 1, 2, 2])
    for pipeline, expect in ((True, [0, 0, 0, 1, 1]), (False, None)):
        e = envs.make("skiing", num_workers=2, pipeline=pipeline)
        try:
            p = e.task("target")
            reset = jax.jit(jax.vmap(lambda k, e=e, p=p: jax.vmap(e.reset, in_axes=(0, None))(
                jax.random.split(k, 5), p)))
            _, state = reset(jax.random.split(jax.random.key(0), 2))
            slots = np.asarray(state.slot)
            assert np.unique(slots).size == 10
            if expect is None:
                np.testing.assert_array_equal(slots.reshape(-1), np.arange(10))
            else:
                np.testing.assert_array_equal(slots % 2, [expect, expect])
        finally:
            e.close()
    # "auto" pipelines where the workers leave a core to the trainer.
    cores = len(os.sched_getaffinity(0))
    for workers in (1, 2):
        e = envs.make("skiing", num_workers=workers)
        assert e.pipelined == (workers < cores)
        e.close()
    with pytest.raises(ValueError, match="pipeline must be"):
        envs.make("skiing", pipeline="yes")


# --- worker 0 in the calling process ---------------------------------------------------------
@pytest.mark.timeout(60)
def test_an_inline_worker_steps_as_a_worker_process():
    # Worker 0 emulating inside the step call gives the same trajectories as a pool of
    # processes (the emulators are deterministic), and its faults are errors too.
    a = envs.make("skiing", num_workers=2, inline=True, pipeline=False)
    b = envs.make("skiing", num_workers=2, inline=False, pipeline=False)
    try:
        assert a.pool.inline and not b.pool.inline
        p = a.task("target")
        outs = []
        for e in (a, b):
            obs, state = _reset_fn(e, 4)(jax.random.key(8), p)
            _, play = _player(e, 4, 200, steering, True)
            outs.append(jax.tree.map(np.asarray, play(jax.random.key(9), obs, state, p)[1]))
        np.testing.assert_array_equal(outs[0]["ram"], outs[1]["ram"])
        np.testing.assert_array_equal(outs[0]["reward"], outs[1]["reward"])
        assert len(a.pool.worker_pids) == 1 and len(b.pool.worker_pids) == 2
        with pytest.raises(ValueError, match="emulated in this process"):
            a.pool.inject_fault(0, "hang")  # worker 0 cannot time out: refused
        slots, seq, _ = a.pool.allocate(2)
        assert (slots % 2 == [0, 1]).all()
        a.pool.inject_fault(int(slots[0]), "raise")
        with pytest.raises(ale_pool.AlePoolError,
                           match=r"(?s)worker 0 \(in this process\).*injected emulator fault"):
            a.pool.step(slots, seq, np.zeros(2, bool), np.zeros((2, 4), np.int8))
        assert a.pool.closed
        pids = a.pool.worker_pids
        assert _wait_gone(pids) == []
    finally:
        a.close()
        b.close()
