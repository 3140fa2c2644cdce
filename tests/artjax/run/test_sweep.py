"""A reward sweep: one vmapped program over tasks x seeds gives each member the result of
its task trained alone, writes rows labelled by task, resumes, and evaluates every member
on its own task."""

import json
from dataclasses import replace

import jax
import numpy as np
import pytest

from artjax import config as C
from artjax import presets
from artjax.paper import curves, rubble_sweep
from artjax.run import evaluate, launch, runner

pytestmark = pytest.mark.timeout(600)
TASKS = ("rubble_0.5", "rubble_0.0625")
# Per-update values that are functions of the actions taken (exact), and the loss
# diagnostics, computed beside the gradients, which XLA may vectorise differently when the
# task's params are a vmapped argument instead of a constant (last bits only).
EXACT = ("env_steps", "return_mean", "episode_length_mean", "episodes", "lr", "entropy_coef")


def tiny(out, **kw) -> C.RunConfig:
    base = presets.preset("usar10")
    ppo = replace(base.ppo, num_envs=8, rollout_length=16, minibatch_size=64, num_epochs=2,
                  network=replace(base.ppo.network, hidden=(16,)))
    cfg = replace(base, method="no_advice", seeds=2, total_steps=8 * 16 * 4, chunk_updates=2,
                  out=str(out), ppo=ppo)
    return C.validate(replace(cfg, **kw))


def rows(run_dir):
    return [json.loads(line) for line in open(run_dir / "metrics.jsonl")]


