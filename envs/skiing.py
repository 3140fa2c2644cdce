"""ALE Skiing (SPEC.md "ALE Skiing"): the Atari emulator on the host, RAM features in JAX.

The emulators live in `envs.ale_pool` (worker processes, one batched host callback per
agent step under any `vmap`); this module turns their RAM into observations, events,
rewards and episode ends, all in JAX. Actions are NOOP / RIGHT / LEFT (ALE's minimal set);
rewards are never clipped.

Emulation settings (params, so a task may vary them): by default Machado et al. (2018)'s
frame skip 4 with sticky actions 0.25; `skiing_params(..., authors_v4=True)` gives the
authors' `Skiing-v4` (frame skip drawn uniformly from 2-4 each step, no sticky actions).
Both are drawn in JAX from the step key and sent as per-frame actions, ALE's own sticky
logic is off: a sticky frame repeats the emulator's previous action exactly as ALE 0.12
does inside `act`, and the same key gives the same trajectory.

RAM map (index = address - 0x80), checked on the emulator (tests/envs/test_skiing.py):
  25 player x (10..143; sprite centre x + 5)   15 low nibble orientation (0 = full left,
  8 = straight down, 15 = full right); 15 & 0x40 fallen (18 steps, speed 0)
  14 speed (0..224)   17 game over (0xFF, ALE's terminal flag)
  104-106 clock, BCD minutes / seconds / centiseconds (native reward = -its increase)
  107 gates remaining, BCD (20 at the start; decreases only when a gate is passed)
  object table, 8 entries ordered by arrival, shifted by one when the oldest leaves:
  x 62-69, type 70-77 (2 = gate flags, 5 = mogul, 85 = tree), y 86-93. Objects scroll up
  with y increasing (screen row of the top = 182 - y); a gate is credited as its y crosses
  about 143 (the player's line); the right flag is 32 px right of the left, the opening's
  centre at x + 19.

Events: `gate_passed` (107 decreases), `gate_missed` (a gate's y crosses 170 without having
been passed, and at the end of the course every gate never passed), `fall` (rising edge of
the fallen flag: charged once per fall; the authors detected falls from pixels and charged
-1000 on every step the skier stood still), `time` (ALE's native per-step reward, the
clock's increase in centiseconds, about -6.7 per step at frame skip 4, without the
game's end-of-course lump of -500 per gate never passed; the authors replaced that lump by
-5, and with the default 8-gate episodes it never comes). ALE's native reward is
`time - 500 * gate_missed` over a whole course; its sum is the `native_return` statistic.

Tasks: `source` (gate +10000, fall -1000, time 1) and `target` (gate +100000, the rest as
the source), the authors' `RewardParaTeacher` / `RewardParaStudent`; missed gates weigh 0
in both, as in the authors' code. `source_v4` / `target_v4` are the same with Skiing-v4
emulation. An episode ends after `num_gates` gates (passed or missed, default 8 as in the
paper's appendix B), on game over (the course has 20 gates), or at `max_steps` = 1500
agent steps (truncation).

Auto-reset: `step` cannot call a host reset inside every step (the base class's
`jnp.where` over a reset would reset every emulator every step), so an episode end marks
the state `needs_reset` and gives the course-start observation at once (every episode
starts from the same saved emulator state, whose RAM is known at construction); the
emulator restarts at the head of its next host step, inside the same host call.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import ale_pool, xla_flags
from envs.core import Environment, first_half

EVENT_NAMES = ("gate_passed", "gate_missed", "fall", "time")
ACTION_NAMES = ("NOOP", "RIGHT", "LEFT")
OBS_NAMES = (
    "player_x", "orientation", "speed", "fallen", "gate_dx", "gate_dy",
    "obstacle_dx", "obstacle_dy", "gates_remaining",
)
NUM_COURSE_GATES = 20
MISSED_GATE_PENALTY = 500  # centiseconds the game adds per gate never passed

# RAM indices (address - 0x80)
RAM_SPEED, RAM_FLAGS, RAM_GAME_OVER, RAM_PLAYER_X = 14, 15, 17, 25
RAM_OBJ_X, RAM_OBJ_TYPE, RAM_OBJ_Y = 62, 70, 86
RAM_CLOCK, RAM_GATES_LEFT = (104, 105, 106), 107
NUM_OBJECTS = 8
FLAG, MOGUL, TREE = 2, 5, 85
FALLEN_BIT = 0x40
# Geometry (pixels; object y in the game's units, which are screen rows)
Y_PLAYER = 143  # an object's y when it reaches the player's line (gates credited here)
Y_RESOLVED = 170  # a gate above this line is behind the player: passed or missed
Y_OBSTACLE_BEHIND = 160  # obstacles above this can no longer be hit
PLAYER_CX, GATE_CX, TREE_CX, MOGUL_CX = 5, 19, 4, 10  # sprite centre = x + offset
X_CENTRE, X_SCALE, DX_SCALE = 81, 72, 80


@struct.dataclass
class SkiingParams:
    """A Skiing task: event weights, episode length and the emulation settings."""

    reward_weights: jax.Array  # (4,) over EVENT_NAMES
    num_gates: jax.Array  # () int32: gates (passed or missed) that end an episode
    max_steps: jax.Array  # () int32: agent steps that truncate an episode
    frameskip_min: jax.Array  # () int32: frames per agent step drawn uniformly from
    frameskip_max: jax.Array  # () int32:   [frameskip_min, frameskip_max]
    sticky_prob: jax.Array  # () float32: per-frame probability to repeat the last action


@struct.dataclass
class SkiingState:
    handle: jax.Array  # () int32: the host emulator pool
    slot: jax.Array  # () int32: this env's emulator in the pool
    seq: jax.Array  # () int32: host steps of that emulator (stale-state guard)
    needs_reset: jax.Array  # () bool: restart the emulator before the next step
    ram: jax.Array  # (128,) uint8: the emulator's RAM after the last step
    last_action: jax.Array  # () int32: the emulator's last executed action (sticky)
    gates_passed: jax.Array  # () int32 this episode
    gates_missed: jax.Array  # () int32 this episode
    gates_resolved: jax.Array  # () int32: gates that crossed Y_RESOLVED this episode
    falls: jax.Array  # () int32 this episode
    native_return: jax.Array  # () float32: sum of ALE's rewards this episode
    time: jax.Array  # () int32
    episode_return: jax.Array  # () float32


@struct.dataclass
class SkiingPending:
    """A step sent to the emulators and not yet collected (`Skiing.step_begin`)."""

    state: SkiingState
    frames: jax.Array  # (max_frameskip,) int32 per-frame actions sent
    ticket: jax.Array  # () int32: the pool's ticket for the step


def skiing_params(
    weights,
    num_gates: int = 8,
    max_steps: int = 1500,
    frameskip: int | tuple[int, int] = 4,
    sticky_prob: float = 0.25,
    authors_v4: bool = False,
    max_frameskip: int = 4,
) -> SkiingParams:
    """`weights` maps event names to weights (missing events weigh 0).

    `frameskip` is a number or an inclusive range; `authors_v4=True` overrides it and
    `sticky_prob` with Skiing-v4's (2, 4) and 0. `max_frameskip` is the env's static
    bound (a constructor argument of `Skiing`).
    """
    unknown = set(weights) - set(EVENT_NAMES)
    if unknown:
        raise ValueError(f"unknown Skiing events {sorted(unknown)}; known: {EVENT_NAMES}")
    if authors_v4:
        frameskip, sticky_prob = (2, 4), 0.0
    lo, hi = (frameskip, frameskip) if np.isscalar(frameskip) else tuple(frameskip)
    if not 1 <= lo <= hi <= max_frameskip:
        raise ValueError(
            f"frameskip {frameskip!r}: need 1 <= min <= max <= max_frameskip="
            f"{max_frameskip} (raise the env's max_frameskip to allow more frames)"
        )
    if not 1 <= num_gates <= NUM_COURSE_GATES:
        raise ValueError(f"num_gates must be in 1..{NUM_COURSE_GATES}, got {num_gates}")
    if not 0.0 <= sticky_prob < 1.0:
        raise ValueError(f"sticky_prob must be in [0, 1), got {sticky_prob}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return SkiingParams(
        reward_weights=jnp.array([weights.get(e, 0.0) for e in EVENT_NAMES], jnp.float32),
        num_gates=jnp.int32(num_gates),
        max_steps=jnp.int32(max_steps),
        frameskip_min=jnp.int32(lo),
        frameskip_max=jnp.int32(hi),
        sticky_prob=jnp.float32(sticky_prob),
    )


SOURCE_WEIGHTS = {"gate_passed": 10000.0, "fall": -1000.0, "time": 1.0}
TARGET_WEIGHTS = {"gate_passed": 100000.0, "fall": -1000.0, "time": 1.0}


def _bcd(b: jax.Array) -> jax.Array:
    b = b.astype(jnp.int32)
    return (b >> 4) * 10 + (b & 15)


def _objects(ram: jax.Array):
    r = ram.astype(jnp.int32)
    return (
        r[RAM_OBJ_X : RAM_OBJ_X + NUM_OBJECTS],
        r[RAM_OBJ_TYPE : RAM_OBJ_TYPE + NUM_OBJECTS],
        r[RAM_OBJ_Y : RAM_OBJ_Y + NUM_OBJECTS],
    )


def observe_ram(ram: jax.Array) -> jax.Array:
    """The 9 float32 features of OBS_NAMES (each in about [-1, 1]) from the 128-byte RAM."""
    r = ram.astype(jnp.int32)
    px = r[RAM_PLAYER_X] + PLAYER_CX
    ox, ot, oy = _objects(ram)
    # Next gate: the flag pair nearest the player that has not reached its line.
    ahead = (ot == FLAG) & (oy <= Y_PLAYER)
    gate = jnp.argmax(jnp.where(ahead, oy, -1))
    has_gate = jnp.any(ahead)
    gate_dx = jnp.where(has_gate, ox[gate] + GATE_CX - px, 0) / DX_SCALE
    gate_dy = jnp.where(has_gate, Y_PLAYER - oy[gate], Y_PLAYER) / Y_PLAYER
    # Nearest obstacle (tree or mogul) that can still be hit.
    obstacle = ((ot == TREE) | (ot == MOGUL)) & (oy <= Y_OBSTACLE_BEHIND)
    odx = ox + jnp.where(ot == TREE, TREE_CX, MOGUL_CX) - px
    ody = Y_PLAYER - oy
    near = jnp.argmin(jnp.where(obstacle, odx**2 + ody**2, jnp.iinfo(jnp.int32).max))
    has_obstacle = jnp.any(obstacle)
    obstacle_dx = jnp.where(has_obstacle, odx[near], 0) / DX_SCALE
    obstacle_dy = jnp.where(has_obstacle, ody[near], Y_PLAYER) / Y_PLAYER
    feats = [
        (px - X_CENTRE) / X_SCALE,
        ((r[RAM_FLAGS] & 15) - 8) / 8,
        r[RAM_SPEED] / 112 - 1,
        (r[RAM_FLAGS] & FALLEN_BIT) > 0,
        jnp.clip(gate_dx, -1, 1),
        gate_dy,
        jnp.clip(obstacle_dx, -1, 1),
        obstacle_dy,
        _bcd(r[RAM_GATES_LEFT]) / NUM_COURSE_GATES,
    ]
    return jnp.stack([jnp.asarray(f, jnp.float32) for f in feats])


def gates_resolved(prev_ram: jax.Array, ram: jax.Array) -> jax.Array:
    """Gates whose y crossed Y_RESOLVED between two RAMs (int32).

    The table may have shifted by one (the oldest object left); the alignment is the one
    under which more entries keep their x and type (objects never move sideways, so the
    two hypotheses differ in at least 6 of 8 entries on the real course).
    """
    px, pt, py = _objects(prev_ram)
    nx, nt, ny = _objects(ram)
    same = jnp.sum((nx == px) & (nt == pt))
    shifted = jnp.sum((nx[:-1] == px[1:]) & (nt[:-1] == pt[1:])) > same
    py = jnp.where(shifted, jnp.concatenate([py[1:], jnp.zeros((1,), jnp.int32)]), py)
    return jnp.sum((nt == FLAG) & (py < Y_RESOLVED) & (ny >= Y_RESOLVED)).astype(jnp.int32)


class Skiing(Environment):
    """`skiing`: tasks `source`, `target` (and their `_v4` emulation variants).

    Constructor arguments (static, host side): `num_workers` emulator workers (processes;
    with `inline`, worker 0 is this process),
    `max_emulators` slots (about 0.7 MB each; slots of batches no longer stepped are
    recycled), `timeout_s` for a worker's answer, `max_frameskip` frames per step at most,
    `pipeline`: let `artjax.ppo.rollout` step the batch as two half-batches in turn, one
    emulating while the policy acts on the other (`step_begin` / `step_finish`; each half
    on workers of its own); "auto" pipelines when the workers leave a core free.
    `inline`: worker 0 is this process (`envs.ale_pool.AlePool`); "auto" where the workers
    take every core and the rollout is not pipelined.
    `callback`: how XLA calls the pool, "buffer" (`jax.experimental.buffer_callback`, the
    default) or "pure" (`jax.pure_callback`, about 0.1 ms more per call); the two
    give the same trajectories (`envs.ale_pool` module doc).
    `sequential_schedule` (after construction): whether this process's XLA uses the
    memory-ordered CPU schedule the env asks for (`envs.xla_flags`; False where JAX had
    started before the env was made, or the user's XLA_FLAGS say otherwise).
    """

    event_names = EVENT_NAMES
    stat_names = ("gates_passed_fraction", "falls", "native_return")
    has_action_mask = False
    num_actions = 3
    observation_shape = (len(OBS_NAMES),)
    observation_dtype = jnp.float32
    observation_low = -1.0
    observation_high = 1.0

    def __init__(
        self,
        name: str = "skiing",
        num_workers: int = 2,
        max_emulators: int = 512,
        timeout_s: float = 60.0,
        max_frameskip: int = 4,
        pipeline: bool | str = "auto",
        inline: bool | str = "auto",
        callback: str = "buffer",
    ):
        self.name = name
        self.callback = ale_pool.check_callback(callback)
        # XLA's default CPU schedule orders a program to run many operations at once, so
        # a rollout's loop body runs on XLA's worker threads, where every host callback
        # pays for a Python thread state and thread hand-overs. Its memory-ordered
        # schedule keeps the step in the calling thread (a rollout step's JAX side about 3x
        # cheaper; benchmarks/RESULTS.md, "Skiing's host bridge"). A process-wide setting
        # (`envs.xla_flags`), so asked for before JAX starts.
        self.sequential_schedule = xla_flags.request(
            "xla_cpu_enable_concurrency_optimized_scheduler", "false",
            "each Skiing step's host callback then costs about 0.05 ms more")
        for arg, value in (("pipeline", pipeline), ("inline", inline)):
            if value not in (True, False, "auto"):
                raise ValueError(f"{arg} must be True, False or 'auto', got {value!r}")
        cores = _usable_cores()
        if pipeline == "auto":
            # The pipelined rollout is the faster one when a core is left for the trainer,
            # the slower one when the workers take every core (the main process's doubled
            # callback and dispatch work then competes with the emulators;
            # benchmarks/RESULTS.md, "Skiing's host bridge").
            pipeline = int(num_workers) < cores
        if inline == "auto":
            # Where the workers take every core and the rollout is not pipelined, the main
            # process would only wait for them: it emulates worker 0's share instead.
            inline = int(num_workers) >= max(cores, 2) and not pipeline
        self.pipelined = bool(pipeline)
        if not 1 <= int(max_frameskip) <= ale_pool.MAX_FRAMES:
            raise ValueError(
                f"max_frameskip must be in 1..{ale_pool.MAX_FRAMES}, got {max_frameskip}"
            )
        self.max_frameskip = int(max_frameskip)
        self.pool = ale_pool.AlePool(num_workers, max_emulators, timeout_s, name=name,
                                     inline=bool(inline), num_actions=self.num_actions)
        self.initial_ram = jnp.asarray(_course_start_ram())
        self._initial_obs = observe_ram(self.initial_ram)
        fs = {"max_frameskip": self.max_frameskip}
        v4 = {"authors_v4": True, **fs}
        self._task_table = {
            "source": skiing_params(SOURCE_WEIGHTS, **fs),
            "target": skiing_params(TARGET_WEIGHTS, **fs),
        }
        if self.max_frameskip >= 4:
            self._task_table["source_v4"] = skiing_params(SOURCE_WEIGHTS, **v4)
            self._task_table["target_v4"] = skiing_params(TARGET_WEIGHTS, **v4)

    def _tasks(self):
        return self._task_table

    def close(self) -> None:
        """End the emulator workers (also done at garbage collection and exit)."""
        self.pool.close()

    # --- episodes ----------------------------------------------------------------------
    def _fresh(self, state: SkiingState, needs_reset) -> SkiingState:
        """`state`'s emulator at the course start (counters zeroed)."""
        zero_i, zero_f = jnp.int32(0), jnp.float32(0.0)
        return state.replace(
            needs_reset=jnp.asarray(needs_reset, bool),
            ram=self.initial_ram,
            last_action=zero_i,
            gates_passed=zero_i, gates_missed=zero_i, gates_resolved=zero_i, falls=zero_i,
            native_return=zero_f, time=zero_i, episode_return=zero_f,
        )

    def reset_env(self, key, params):
        slot, seq, ram = ale_pool.pool_allocate(
            jnp.int32(self.pool.handle), key, first_half if self.pipelined else None,
            callback=self.callback,
        )
        z, zf = jnp.int32(0), jnp.float32(0.0)
        state = SkiingState(
            handle=jnp.int32(self.pool.handle), slot=slot, seq=seq,
            needs_reset=jnp.bool_(False), ram=ram, last_action=z, gates_passed=z,
            gates_missed=z, gates_resolved=z, falls=z, native_return=zf, time=z,
            episode_return=zf,
        )
        return observe_ram(ram), state

    def frame_actions(self, key, state: SkiingState, action, params) -> jax.Array:
        """The (max_frameskip,) per-frame actions of one agent step, -1 for no frame.

        Frame skip is drawn from [frameskip_min, frameskip_max]; each frame is sticky with
        probability `sticky_prob`, and ALE keeps the previous action on a sticky frame, so
        the frames before the first non-sticky one repeat the last action. An action
        outside 0..2 makes every frame `ale_pool.INVALID_ACTION`, which the host refuses
        (InvalidActionError: nothing emulated, the pool still usable) rather than emulating
        no frames or another action.
        """
        f = self.max_frameskip
        k_skip, k_sticky = jax.random.split(key)
        skip = jax.random.randint(k_skip, (), params.frameskip_min, params.frameskip_max + 1)
        skip = jnp.clip(skip, 1, f)
        fresh = jax.random.uniform(k_sticky, (f,)) >= params.sticky_prob
        first = jnp.where(jnp.any(fresh), jnp.argmax(fresh), f)
        frames = jnp.arange(f)
        acts = jnp.where(frames >= first, action, state.last_action)
        frames = jnp.where(frames < skip, acts, -1).astype(jnp.int32)
        valid = (action >= 0) & (action < self.num_actions)
        return jnp.where(valid, frames, ale_pool.INVALID_ACTION).astype(jnp.int32)

    def step_env(self, key, state: SkiingState, action, params):
        frames = self.frame_actions(key, state, action, params)
        ram, native = ale_pool.pool_step(
            state.handle, state.slot, state.seq, state.needs_reset, frames,
            callback=self.callback,
        )
        return self._after_host(state, frames, ram, native, params)

    def _after_host(self, state: SkiingState, frames, ram, native, params):
        """`step_env`'s outputs from the emulator's answer (RAM, native reward)."""
        prev = state.ram
        r = ram.astype(jnp.int32)
        gates_left = _bcd(r[RAM_GATES_LEFT])
        passed = jnp.maximum(_bcd(prev[RAM_GATES_LEFT]) - gates_left, 0)
        passed_total = state.gates_passed + passed
        resolved_total = state.gates_resolved + gates_resolved(prev, ram)
        # A gate is credited (at y ~ 143) before it resolves (y 170), so resolved gates
        # beyond the passed ones were missed.
        missed_total = jnp.maximum(state.gates_missed, resolved_total - passed_total)
        over = r[RAM_GAME_OVER] == 0xFF
        course_end = over & (prev[RAM_GAME_OVER] != 0xFF)
        # At the end of the course every gate never passed is missed (all 20 are behind).
        missed_total = jnp.where(over, jnp.maximum(missed_total, gates_left), missed_total)
        missed = missed_total - state.gates_missed
        fallen = (r[RAM_FLAGS] & FALLEN_BIT) > 0
        fall = fallen & ((prev[RAM_FLAGS] & FALLEN_BIT) == 0)
        lump = jnp.where(course_end, MISSED_GATE_PENALTY * gates_left, 0)
        time_event = native + lump.astype(jnp.float32)
        events = jnp.stack([passed, missed, fall, time_event]).astype(jnp.float32)
        new_state = state.replace(
            seq=state.seq + 1,
            needs_reset=jnp.bool_(False),
            ram=ram,
            last_action=frames[jnp.sum(frames >= 0) - 1],  # a step emulates >= 1 frame
            gates_passed=passed_total,
            gates_missed=missed_total,
            gates_resolved=resolved_total,
            falls=state.falls + fall.astype(jnp.int32),
            native_return=state.native_return + native,
            time=state.time + 1,
        )
        terminated = over | (passed_total + missed_total >= params.num_gates)
        truncated = (new_state.time >= params.max_steps) & ~terminated
        stats = {
            "gates_passed_fraction": passed_total.astype(jnp.float32) / params.num_gates,
            "falls": new_state.falls.astype(jnp.float32),
            "native_return": new_state.native_return,
        }
        return observe_ram(ram), new_state, events, terminated, truncated, stats

    def observe(self, state: SkiingState, params=None) -> jax.Array:
        return observe_ram(state.ram)

    def step(self, key, state, action, params=None):
        """One step with same-step auto-reset (the `Environment.step` contract).

        At an episode end the returned state is the course start with `needs_reset`: its
        emulator restarts inside the next host step rather than in a reset callback here.
        """
        params = self.default_params if params is None else params
        self.check_action(action)
        key_step, _ = jax.random.split(key)
        return self._auto_reset(params, *self.transition(key_step, state, action, params))

    def check_action(self, action) -> None:
        """InvalidActionError for a concrete action outside 0..2 (NOOP, RIGHT, LEFT), before
        anything runs. A traced one is checked on the host instead (`frame_actions`)."""
        try:
            a = np.asarray(action)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return
        bad = (a < 0) | (a >= self.num_actions)
        if np.any(bad):
            raise ale_pool.InvalidActionError(
                f"env 'skiing': action {a[bad].flat[0]} out of range: Skiing has "
                f"{self.num_actions} actions (0 NOOP, 1 RIGHT, 2 LEFT); nothing was emulated "
                "and the env is still usable")

    def step_begin(self, key, state: SkiingState, action, params=None):
        """Send the step to the emulators and return at once (`SkiingPending`); the same
        key gives the same frames as `step`."""
        params = self.default_params if params is None else params
        self.check_action(action)
        key_step, _ = jax.random.split(key)
        frames = self.frame_actions(key_step, state, jnp.asarray(action, jnp.int32), params)
        ticket = ale_pool.pool_submit(
            state.handle, state.slot, state.seq, state.needs_reset, frames,
            callback=self.callback,
        )
        return SkiingPending(state=state, frames=frames, ticket=ticket)

    def pending_token(self, pending: SkiingPending) -> jax.Array:
        return pending.ticket

    def step_finish(self, pending: SkiingPending, params=None, after=None):
        """Wait for the emulators of `pending` and finish the step (equal to `step`)."""
        params = self.default_params if params is None else params
        state = pending.state
        after = pending.ticket if after is None else after
        ram, native = ale_pool.pool_collect(state.handle, state.slot, pending.ticket, after,
                                            callback=self.callback)
        outs = self._after_host(state, pending.frames, ram, native, params)
        return self._auto_reset(params, *self._transition_from(state, params, *outs))

    def _auto_reset(self, params, obs_end, state_end, reward, terminated, truncated, info):
        """`step`'s outputs from the transition's: an ended episode restarts (see `step`)."""
        done = jnp.logical_or(terminated, truncated)
        state_new = self._fresh(state_end, True)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_new, state_end)
        obs = jnp.where(done, self._initial_obs, obs_end)
        for k in ("episode_return", "episode_length", *self.stat_names):
            info[k] = jnp.where(done, info[k], jnp.zeros_like(info[k]))
        info["action_mask"] = self.action_mask(state, params)
        info["final_obs"] = obs_end
        info["episode_done"] = done
        return obs, state, reward, terminated, truncated, info

    # --- checkpoints -------------------------------------------------------------------
    def host_state(self, state: SkiingState) -> dict[str, np.ndarray]:
        """The emulator states behind `state` (any batch shape), as numpy arrays.

        Save it next to the env state; `restore_host_state` puts both back together, in
        this process or a fresh one. `emulator` is (..., L) uint8 (ALE cloneState with its
        RNG, zero padded), `length` the bytes used per row.
        """
        slot = np.asarray(state.slot)
        pools = np.unique(np.asarray(state.handle))
        if pools.size != 1 or int(pools[0]) != self.pool.handle:
            raise ValueError(
                f"host_state: the state's emulators belong to pool(s) {pools.tolist()}, "
                f"not this env's pool {self.pool.handle}"
            )
        blobs = self.pool.get_states(slot.reshape(-1))
        width = max(len(b) for b in blobs)
        emulator = np.zeros((len(blobs), width), np.uint8)
        for i, b in enumerate(blobs):
            emulator[i, : len(b)] = np.frombuffer(b, np.uint8)
        lengths = np.array([len(b) for b in blobs], np.int32)
        return {
            "emulator": emulator.reshape(slot.shape + (width,)),
            "length": lengths.reshape(slot.shape),
        }

    def restore_host_state(self, state: SkiingState, saved: dict) -> SkiingState:
        """Load `saved` (from `host_state`) into fresh emulators of this env's pool and
        return `state` pointing at them; stepping it continues the saved trajectories."""
        emulator = np.asarray(saved["emulator"])
        lengths = np.asarray(saved["length"]).reshape(-1)
        rows = emulator.reshape(lengths.size, -1)
        blobs = [rows[i, : lengths[i]].tobytes() for i in range(lengths.size)]
        shape = np.shape(state.slot)
        if int(np.prod(shape)) != len(blobs):
            raise ValueError(
                f"restore_host_state: the state has {int(np.prod(shape))} envs but the "
                f"saved host state {len(blobs)} emulators"
            )
        slots, seq = self.pool.set_states(blobs)
        return state.replace(
            handle=jnp.full(shape, self.pool.handle, jnp.int32),
            slot=jnp.asarray(slots.reshape(shape), jnp.int32),
            seq=jnp.asarray(seq.reshape(shape), jnp.int32),
        )


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _course_start_ram() -> np.ndarray:
    """The RAM of the course start (ROM just loaded), where every episode begins."""
    ale_py = ale_pool.require_ale("skiing")
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(ale_py.roms.get_rom_path("skiing"))
    return ale.getRAM().copy()
