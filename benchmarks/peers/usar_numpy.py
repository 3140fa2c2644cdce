"""A plain NumPy + gymnasium USAR, written as the speed peer for `env_throughput.py`.

The same rules as `envs.usar` (SPEC.md), one environment per object, stepped in Python and
vectorised with gymnasium's `SyncVectorEnv`: what a researcher would write without JAX.
`tests/envs/test_numpy_peer.py` checks that it agrees with the JAX env step for step.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from envs.facing_grid import base_codes
from envs.room_layout import WALL, parse_room_config
from envs.usar import USAR_ROOMS

DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
LEFT, RIGHT, FORWARD, TOGGLE = 0, 1, 2, 5


class NumpyUSAR(gymnasium.Env):
    """USAR with `num_rubble` rubble; reward weights (rubble, victim)."""

    def __init__(self, num_rubble=1, rubble_weight=0.5, victim_weight=1.0, max_steps=500):
        layout = parse_room_config([list(r) for r in USAR_ROOMS], 3)
        self.walls = layout.cells == WALL
        self.base = base_codes(layout.cells)
        self.block_cells = layout.block_cells
        self.object_ok = layout.object_ok
        self.num_rubble = num_rubble
        self.weights = np.array([rubble_weight, victim_weight], dtype=np.float32)
        self.max_steps = max_steps
        self.observation_space = spaces.Box(0, 255, self.base.shape, np.uint8)
        self.action_space = spaces.Discrete(7)

    # state: agent_pos, agent_dir, rubble_pos (R, 2), rubble_present (R,), victim_pos, time
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        nb = len(self.block_cells)
        self.agent_pos = self.block_cells[rng.integers(nb), rng.integers(9)].copy()
        self.agent_dir = int(rng.integers(4))
        self.rubble_pos = np.zeros((self.num_rubble, 2), dtype=np.int64)
        for i, b in enumerate(rng.permutation(nb)[: self.num_rubble]):
            ok = [k for k in range(9) if self.object_ok[b, k]
                  and not (self.block_cells[b, k] == self.agent_pos).all()]
            self.rubble_pos[i] = self.block_cells[b, rng.choice(ok)]
        self.rubble_present = np.ones(self.num_rubble, dtype=bool)
        b = rng.integers(nb)
        ok = [k for k in range(9) if self.object_ok[b, k]
              and not (self.block_cells[b, k] == self.agent_pos).all()
              and not (self.block_cells[b, k] == self.rubble_pos).all(-1).any()]
        self.victim_pos = self.block_cells[b, rng.choice(ok)].copy()
        self.time = 0
        return self.observe(), {"action_mask": self.action_mask()}

    def _rubble_ahead(self):
        front = self.agent_pos + DIRS[self.agent_dir]
        return self.rubble_present & (self.rubble_pos == front).all(-1), front

    def action_mask(self):
        ahead, front = self._rubble_ahead()
        mask = np.zeros(7, dtype=np.int8)
        if ahead.any():
            mask[TOGGLE] = 1
        else:
            mask[[LEFT, RIGHT]] = 1
            mask[FORWARD] = not self.walls[front[0], front[1]]
        return mask

    def observe(self):
        obs = self.base.copy()
        for pos, present in zip(self.rubble_pos, self.rubble_present, strict=True):
            obs[pos[0], pos[1]] = (6, 0, 0) if present else (3, 2, 0)
        obs[self.victim_pos[0], self.victim_pos[1]] = (8, 1, 0)
        obs[self.agent_pos[0], self.agent_pos[1]] = (10, 0, self.agent_dir)
        return obs

    def step(self, action):
        action = int(action)
        ahead, front = self._rubble_ahead()
        self.time += 1
        events = np.zeros(2, dtype=np.float32)
        if action == LEFT:
            self.agent_dir = (self.agent_dir - 1) % 4
        elif action == RIGHT:
            self.agent_dir = (self.agent_dir + 1) % 4
        elif action == FORWARD and not self.walls[front[0], front[1]] and not ahead.any():
            self.agent_pos = front
            events[1] = float((front == self.victim_pos).all())
        elif action == TOGGLE and ahead.any():
            self.rubble_present = self.rubble_present & ~ahead
            events[0] = 1.0
        frac = self.time / self.max_steps
        reward = float(np.dot(events, np.maximum(0.0, self.weights - 0.9 * frac)))
        terminated = bool(events[1])
        truncated = self.time >= self.max_steps and not terminated
        info = {"action_mask": self.action_mask(), "events": events}
        return self.observe(), reward, terminated, truncated, info


def make_vector(num_envs: int, seed: int = 0):
    """`num_envs` NumPy USARs in gymnasium's SyncVectorEnv (same-step auto-reset)."""
    venv = gymnasium.vector.SyncVectorEnv(
        [NumpyUSAR for _ in range(num_envs)],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
    )
    venv.reset(seed=seed)
    return venv
