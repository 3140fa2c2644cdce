"""A CleanRL-style PyTorch PPO on the NumPy USAR peer: the speed peer of ppo_throughput.py.

Same settings and network as artjax's USAR preset: 64 envs x 128 steps = 8192 per update,
4 epochs of 256-sample minibatches, separate actor and critic tanh MLPs (`hidden`: the
preset's sizes by default) on the same `objects` encoding (or the authors' CNN on the raw
codes), masked logits, GAE, clipped surrogate, a KL penalty and the clipped squared value
loss. Written for timing: it runs the full algorithm, but the learning curve is not its
point.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import nn

from benchmarks.peers.usar_numpy import make_vector

CODES = (6, 8, 10)


def object_features(obs: np.ndarray) -> np.ndarray:
    """(N, W, H, 3) codes -> (N, 3*(W+H)+4): the encoding of artjax's `objects` network."""
    obj = obs[..., 0]
    feats = []
    for c in CODES:
        at = obj == c
        feats += [at.any(axis=2), at.any(axis=1)]
    agent = obj == 10
    direction = np.where(agent, obs[..., 2], 0).sum(axis=(1, 2))
    feats.append(np.eye(4, dtype=bool)[direction])
    return np.concatenate(feats, axis=1).astype(np.float32)


def mlp(n_in: int, n_out: int, hidden: tuple[int, ...]) -> nn.Module:
    layers, width = [], n_in
    for h in hidden:
        layers += [nn.Linear(width, h), nn.Tanh()]
        width = h
    return nn.Sequential(*layers, nn.Linear(width, n_out))


def authors_cnn(n_out: int) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(3, 32, 2), nn.ReLU(), nn.MaxPool2d(2), nn.Conv2d(32, 64, 2), nn.ReLU(),
        nn.Conv2d(64, 128, 2), nn.ReLU(), nn.Flatten(), nn.Linear(128 * 6 * 6, n_out),
    )


class Agent(nn.Module):
    def __init__(self, network: str, hidden: tuple[int, ...]):
        super().__init__()
        self.network = network
        if network == "objects":
            n_in = 3 * 34 + 4
            self.actor, self.critic = mlp(n_in, 7, hidden), mlp(n_in, 1, hidden)
        else:
            self.actor, self.critic = authors_cnn(7), authors_cnn(1)

    def encode(self, obs: np.ndarray) -> torch.Tensor:
        if self.network == "objects":
            return torch.from_numpy(object_features(obs))
        return torch.from_numpy(obs.astype(np.float32)).permute(0, 3, 1, 2)

    def forward(self, x, mask):
        logits = self.actor(x).masked_fill(~mask, -1e9)
        return logits, self.critic(x).squeeze(-1)


