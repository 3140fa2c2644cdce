"""The teacher store: which member of a several-seed teacher teaches."""

import json

from artjax.run import teachers


def _write(run_dir, returns):
    run_dir.mkdir(parents=True)
    with open(run_dir / "metrics.jsonl", "w") as f:
        for update, per_seed in enumerate(returns, start=1):
            for seed, r in enumerate(per_seed):
                f.write(json.dumps({"seed": seed, "update": update, "return_mean": r}) + "\n")


def test_the_best_seed_is_the_one_with_the_highest_late_return(tmp_path):
    # 20 updates: the last 10% (2 updates) decide, not the early lead of seed 0
    returns = [[1.0, 0.0, 0.2]] * 18 + [[0.1, 0.5, 0.6], [0.1, 0.7, 0.8]]
    _write(tmp_path / "three", returns)
    assert teachers.best_seed(tmp_path / "three") == 2  # 0.7 against 0.6 and 0.1
    _write(tmp_path / "tie", [[0.5, 0.5]] * 10)
    assert teachers.best_seed(tmp_path / "tie") == 0
    _write(tmp_path / "one", [[0.3]] * 5)
    assert teachers.best_seed(tmp_path / "one") == 0
    _write(tmp_path / "none", [[None, 0.1]] * 10)
    assert teachers.best_seed(tmp_path / "none") == 1


def test_a_several_seed_teacher_is_another_store_entry(tmp_path):
    one = teachers.teacher_config("navigation", "target", root=tmp_path)
    three = teachers.teacher_config("navigation", "target", root=tmp_path, seeds=3)
    assert one.seeds == 1 and three.seeds == 3 and one.out != three.out
    assert one.out.endswith("navigation-target-86a905e755")  # one seed: the store as it was
