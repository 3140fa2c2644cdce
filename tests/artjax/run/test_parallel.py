"""Seeds sharded over 2 host devices give the single-device results, padded seeds dropped.

JAX fixes its device count when its backend starts, so the sharded runs happen in a
subprocess started with XLA_FLAGS=--xla_force_host_platform_device_count=2."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from artjax.run import launch, parallel
from tests.artjax.helpers import child_env

pytestmark = pytest.mark.timeout(600)
ROOT = Path(__file__).resolve().parents[3]

SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
import envs
from artjax.run import parallel
from artjax.train import make_train
from tests.artjax.helpers import tiny_config

assert jax.device_count() == 2, jax.devices()
cfg = tiny_config(seeds=3, chunk_updates=2)
env = envs.make(cfg.env)
trainer = make_train(env, cfg)
keys = jnp.stack([jax.random.PRNGKey(s) for s in range(4)])  # 3 seeds + 1 pad
out = {}
for devices in (1, 2):
    init = parallel.jit_over_seeds(jax.vmap(trainer.init), devices)
    chunk = parallel.jit_over_seeds(jax.vmap(trainer.run_chunk), devices)
    n = 3 if devices == 1 else parallel.padded_seeds(3, devices)
    state = init(parallel.shard(keys[:n], devices))
    if devices == 2:
        assert len(state.params["params"]["actor"]["Dense_0"]["kernel"].sharding.device_set) == 2
    rows = []
    for _ in range(2):
        state, m = chunk(state)
        rows.append({k: np.asarray(parallel.trim(v, 3)).tolist() for k, v in m.items()})
    leaf = np.asarray(parallel.trim(state.params, 3)["params"]["critic"]["Dense_0"]["kernel"])
    out[devices] = {"metrics": rows, "param_sum": float(np.abs(leaf).sum()),
                    "param": leaf.ravel()[:16].tolist()}
print(json.dumps(out))
"""


def test_sharded_seeds_equal_the_single_device_run():
    env = child_env(host_devices=2)
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=540)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    one, two = out["1"], out["2"]
    # The real seeds' parameters, returns and episode counts are bit-identical. The loss
    # diagnostics (means over a minibatch's samples, computed beside the gradients) may
    # differ in the last bits: XLA vectorises those scalar reductions differently for 3
    # seeds on one device than for 2 per device, without touching the gradients.
    assert one["param"] == two["param"] and one["param_sum"] == two["param_sum"]
    diagnostics = {"total_loss", "policy_loss", "vf_loss", "kl", "grad_norm", "entropy",
                   "clip_fraction"}
    for a, b in zip(one["metrics"], two["metrics"], strict=True):
        for k in a:
            x, y = np.asarray(a[k], float), np.asarray(b[k], float)
            if k in diagnostics:
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7, err_msg=k)
            else:
                np.testing.assert_array_equal(x, y, err_msg=k)


def test_padding_and_trimming():
    assert parallel.padded_seeds(5, 2) == 6 and parallel.padded_seeds(4, 2) == 4
    tree = {"a": np.arange(3), "b": np.ones((3, 2))}
    padded = parallel.pad(tree, 4)
    assert padded["a"].tolist() == [0, 1, 2, 2] and padded["b"].shape == (4, 2)
    assert parallel.trim(padded, 3)["a"].tolist() == [0, 1, 2]


def test_more_devices_than_there_are_is_a_clear_error():
    with pytest.raises(ValueError, match="devices: 64 asked for"):
        parallel.check_devices(64)


@pytest.mark.slow
def test_train_on_two_devices_writes_the_single_device_metrics(tmp_path):
    """`artjax train --devices 2`: 3 seeds (padded to 4) over 2 host devices report the
    same seeds' returns and episode counts as one device (the loss diagnostics to the
    last bits, as above)."""
    common = ["train", "--env", "navigation", "--seeds", "3", "--total-steps", "2048",
              "--chunk-updates", "2", "--ppo.num-envs", "8", "--ppo.rollout-length", "32",
              "--ppo.minibatch-size", "64"]
    env = child_env()
    for devices in (1, 2):
        res = subprocess.run([sys.executable, "-m", "artjax", *common, "--devices",
                              str(devices), "--out", str(tmp_path / f"d{devices}")],
                             capture_output=True, text=True, env=env, cwd=ROOT, timeout=400)
        assert res.returncode == 0, res.stderr[-3000:]

    def rows(d):
        return [json.loads(line) for line in open(tmp_path / d / "metrics.jsonl")]

    one, two = rows("d1"), rows("d2")
    assert len(one) == len(two) == 3 * 8  # the padding seed is never reported
    for a, b in zip(one, two, strict=True):
        assert (a["seed"], a["update"], a["episodes"], a["return_mean"]) == (
            b["seed"], b["update"], b["episodes"], b["return_mean"])
        assert a["entropy"] == pytest.approx(b["entropy"], rel=1e-5)  # a diagnostic mean

    # A reader with one device (this process: evaluate, the tables, a teacher) loads the
    # run saved over two, onto its one device, and plays it.
    import jax

    from artjax.run import evaluate

    assert jax.device_count() == 1
    _, _, _, state = launch.open_run(tmp_path / "d2")
    leaf = jax.tree.leaves(state.params)[0]
    assert leaf.shape[0] == 4 and len(leaf.sharding.device_set) == 1  # 3 seeds + padding
    result = evaluate.evaluate_run(tmp_path / "d2", episodes=4)
    assert sorted(result["per_seed"]) == ["0", "1", "2"]


RUNNER_SCRIPT = r"""
import json, sys
from dataclasses import replace
import jax, numpy as np
from artjax import config as C
from artjax import presets
from artjax.run import launch

# Pacman's preset (100 gradient steps per update): float rounding that differs in the last
# bit grows within a few updates, so only a bit-exact member loop passes this.
base = presets.preset("pacman")
out = {}
for name, seeds, seed, devices in (("one", 3, 0, 1), ("two", 3, 0, 2), ("alone", 1, 2, 1)):
    cfg = C.validate(replace(base, seeds=seeds, seed=seed, total_steps=1000 * 6,
                             chunk_updates=3, devices=devices, member_loop="map",
                             out=f"{sys.argv[1]}/{name}"))
    state, _ = launch.train(cfg, progress=False)
    leaf = np.asarray(jax.tree.leaves(state.params)[0])
    out[name] = leaf[:seeds].reshape(seeds, -1)[:, :64].tolist()
print(json.dumps(out))
"""


def test_runs_are_bit_exact_whatever_the_devices(tmp_path):
    """The "map" member loop (one member after another) makes a member's result
    independent of how many share its device: 3 seeds on 1 device, on 2
    devices (padded to 4), and seed 2 trained alone give the same parameters, to the bit."""
    env = child_env(host_devices=2)
    res = subprocess.run([sys.executable, "-c", RUNNER_SCRIPT, str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=540)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["one"] == out["two"]
    assert out["alone"][0] == out["one"][2]