class TorchPPO:
    """The peer's training state; `update()` runs one PPO iteration (rollout, GAE, epochs of
    minibatches) and returns its wall time. One object per run, so a benchmark can time
    updates one at a time, in step with other processes (`ppo_throughput.py --lockstep`)."""

    def __init__(self, network: str = "objects", num_envs: int = 64, steps: int = 128,
                 minibatch: int = 256, epochs: int = 4, seed: int = 0,
                 hidden: tuple[int, ...] | None = None):
        if hidden is None:
            from artjax.presets import preset

            hidden = preset("usar").ppo.network.hidden
        torch.manual_seed(seed)
        self.num_envs, self.steps, self.minibatch, self.epochs = num_envs, steps, minibatch, epochs
        self.venv = make_vector(num_envs, seed=seed)
        self.obs, info = self.venv.reset(seed=seed)
        self.mask = info["action_mask"].astype(bool)
        self.agent = Agent(network, tuple(hidden))
        self.opt = torch.optim.Adam(self.agent.parameters(), lr=2e-3, eps=1e-5)
        self.ep_ret = np.zeros(num_envs, np.float64)
        self.updates = 0
        self.curve = []  # (env steps, mean return of the episodes that ended in the update, n)

    def update(self) -> float:
        gamma, lam, clip, vf_clip, kl_coeff = 0.99, 0.8, 0.2, 10.0, 0.5
        agent, opt, venv = self.agent, self.opt, self.venv
        num_envs, steps, minibatch = self.num_envs, self.steps, self.minibatch
        obs, mask, ep_ret = self.obs, self.mask, self.ep_ret
        t0 = time.perf_counter()
        finished = []
        xs, masks, acts, logps, olds, vals, rews, dones = [], [], [], [], [], [], [], []
        with torch.no_grad():
            for _ in range(steps):
                x, m = agent.encode(obs), torch.from_numpy(mask)
                logits, value = agent(x, m)
                dist = torch.distributions.Categorical(logits=logits)
                a = dist.sample()
                xs.append(x), masks.append(m), acts.append(a), olds.append(logits)
                logps.append(dist.log_prob(a)), vals.append(value)
                obs, r, term, trunc, info = venv.step(a.numpy())
                mask = info["action_mask"].astype(bool)
                rews.append(torch.from_numpy(np.asarray(r, np.float32)))
                dones.append(torch.from_numpy(term | trunc))
                ep_ret += r
                ended = term | trunc
                finished += list(ep_ret[ended])
                ep_ret[ended] = 0.0
            _, last = agent(agent.encode(obs), torch.from_numpy(mask))
            adv = torch.zeros(steps, num_envs)
            gae = torch.zeros(num_envs)
            for t in reversed(range(steps)):
                nxt = last if t == steps - 1 else vals[t + 1]
                cont = (~dones[t]).float()
                delta = rews[t] + gamma * nxt * cont - vals[t]
                gae = delta + gamma * lam * cont * gae
                adv[t] = gae
            ret = adv + torch.stack(vals)
        self.obs, self.mask = obs, mask
        b = {k: torch.cat(v) if k in ("x", "m", "old") else torch.stack(v).reshape(-1)
             for k, v in (("x", xs), ("m", masks), ("a", acts), ("logp", logps), ("old", olds))}
        b_adv, b_ret = adv.reshape(-1), ret.reshape(-1)
        b_adv = (b_adv - b_adv.mean()) / (b_adv.std() + 1e-8)
        n = steps * num_envs
        for _ in range(self.epochs):
            perm = torch.randperm(n)
            for i in range(0, n, minibatch):
                idx = perm[i : i + minibatch]
                logits, value = agent(b["x"][idx], b["m"][idx])
                logp_all = torch.log_softmax(logits, -1)
                logp = logp_all.gather(1, b["a"][idx, None]).squeeze(1)
                ratio = torch.exp(logp - b["logp"][idx])
                a_ = b_adv[idx]
                surr = torch.min(ratio * a_, ratio.clamp(1 - clip, 1 + clip) * a_)
                old = torch.log_softmax(b["old"][idx], -1)
                kl = (old.exp() * (old - logp_all)).sum(-1)
                ent = -(logp_all.exp() * logp_all).sum(-1)
                vf = ((value - b_ret[idx]) ** 2).clamp(0, vf_clip)
                loss = -surr.mean() + kl_coeff * kl.mean() + 0.5 * vf.mean() - 0.01 * ent.mean()
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
        seconds = time.perf_counter() - t0
        self.updates += 1
        self.curve.append((self.updates * n, float(np.mean(finished)) if finished else float("nan"),
                           len(finished)))
        return seconds


def run(network: str = "objects", updates: int = 3, num_envs: int = 64, steps: int = 128,
        minibatch: int = 256, epochs: int = 4, seed: int = 0,
        hidden: tuple[int, ...] | None = None) -> dict:
    """Train for `updates` PPO iterations; returns steps/s of the timed (all but first).
    `hidden`: the `objects` MLP's sizes (default: artjax's USAR preset's; the CNN has none)."""
    ppo = TorchPPO(network, num_envs, steps, minibatch, epochs, seed, hidden)
    times = [ppo.update() for _ in range(updates)]
    timed = times[1:] or times
    return {"steps_per_s": steps * num_envs / float(np.median(timed)), "update_s": timed,
            "curve": ppo.curve}