def test_sweep_members_equal_their_single_task_runs(tmp_path):
    sweep = tiny(tmp_path / "no_advice", sweep_tasks=TASKS)
    assert sweep.members == [(t, s) for t in TASKS for s in (0, 1)]
    state, _ = launch.train(sweep, progress=False)
    swept = rows(tmp_path / "no_advice")
    assert {r["task"] for r in swept} == set(TASKS) and len(swept) == 4 * 4
    weights = np.asarray(runner.member_params(envs_make("usar10"), sweep).reward_weights)
    assert weights[:, 0].tolist() == [0.5, 0.5, 0.0625, 0.0625]
    for i, task in enumerate(TASKS):
        alone, _ = launch.train(tiny(tmp_path / task, task=task), progress=False)
        mine = [r for r in swept if r["task"] == task]
        theirs = rows(tmp_path / task)
        assert [(r["seed"], r["update"]) for r in mine] == [
            (r["seed"], r["update"]) for r in theirs]
        for a, b in zip(mine, theirs, strict=True):
            for k, v in b.items():
                if k in EXACT or k in ("seed", "update"):
                    assert a[k] == v, (task, k)
                elif v is not None:
                    np.testing.assert_allclose(a[k], v, rtol=1e-4, atol=1e-6, err_msg=k)
        for x, y in zip(jax.tree.leaves(alone.params), jax.tree.leaves(
                jax.tree.map(lambda p, i=i: p[2 * i:2 * i + 2], state.params)), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # The tasks really differ: rubble pays 8x more in the first, so the value targets do
    # (the returns need completed episodes, which so short a run may not have).
    v0 = [r["vf_loss"] for r in swept if r["task"] == TASKS[0]]
    v1 = [r["vf_loss"] for r in swept if r["task"] == TASKS[1]]
    assert v0 != v1

    result = evaluate.evaluate_run(tmp_path / "no_advice", episodes=16)
    assert set(result["per_task"]) == set(TASKS)
    for task in TASKS:
        table = result["per_task"][task]
        assert set(table["per_seed"]) == {"0", "1"}
        assert 0.0 <= table["aggregate"]["rubble_removed"] <= 1.0
    # A member evaluated alone on its task gives its sweep entry.
    alone = evaluate.evaluate_run(tmp_path / TASKS[1], episodes=16)
    got = result["per_task"][TASKS[1]]["per_seed"]["1"]["victim_found"]
    assert got == pytest.approx(alone["per_seed"]["1"]["victim_found"])
    with pytest.raises(runner.RunError, match="drop --task"):
        evaluate.evaluate_run(tmp_path / "no_advice", episodes=4, task=TASKS[0])

    # Fig. 6 and 7 from these files alone: a panel per task, the evaluation's table.
    table = rubble_sweep.write(tmp_path, ["no_advice"])
    assert (tmp_path / "fig6.png").exists() and (tmp_path / "fig7.png").exists()
    md = table.read_text()
    for task in TASKS:
        assert f"| {task.split('_')[1]} | no_advice |" in md
    saved = json.loads((tmp_path / "fig6.json").read_text())
    half = saved["per_task"]["rubble_0.5"]["no_advice"]
    assert half["victim_found"]["mean"] == pytest.approx(
        100 * result["per_task"]["rubble_0.5"]["aggregate"]["victim_found"])
    with pytest.raises(ValueError, match="sweep over 2 tasks"):
        curves.load_metric(tmp_path / "no_advice")
    (tmp_path / "fig6.png").unlink()
    from artjax import cli

    assert cli.main(["plot", str(tmp_path), "--methods", "no_advice"]) == 0  # files alone
    assert (tmp_path / "fig6.png").exists()


def test_sweep_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    from tests.artjax.helpers import crash_after

    cfg = tiny(tmp_path / "full", sweep_tasks=TASKS, seeds=1)
    full, _ = launch.train(cfg, progress=False)
    stopped = replace(cfg, out=str(tmp_path / "stopped"))
    crash_after(monkeypatch, 1, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        launch.train(stopped, progress=True)
    monkeypatch.undo()
    resumed, _ = launch.train(stopped, resume=True, progress=False)
    for x, y in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert rows(tmp_path / "full") == rows(tmp_path / "stopped")


@pytest.mark.parametrize("kw, field", [
    ({"sweep_tasks": ("rubble_0.5", "nope")}, "sweep_tasks: unknown task"),
    ({"sweep_tasks": ("rubble_0.5", "rubble_0.5")}, "names a task twice"),
    ({"sweep_tasks": ("rubble_0.25",), "task": "rubble_0.5"}, "task: 'rubble_0.5' is not one"),
    ({"sweep_tasks": TASKS, "method": "ideal"}, "one teacher per task"),
])
def test_bad_sweeps_are_refused_before_compiling(tmp_path, kw, field):
    with pytest.raises(C.ConfigError, match=field):
        tiny(tmp_path / "x", **kw)


def test_cli_sweep_flag_takes_a_comma_list():
    from artjax import cli

    args = cli.build_parser().parse_args(
        ["train", "--env", "usar10", "--sweep-tasks", "rubble_0.25,rubble_0.125"])
    cfg = cli._train_config(args)
    assert cfg.sweep_tasks == ("rubble_0.25", "rubble_0.125") and cfg.task == "rubble_0.25"


def envs_make(name):
    import envs

    return envs.make(name)


SHARDED = r"""
import json, sys
from dataclasses import replace
from pathlib import Path
import jax, numpy as np
from artjax.run import launch
from tests.artjax.run.test_sweep import TASKS, tiny

assert jax.device_count() == 2
out = Path(sys.argv[1])
rows = {}
for devices in (1, 2):
    cfg = tiny(out / f"d{devices}", sweep_tasks=TASKS + ("rubble_0.125",), seeds=1,
               devices=devices)  # 3 members: padded to 4 on 2 devices
    state, _ = launch.train(cfg, progress=False)
    rows[devices] = [json.loads(l) for l in open(out / f"d{devices}" / "metrics.jsonl")]
    leaf = np.asarray(jax.tree.leaves(state.params)[0])[:3]
    rows[f"p{devices}"] = leaf.ravel()[:32].tolist()
print(json.dumps(rows))
"""


def test_sweep_members_sharded_over_two_devices_equal_one_device(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from tests.artjax.helpers import child_env

    root = Path(__file__).resolve().parents[3]
    env = child_env(host_devices=2)
    res = subprocess.run([sys.executable, "-c", SHARDED, str(tmp_path)], capture_output=True,
                         text=True, env=env, cwd=root, timeout=500)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    # Within float rounding (3 members on one device vs 2 per device vectorise the
    # task-dependent terms differently); every action, hence every return, the same.
    np.testing.assert_allclose(out["p2"], out["p1"], rtol=1e-5, atol=1e-7)
    for a, b in zip(out["1"], out["2"], strict=True):
        for k, v in a.items():
            if k in EXACT or k in ("seed", "task", "update"):
                assert b[k] == v, k
            elif v is not None:
                np.testing.assert_allclose(b[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
