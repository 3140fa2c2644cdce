"""`make bench`: the suite's --quick smoke run and the generated section of RESULTS.md.

Structure only: speeds are never asserted (the machine is shared and noisy)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import results_section as rs
from benchmarks import suite

ROOT = Path(__file__).resolve().parents[2]
HAND_WRITTEN = ("# Benchmark results\n\nIntro kept.\n\n## Environment stepping\n\n"
                "Old analysis.\n")
TARGETS = ("20x the torch peer", ">= 3x the torch peer", "80% of the matmul peak",
           "50x the NumPy peer", "< 10% of an ART run", "compile < 30 s", "No recompilation")


def fake_suite() -> dict:
    """A suite result of every part, with made-up numbers, in the shapes the scripts write."""
    env_rows = []
    for n in (64, 1024):
        env_rows += [{"impl": "numpy+gymnasium", "env": "usar", "num_envs": n, "steps_per_s": 2e4,
                      "compile_s": 0.0},
                     {"impl": "jax", "env": "usar", "num_envs": n, "steps_per_s": 1e6,
                      "compile_s": 3.0},
                     {"impl": "jumanji", "env": "PacMan-v1", "num_envs": n, "steps_per_s": 1e5,
                      "compile_s": 2.0},
                     {"impl": "jax", "env": "pacman", "num_envs": n, "steps_per_s": 3e5,
                      "compile_s": 2.0}]
    ppo = [{"impl": "torch 2.13.0+cpu", "network": net, "seeds": 1, "steps_per_s": 1e4,
            "first_update_s": None, "fraction_of_matmul_peak": 0.03, "ratio_vs_torch": 1.0,
            "peak_rss_mb": 600} for net in ("objects", "authors_cnn")]
    ppo += [{"impl": "jax", "network": "objects", "seeds": 5, "devices": d, "steps_per_s": 1e5,
             "first_update_s": 5.0, "fraction_of_matmul_peak": 0.3, "ratio_vs_torch": 10.0 + d,
             "peak_rss_mb": 700, "hidden": [32, 32]} for d in (1, 2)]
    ppo += [{"impl": "jax", "network": "authors_cnn", "seeds": 1, "devices": 1,
             "steps_per_s": 900, "first_update_s": 18.0, "fraction_of_matmul_peak": 0.35,
             "ratio_vs_torch": 0.9, "peak_rss_mb": 900}]

    def method(name, adapting):
        row = {"method": name, "teacher": "untrained", "init_compile_s": 2.0,
               "first_chunk_compile_s": 8.0, "compile_total_s": 10.0,
               "programs": {"p0": {"plan": "advise x1", "compile_s": 8.0}},
               "recompiled": False, "max_traces": 1, "rechecked_chunks": 4,
               "config": {"batch": 512, "teacher_steps": 20480, "adapt_iterations": 500,
                          "teacher_batch": 512}}
        if adapting:
            row["split"] = {"fit_s": 1.0, "student_s": 0.5, "adapt_s": 10.0, "total_s": 11.5,
                            "fit_fraction": 1 / 11.5, "adaptations": 1}
            row["projection"] = {"fit_s": 1.0, "student_s": 30.0, "adapt_s": 10.0,
                                 "total_s": 41.0, "fit_fraction": 1 / 41, "at_preset_scale": True}
        return row

    art = {e: {"teacher": "untrained", "updates": 5, "repeats": 3, "peak_rss_mb": 1000,
               "wall_s": 100, "methods": [method("no_advice", False), method("art", True)]}
           for e in ("navigation", "usar")}
    ski = [{"workers": 1, "rollout_sps": 1949.0, "loop_sps": 2528.0, "overhead": 0.297,
            "cells": {"speed-up vs 1 worker (rollout / loop)": "1.00x / 1.00x"}}]
    idle = {**suite.machine("idle"), "load_average_start": 0.1, "load_average_end": 1.0}
    return {"quick": False, "repeats": 3, "wall_s": 600,
            "machine": idle,
            "parts": {"env": {"command": "env", "rows": env_rows},
                      "ppo": {"command": "ppo", "matmul_peak": 2.4e11, "timed_updates": 3,
                              "matmul_peak_readings": [2.4e11, 2.1e11], "rows": ppo},
                      "art": {"command": "art", "envs": art},
                      "skiing": {"command": "ski", "header": "ALE Skiing", "rows": ski}},
            "errors": {}}


def check_section(text: str, parts=("env", "ppo", "art", "skiing")) -> str:
    assert text.count(rs.BEGIN) == 1 and text.count(rs.END) == 1
    section = text.split(rs.BEGIN, 1)[1].split(rs.END, 1)[0]
    assert "Machine: " in section and "### Speed targets" in section
    titles = {"env": "### Environment stepping", "ppo": "### PPO against the torch peer",
              "art": "### The ART pipeline", "skiing": "### Skiing"}
    for p in parts:
        assert titles[p] in section
    for line in section.splitlines():  # every table row has its header's number of cells
        if line.startswith("|"):
            assert line.endswith("|")
    tables = [b for b in section.split("\n\n") if b.startswith("| ")]
    for t in tables:
        rows = t.splitlines()
        assert rows[1].startswith("|---")
        assert len({r.count("|") for r in rows}) == 1, t
    return section


@pytest.mark.timeout(60)
def test_generated_section_is_inserted_once_and_keeps_the_hand_written_text():
    section = rs.render(fake_suite())
    once = rs.update(HAND_WRITTEN, section)
    assert once.index(rs.BEGIN) < once.index("## Environment stepping")
    assert once.startswith("# Benchmark results\n\nIntro kept.\n\n")
    assert "Old analysis." in once
    body = check_section(once)
    for target in TARGETS:
        assert target in body
    # 10x < 20x; 12.00x is the best 5-seed row; the fitting share holds.
    targets = body.split("### Speed targets", 1)[1].split("###", 1)[0]
    assert "12.00x" in targets
    assert "compact network, 5 seeds: >= 20x the torch peer | 12.00x" in targets
    assert targets.count("**no**") == 3 and targets.count("**yes**") == 4
    assert "### Peak RSS" in body and "ART pipeline, usar (all its methods) | 1,000 MB" in body
    # the peak's two readings are named
    assert ("**240 GFLOP/s** (the higher of its readings before and after the rows, "
            "240 and 210)") in body
    # the compact network's sizes come from its rows (a row without them ran the 64x64 one)
    assert "| `objects` MLP 32x32 (compact) | JAX (jax) | 5 |" in body
    assert "| `objects` MLP 64x64 (compact) | torch (torch 2.13.0+cpu) | 1 |" in body
    loaded = fake_suite()
    loaded["machine"]["load_average_start"] = 3.0
    busy = rs.render(loaded).split("### Speed targets", 1)[1].split("###", 1)[0]
    assert busy.count("not judged (machine loaded") == 4 and busy.count("**yes**") == 3
    quick = check_section(rs.update(HAND_WRITTEN, rs.render({**fake_suite(), "quick": True})))
    assert "**yes**" not in quick and "**no**" not in quick and "n/a (--quick)" in quick
    assert "suite wall time 10.0 min." in once
    newer = rs.render({**fake_suite(), "wall_s": 1})
    again = rs.update(once, newer)
    assert again.count(rs.BEGIN) == 1 and "Old analysis." in again
    # The section itself was replaced, exactly: the text around it kept as it was, the
    # new section in place of the old (as a first insertion of it would read).
    assert "suite wall time 0.0 min." in again and "suite wall time 10.0 min." not in again
    head, tail = once.split(rs.BEGIN, 1)[0], once.split(rs.END, 1)[1]
    assert again == head + newer.rstrip("\n") + tail
    assert again == rs.update(HAND_WRITTEN, newer)


@pytest.mark.timeout(60)
def test_missing_parts_and_errors_are_reported_not_fatal():
    s = fake_suite()
    del s["parts"]["ppo"], s["parts"]["skiing"]
    s["errors"] = {"skiing": "RuntimeError: no table"}
    body = check_section(rs.update(HAND_WRITTEN, rs.render(s)), parts=("env", "art"))
    assert "### PPO against" not in body
    assert "failed in this run" in body and "skiing: RuntimeError" in body


@pytest.mark.timeout(60)
def test_env_target_is_judged_on_the_pinned_run_against_its_own_peer():
    s = fake_suite()
    rows = []
    for cores, jax_sps, peer_sps, devices in ((1, 1.2e6, 4e4, 1), (2, 1.0e6, 5e4, 1),
                                              (2, 1.5e6, 5e4, 2)):
        rows.append({"impl": "jax", "env": "usar", "num_envs": 1024, "devices": devices,
                     "cores": cores, "steps_per_s": jax_sps, "compile_s": 2.0})
        if devices == 1:
            rows.append({"impl": "numpy+gymnasium", "env": "usar", "num_envs": 1024,
                         "cores": cores, "steps_per_s": peer_sps, "compile_s": 0.0})
    s["parts"]["env"]["rows"] = rows
    s["parts"]["ppo"]["rows"].append(
        {"impl": "jax, 2 pinned processes", "network": "objects", "seeds": 5, "devices": 1,
         "processes": 2, "steps_per_s": 2e5, "first_update_s": 5.0,
         "fraction_of_matmul_peak": 0.4, "ratio_vs_torch": 14.0, "peak_rss_mb": 700})
    body = check_section(rs.update(HAND_WRITTEN, rs.render(s)))
    targets = body.split("### Speed targets", 1)[1].split("###", 1)[0]
    # 1.2M / 40k (the pinned run's own peer), not 1.0M / 50k; the sharded row vs its peer.
    assert "30.0x at 1,024 envs, pinned to one core, as the peer" in targets
    assert "with the envs over 2 devices, 2 cores: 30.0x" in targets
    assert "14.00x (best 5-seed row: 2 pinned processes)" in targets
    table = body.split("### Environment stepping", 1)[1].split("###", 1)[0]
    assert "| usar | 1,024 | 1 | 1 | 1,200,000 | NumPy+gymnasium USAR 40,000 | **30.0x** |" in table
    assert "| usar | 1,024 | 1 | 2 | 1,000,000 | NumPy+gymnasium USAR 50,000 | **20.0x** |" in table


def _lockstep(network, seeds, ratios, fractions):
    rounds = [{"ratio_vs_torch": r, "jax_fraction_of_matmul_peak": f} for r, f in
              zip(ratios, fractions, strict=True)]
    n = len(ratios)
    med = {"ratio_vs_torch": sorted(ratios)[n // 2], "ratio_min": min(ratios),
           "ratio_max": max(ratios), "jax_steps_per_s": 1500.0, "torch_steps_per_s": 800.0,
           "matmul_peak": 1.6e11, "jax_fraction_of_matmul_peak": sorted(fractions)[n // 2],
           "jax_fraction_of_matmul_peak_executed": 0.5, "torch_fraction_of_matmul_peak": 0.4}
    return {"network": network, "layout": "pinned", "seeds": seeds, "rounds": rounds,
            "median": med, "jax": {"impl": "jax, 2 pinned processes", "hidden": []},
            "torch": {"impl": "torch"}}


@pytest.mark.timeout(60)
def test_lockstep_medians_decide_the_ppo_targets():
    s = fake_suite()
    s["parts"]["ppo"]["lockstep_command"] = "python benchmarks/ppo_throughput.py --lockstep"
    s["parts"]["ppo"]["lockstep"] = [
        _lockstep("objects", 5, [21.0, 25.0, 19.0], [0.3, 0.3, 0.3]),
        _lockstep("authors_cnn", 5, [1.8, 2.2, 1.9], [0.79, 0.85, 0.81]),
    ]
    body = check_section(rs.update(HAND_WRITTEN, rs.render(s)))
    targets = body.split("### Speed targets", 1)[1].split("###", 1)[0]
    assert ("compact network, 5 seeds: >= 20x the torch peer | 21.00x (lockstep median of 3 "
            "rounds, jax, 2 pinned processes, 5 seed(s); rounds 19.00-25.00x) | **yes**") in targets
    assert ">= 3x the torch peer | 1.90x (lockstep median of 3 rounds" in targets
    assert ">= 80% of the matmul peak | 81.0% (nominal FLOPs, the lower of" in targets
    assert targets.count("**no**") == 1  # 3x torch
    assert "In lockstep: `python benchmarks/ppo_throughput.py --lockstep`" in body
    assert "| authors' CNN (paper) | jax, 2 pinned processes | 5 | 3 | 1.90x | 1.80-2.20x |" in body
    # a round's peak read in a slow spell overstates its share: against the run's highest
    # reading (2.0e11) 1500 steps/s x 13 x 6.8 MFLOP is 66.3%, the lower one, so no
    cnn = s["parts"]["ppo"]["lockstep"][1]
    cnn["median"]["matmul_peak_max"] = 2.0e11
    cnn["jax"].update(flops_forward=6.8e6, flops_forward_executed=4.2e6, flops_per_step_factor=13)
    body = check_section(rs.update(HAND_WRITTEN, rs.render(s)))
    targets = body.split("### Speed targets", 1)[1].split("###", 1)[0]
    assert (">= 80% of the matmul peak | 66.3% (nominal FLOPs, the lower of: the median of each "
            "round's share of its own peak reading, 81.0%, and the median rate over the run's "
            "highest reading, 66.3%") in targets
    assert targets.count("**no**") == 2
    # the targets are at 5 seeds: a run read at 2 is shown, not judged
    cnn["seeds"] = 2
    body = check_section(rs.update(HAND_WRITTEN, rs.render(s)))
    targets = body.split("### Speed targets", 1)[1].split("###", 1)[0]
    assert ("5 seeds: >= 3x the torch peer | 1.90x (lockstep median of 3 rounds, jax, 2 pinned "
            "processes, 2 seed(s); rounds 1.80-2.20x) | not judged (read at 2 seeds, not 5) |"
            ) in targets
    assert targets.count("not judged (read at 2 seeds, not 5)") == 2
    assert targets.count("**no**") == 0


def _suite_file(parts: dict, errors: dict, note: str = "") -> dict:
    return {"suite": "benchmarks/suite.py", "parts": parts, "errors": errors,
            "machine": {"cpu": "X", "date": "2026-12-21T10:00:00", "note": note,
                        "load_average_start": 0.5, "load_average_end": 1.5}}


@pytest.mark.timeout(60)
def test_merge_replaces_the_rerun_parts_and_says_so():
    base = _suite_file({"env": {"e": 1}, "ppo": {"p": 1}, "art": {"a": 1}},
                       {"art/usar": "boom", "ppo": "old failure"}, note="first run")
    rerun = _suite_file({"ppo": {"p": 2}}, {}, note="ignored")
    rerun["machine"].update(date="2026-12-21T15:00:00", load_average_start=1.0,
                            load_average_end=1.8)
    out = suite.merged(base, rerun, "after the change")
    assert out["parts"] == {"env": {"e": 1}, "ppo": {"p": 2}, "art": {"a": 1}}
    assert out["errors"] == {"art/usar": "boom"}  # the rerun part's old error is gone
    assert out["machine"]["date"] == "2026-12-21T10:00:00" and out["machine"]["cpu"] == "X"
    assert out["machine"]["note"] == (
        "first run. The ppo part is a rerun on the same machine, merged in: 2026-12-21T15:00:00 "
        "(load average 1.0 / 1.8 at its start / end); after the change.")
    # a rerun part that failed keeps the base's data and records its failure
    out = suite.merged(base, _suite_file({}, {"art/pacman": "new"}), "")
    assert out["parts"]["art"] == {"a": 1} and out["errors"] == {"ppo": "old failure",
                                                               "art/pacman": "new"}
    assert out["machine"]["note"].endswith("at its start / end); failed: art/pacman.")
    assert base["parts"]["ppo"] == {"p": 1}  # the base itself is left as it was


@pytest.mark.timeout(60)
def test_merge_refuses_before_running_anything(tmp_path, capsys):
    with pytest.raises(SystemExit):
        suite.main(["--merge", "--out", str(tmp_path / "suite.json")])
    assert "--merge: name the parts to rerun with --only" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(SystemExit):
        suite.main(["--merge", "--only", "ppo", "--out", str(bad)])
    err = capsys.readouterr().err
    assert f"--merge: {bad} is not a suite file to merge into" in err
    assert bad.read_text() == "[1, 2]"
    with pytest.raises(SystemExit):
        suite.main(["--merge", "--only", "ppo", "--out", str(tmp_path / "missing.json")])
    assert "run the whole suite first, or leave out --merge" in capsys.readouterr().err
    full = tmp_path / "full.json"
    full.write_text(json.dumps({**_suite_file({}, {}), "quick": False}))
    with pytest.raises(SystemExit):
        suite.main(["--merge", "--only", "ppo", "--quick", "--out", str(full)])
    assert "is a full run; rerun its parts the same way" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_lockstep_workers_answer_in_turn():
    # The protocol of `--lockstep`'s workers (no torch needed): set up, `ready`, one value
    # per `go`, the row with peak RSS at the end of stdin.
    from benchmarks import ppo_throughput as pt

    workers = pt._start([pt._Worker("matmul"), pt._Worker("matmul")])
    values = [pt._step(workers) for _ in range(2)]
    rows = [w.close() for w in workers]
    # One value per worker per `go`, each a reading (a number; how fast is not asserted).
    assert [len(vs) for vs in values] == [2, 2]
    assert all(isinstance(v, float) and np.isfinite(v) for vs in values for v in vs)
    assert len(rows) == 2 and all(r["impl"] == "matmul" and "peak_rss_mb" in r for r in rows)
    assert all(w.proc.returncode == 0 for w in workers)


@pytest.mark.timeout(60)
def test_pinned_rows_only_where_there_are_two_cores_to_pin_to(monkeypatch, tmp_path):
    from types import SimpleNamespace

    s = suite.Suite(SimpleNamespace(quick=False, logs=str(tmp_path)))
    monkeypatch.setattr(suite.os, "sched_getaffinity", lambda pid: {0, 1})
    assert {net for net, impl, *_ in s.ppo_plan() if impl == "pinned"} == {"objects",
                                                                           "authors_cnn"}
    monkeypatch.setattr(suite.os, "sched_getaffinity", lambda pid: {0})
    assert all(impl != "pinned" for _, impl, *_ in s.ppo_plan())


@pytest.mark.timeout(60)
def test_skiing_table_is_parsed_from_the_scripts_output():
    out = ("\nALE Skiing, 2 seeds\n\n| workers | rollout | jitted rollout (agent steps/s) "
           "| Python loop | callback overhead | speed-up | policy loop: Python loop + jitted "
           "policy (steps/s) | vs policy loop |\n|---|---|---|---|---|---|---|---|\n"
           "| 1 | plain | 1,949 | 2,528 | +29.7% | 1.00x / 1.00x | 2,001 | -2.6% |\n"
           "| 2 | pipelined | 2,893 | 3,915 | -3.5% | x | 2,700 | +7.1% |\n")
    rows = suite.parse_skiing(out)
    assert [r["workers"] for r in rows] == [1, 2]
    assert [r["rollout"] for r in rows] == ["plain", "pipelined"]
    assert rows[0]["rollout_sps"] == 1949 and rows[0]["loop_sps"] == 2528
    assert rows[0]["overhead"] == pytest.approx(0.297) and rows[1]["overhead"] == -0.035
    assert rows[0]["policy_loop_sps"] == 2001 and rows[1]["vs_policy_loop"] == pytest.approx(0.071)
    assert [r["callback"] for r in rows] == ["pure", "pure"]  # before the column existed
    with_column = out.replace("| rollout |", "| rollout | callback |").replace(
        "| plain |", "| plain | buffer |").replace("| pipelined |", "| pipelined | pure |")
    rows = suite.parse_skiing(with_column)
    assert [r["callback"] for r in rows] == ["buffer", "pure"]
    assert rows[0]["rollout_sps"] == 1949 and rows[1]["overhead"] == -0.035
    assert suite.parse_skiing("no table here") == []


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_suite_writes_json_and_a_well_formed_section(tmp_path):
    import importlib.util

    out, results = tmp_path / "suite.json", tmp_path / "RESULTS.md"
    results.write_text(HAND_WRITTEN)
    # The parts whose peers are installed: `make test` has no `bench` extra (torch for the
    # PPO peer, jumanji for Pacman's), so CI smoke-tests the ART pipeline alone.
    has_bench = all(importlib.util.find_spec(m) for m in ("torch", "jumanji"))
    parts = ["env", "ppo", "art"] if has_bench else ["art"]
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "suite.py"), "--quick",
                    "--only", ",".join(parts), "--out", str(out),
                    "--logs", str(tmp_path / "logs")],
                   check=True, cwd=ROOT, timeout=880)
    data = json.loads(out.read_text())
    assert data["quick"] and data["machine"]["cores"] and data["machine"]["versions"]["jax"]
    ok = [p for p in suite.PARTS if p in data["parts"] and p not in data["errors"]]
    assert set(parts) <= set(ok), data["errors"]
    art = data["parts"]["art"]["envs"]["navigation"]
    assert {m["method"] for m in art["methods"]} == {"no_advice", "art"}
    for m in art["methods"]:
        assert m["max_traces"] == 1 and m["rechecked_chunks"] >= 1
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "results_section.py"),
                    "--suite", str(out), "--results", str(results)], check=True, cwd=ROOT)
    text = results.read_text()
    check_section(text, parts=ok)
    assert "Old analysis." in text and "--quick" in text


def test_the_winograd_text_follows_the_rows_tile():
    """Rows with no tile ran F(3x3, 2x2) on the 7x7x64 layer; rows with `winograd_tile`
    name only that layer's tile; rows with `winograd_layers` list every Winograd layer, as
    the benchmark records them for the current network."""
    old = {"rows": [{"impl": "jax", "network": "authors_cnn"}]}
    mid = {"rows": [{"impl": "torch", "network": "authors_cnn"},
                    {"impl": "jax", "network": "authors_cnn", "winograd_tile": 6}]}
    assert rs._winograd_text(old) == ("7x7x64 -> 6x6x128 layer by F(3x3, 2x2), 2.25x fewer "
                                      "multiply-adds there")
    assert rs._winograd_text(mid) == ("7x7x64 -> 6x6x128 layer by F(6x6, 2x2), 2.94x fewer "
                                      "multiply-adds there")
    from benchmarks.ppo_throughput import network_config, winograd_layers

    layers = winograd_layers(network_config("authors_cnn"), (17, 17, 3))
    assert layers == [{"input": [8, 8, 32], "out": 64, "m": 7},
                      {"input": [7, 7, 64], "out": 128, "m": 6}]
    new = {"rows": [{"impl": "jax", "network": "authors_cnn", "winograd_tile": 6,
                     "winograd_layers": layers}]}
    assert rs._winograd_text(new) == (
        "8x8x32 -> 7x7x64 layer by F(7x7, 2x2), 3.06x fewer multiply-adds there and the "
        "7x7x64 -> 6x6x128 layer by F(6x6, 2x2), 2.94x fewer multiply-adds there")
