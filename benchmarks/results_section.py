"""Write `make bench`'s results (benchmarks/suite.json) into benchmarks/RESULTS.md.

Only the generated section between the two markers below is rewritten; the hand-written
analysis around it is kept. Without markers the section goes before the file's first `## `
heading. One table per comparison with its ratios, the issue-9 targets (which hold), and the
machine.

    python benchmarks/results_section.py                       # suite.json -> RESULTS.md
    python benchmarks/results_section.py --suite /tmp/s.json --results /tmp/RESULTS.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.ppo_throughput import lockstep_conservative_shares  # noqa: E402

BENCH = Path(__file__).resolve().parent
BEGIN = "<!-- make bench: begin -->"
END = "<!-- make bench: end -->"
ENV_TARGET_ENVS = 1024  # the env-stepping ratio is read at this batch (the largest if absent)


def _f(x, fmt="{:,.0f}", none="-"):
    return none if x is None else fmt.format(x)


def _ratio(x):
    return _f(x, "{:.2f}x")


def _table(head: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


QUICK = {"on": False}  # set by render: a --quick run judges no target


def _holds(ok) -> str:
    if QUICK["on"] and ok is not None:
        return "n/a (--quick)"
    return "n/a" if ok is None else ("**yes**" if ok else "**no**")


# Speed targets against a peer, or against the machine's peak, are judged only on a machine
# that was not loaded beyond its cores (set by render): under load the peers did not slow
# down alike (the torch peer lost 20x in the first shared run, JAX near nothing).
LOADED = {"why": ""}


def _speed(ok) -> str:
    if LOADED["why"] and ok is not None and not QUICK["on"]:
        return f"not judged ({LOADED['why']})"
    return _holds(ok)


# --- the tables ------------------------------------------------------------------------------
def machine_lines(s: dict) -> list[str]:
    m = s.get("machine", {})
    v = m.get("versions", {})
    vers = ", ".join(f"{k} {x}" for k, x in v.items() if x)
    ram = f"{m['ram_gb']:.0f} GB RAM" if m.get("ram_gb") else "RAM unknown"
    lines = [f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores "
             f"({m.get('cores_usable', '?')} usable), {ram}, Python {m.get('python', '?')}; "
             f"{vers}. Run {m.get('date', '?')}, load average {m.get('load_average_start', 0):.1f}"
             f" at the start, {m.get('load_average_end', 0):.1f} at the end; suite wall time "
             f"{s.get('wall_s', 0) / 60:.1f} min."]
    if m.get("note"):
        lines += ["", f"Note: {m['note']}"]
    if s.get("quick"):
        lines += ["", "**A `--quick` smoke run: tiny sizes, 1 repeat; its numbers mean nothing.**"]
    return lines


def env_rows(part: dict) -> tuple[list[str], dict]:
    rows = part.get("rows", [])
    by = {}
    for r in rows:  # `cores`: the cores the run could use (1: pinned, `--pin-core`)
        key = (r["impl"], r["env"], r.get("devices", 1), r.get("cores"))
        by.setdefault(r["num_envs"], {})[key] = r
    out = []
    for n in sorted(by):
        g = by[n]
        for (impl, env, devices, cores), r in sorted(
                g.items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][3] or 0)):
            if impl != "jax":
                continue
            numpy = g.get(("numpy+gymnasium", "usar", 1, cores))  # the same run's peers
            jum = g.get(("jumanji", "PacMan-v1", 1, cores))
            peer, ratio = "-", None
            if env == "usar" and numpy:
                peer, ratio = f"NumPy+gymnasium USAR {numpy['steps_per_s']:,.0f}", \
                    r["steps_per_s"] / numpy["steps_per_s"]
            elif env == "pacman" and jum and devices == 1:  # Jumanji runs on one device
                peer, ratio = f"Jumanji PacMan-v1 {jum['steps_per_s']:,.0f}", \
                    r["steps_per_s"] / jum["steps_per_s"]
            out.append([env, f"{n:,}", devices, cores if cores else "-", _f(r["steps_per_s"]),
                        peer, f"**{ratio:.1f}x**" if ratio else "-",
                        _f(r["compile_s"], "{:.1f}")])
    # The target: USAR vs the NumPy peer at ENV_TARGET_ENVS (else the largest batch run), on
    # one device with the fewest cores (pinned to one where measured: the peer has one); the
    # sharded row beside it.
    def one_device(g):
        keys = [k for k in g if k[:3] == ("jax", "usar", 1)
                and ("numpy+gymnasium", "usar", 1, k[3]) in g]
        return min(keys, key=lambda k: k[3] or 0) if keys else None

    with_peer = [n for n in by if one_device(by[n])]
    target = {}
    if with_peer:
        n = ENV_TARGET_ENVS if ENV_TARGET_ENVS in with_peer else max(with_peer)
        key = one_device(by[n])
        peer_sps = by[n][("numpy+gymnasium", "usar", 1, key[3])]["steps_per_s"]
        target = {"envs": n, "ratio": by[n][key]["steps_per_s"] / peer_sps, "cores": key[3]}
        wide = [(r, by[n].get(("numpy+gymnasium", "usar", 1, c))) for (i, e, d, c), r
                in by[n].items() if i == "jax" and e == "usar" and d > 1]
        wide = [(r, p) for r, p in wide if p]
        if wide:
            r, p = wide[0]
            target["wide"] = (r["devices"], r["steps_per_s"] / p["steps_per_s"])
    lines = [f"Command: `{part.get('command', '')}` (JAX: median of the timed runs after a "
             "compiling one; random legal actions, auto-reset included; `cores`: the cores "
             "the run could use, 1 = the process pinned to one core before JAX started, so "
             "XLA ran on one thread; `devices` > 1: the env axis sharded over that many host "
             "devices, one per core; each JAX row against the peers of its own run, which "
             "use one core).", ""]
    lines += _table(["env", "envs", "devices", "cores", "JAX steps/s", "peer steps/s",
                     "JAX / peer", "JAX compile s"], out)
    return lines, target


def _layout(row: dict) -> str:
    """How a JAX row ran: its devices in one process, or its pinned processes."""
    if row.get("processes"):
        return f"{row['processes']} pinned processes"
    return f"{row.get('devices', 1)} device(s)"


def _readings(part: dict) -> str:
    """The peak's readings before and after the rows, where the run took two."""
    r = part.get("matmul_peak_readings")
    if not r:
        return ""
    return (" (the higher of its readings before and after the rows, "
            f"{' and '.join(f'{x / 1e9:.0f}' for x in r)})")


def _winograd_text(part: dict) -> str:
    """The convolutions the run's JAX CNN rows ran by Winograd and their tiles: rows from
    without `winograd_layers` ran only the 7x7x64 layer so, named by their `winograd_tile`
    (rows with neither: F(3x3))."""
    from artjax.nn import winograd

    jax_rows = [r for r in part.get("rows", [])
                if r.get("network") == "authors_cnn" and not r["impl"].startswith("torch")]
    layers = next((r["winograd_layers"] for r in jax_rows if "winograd_layers" in r), None)
    if layers is None:
        m = max((r.get("winograd_tile", 3) for r in jax_rows), default=3)
        layers = [{"input": [7, 7, 64], "out": 128, "m": m}]
    parts = []
    for layer in layers:
        (h, w, c), m = layer["input"], layer["m"]
        fewer = 4 * (h - 1) * (w - 1) / winograd.products((h, w, c), m)  # direct: 4 an output
        parts.append(f"{h}x{w}x{c} -> {h - 1}x{w - 1}x{layer['out']} layer by "
                     f"F({m}x{m}, 2x2), {fewer:.2f}x fewer multiply-adds there")
    return " and the ".join(parts) if parts else "no layer"


def network_label(row: dict) -> str:
    """A PPO row's network: the compact `objects` MLP with its hidden sizes (rows from
    before they were recorded ran the 64x64 one), or the authors' CNN."""
    if row["network"] == "objects":
        sizes = "x".join(str(h) for h in row.get("hidden", (64, 64)))
        return f"`objects` MLP {sizes} (compact)"
    return {"authors_cnn": "authors' CNN (paper)"}.get(row["network"], row["network"])


def ppo_rows(part: dict) -> tuple[list[str], dict]:
    peak = part.get("matmul_peak")
    rows = []
    for r in part.get("rows", []):
        side = "torch" if r["impl"].startswith("torch") else "JAX"
        rows.append([network_label(r), f"{side} ({r['impl']})",
                     r["seeds"], r.get("devices", "-"), _f(r["steps_per_s"]),
                     _ratio(r.get("ratio_vs_torch")),
                     _f(100 * r["fraction_of_matmul_peak"], "{:.1f}%"),
                     _f(100 * r.get("fraction_of_matmul_peak_executed",
                                    r["fraction_of_matmul_peak"]), "{:.1f}%"),
                     _f(r.get("first_update_s"), "{:.1f} s"),
                     _f(r.get("peak_rss_mb"), "{:,.0f} MB")])
    jax_rows = [r for r in part.get("rows", []) if not r["impl"].startswith("torch")]
    compact5 = [r for r in jax_rows if r["network"] == "objects" and r["seeds"] == 5]
    cnn = [r for r in jax_rows if r["network"] == "authors_cnn"]
    target = {
        "compact5": max(compact5, key=lambda r: r["ratio_vs_torch"] or 0) if compact5 else None,
        "cnn": max(cnn, key=lambda r: r["ratio_vs_torch"] or 0) if cnn else None,
        "cnn_peak": max(cnn, key=lambda r: r["fraction_of_matmul_peak"]) if cnn else None,
    }
    lines = [f"Command: `{part.get('command', '')}`; SPEC.md's USAR settings (batch 8192 = 64 "
             f"envs x 128 steps, minibatch 256, 4 epochs); steps/s from the median of "
             f"{part.get('timed_updates', '?')} timed updates after the first (compiling) one; "
             f"float32 matmul peak in this run **{_f(peak and peak / 1e9, '{:.0f}')} GFLOP/s**"
             f"{_readings(part)}. "
             "`of matmul peak`: the network's nominal FLOPs (convolutions counted as direct "
             "ones, the same for both sides) per second over that peak; `executed`: the "
             "products each side actually runs (the JAX side runs, by Winograd's "
             f"minimal filtering, the CNN's {_winograd_text(part)}).",
             ""]
    lines += _table(["network", "side", "seeds", "devices", "steps/s (all seeds)", "vs torch",
                     "of matmul peak", "executed", "first update", "peak RSS"], rows)
    if part.get("lockstep"):
        lines += [""] + lockstep_lines(part)
        by_net = {r["network"]: r for r in part["lockstep"]}
        target["lockstep"] = by_net
    return lines, target


def lockstep_lines(part: dict) -> list[str]:
    """The rows timed in turn (`--lockstep`): the medians over rounds the targets use."""
    rows = []
    for r in part["lockstep"]:
        m, j = r["median"], r["jax"]
        rows.append([network_label(r | {"hidden": j.get("hidden", [])}), j["impl"], r["seeds"],
                     len(r["rounds"]), _ratio(m["ratio_vs_torch"]),
                     f"{m['ratio_min']:.2f}-{m['ratio_max']:.2f}x", _f(m["jax_steps_per_s"]),
                     _f(m["torch_steps_per_s"]), _f(m["matmul_peak"] / 1e9),
                     _f(100 * m["jax_fraction_of_matmul_peak"], "{:.1f}%"),
                     _f(100 * m["jax_fraction_of_matmul_peak_executed"], "{:.1f}%"),
                     _f(100 * m["torch_fraction_of_matmul_peak"], "{:.1f}%")])
    return [f"In lockstep: `{part.get('lockstep_command', '')}`. Every process is set up and "
            "compiled first; then each round runs one torch update, one JAX update (all its "
            "processes at once) and one matmul peak reading, seconds apart, in alternating "
            "order, so each round's ratio and share of the peak come from one state of the "
            "machine (whose speed moved by up to 2x within minutes between the separate "
            "rows above). Medians over the rounds; the targets are read from these.", ""] + _table(
        ["network", "JAX layout", "seeds", "rounds", "vs torch (median)", "rounds' range",
         "JAX steps/s", "torch steps/s", "peak GFLOP/s", "JAX of its round's peak",
         "executed", "torch of its round's peak"], rows)


def art_rows(part: dict) -> tuple[list[str], dict]:
    envs = part.get("envs", {})
    split_rows, compile_rows = [], []
    fits, compiles, recompiled, rechecked = [], [], [], 0
    methods = []
    for env, d in envs.items():
        for m in d["methods"]:
            if m["method"] not in methods:
                methods.append(m["method"])
            compiles.append((m["first_chunk_compile_s"], env, m["method"]))
            recompiled += [(env, m["method"])] if m["recompiled"] or m["max_traces"] > 1 else []
            rechecked += m["rechecked_chunks"]
            if "split" in m:
                s, p = m["split"], m["projection"]
                fits.append((p["fit_fraction"], s["fit_fraction"], env, m["method"],
                             p["at_preset_scale"]))
                split_rows.append([
                    env, m["method"], _f(s["fit_s"], "{:.2f}"), _f(s["student_s"], "{:.2f}"),
                    _f(s["adapt_s"], "{:.2f}"), _f(s["total_s"], "{:.2f}"),
                    _f(100 * s["fit_fraction"], "{:.1f}%"),
                    f"{_f(p['fit_s'], '{:.1f}')} / {_f(p['student_s'], '{:.0f}')} / "
                    f"{_f(p['adapt_s'], '{:.0f}')} s", f"**{100 * p['fit_fraction']:.1f}%**"])
    for m in methods:
        cells = [m]
        for d in envs.values():
            row = next((x for x in d["methods"] if x["method"] == m), None)
            cells.append("-" if row is None else
                         f"{row['first_chunk_compile_s']:.1f} (init {row['init_compile_s']:.1f}; "
                         f"{len(row['programs'])} prog., all {row['compile_total_s']:.1f})")
        compile_rows.append(cells)
    first = next(iter(envs.values()), {})
    teachers = "; ".join(f"{e}: {d['teacher']}" for e, d in envs.items())
    cfgs = "; ".join(
        f"{e}: batch {c['batch']:,}, D_T {c['teacher_steps']:,} steps, TTI "
        f"{c['adapt_iterations']} x {c['teacher_batch']:,}"
        for e, c in ((e, d["methods"][0]["config"]) for e, d in envs.items() if d["methods"]))
    lines = [f"Command: `{part.get('command', '')}`: each env's preset (networks, batches, "
             f"D_T size, the teacher's iterations per adaptation) for {first.get('updates', '?')} "
             "chunks of one update, 1 seed, ART's schedule moved so it adapts once (after "
             "update 3); no persistent compilation cache. Sizes: " + cfgs + ". Teachers: "
             + teachers + ".", "",
             "Time split of the adapting methods (median of "
             f"{first.get('repeats', '?')} passes with the compiled programs; fit = collecting "
             "D_T with the teacher and fitting M, the whole of `init`; adaptation = fitting E "
             "on D_S and the teacher's PPO iterations, the adaptation chunk less one student "
             "update). The last two columns put the measured costs onto the preset's whole "
             "schedule (all its updates, each at the cost of its kind, and all its "
             "adaptations; plain updates after the cut-off costed as advising ones): what one "
             "seed's ART run would spend.", ""]
    lines += _table(["env", "method", "fit s", "student s", "adaptation s", "pass s",
                     "fit share (pass)", "preset run: fit / student / adaptation",
                     "fit share (preset run)"], split_rows)
    lines += ["", "Compile time per method (s): the first chunk's program (trace + lowering + "
              "XLA compile), then `init`'s, the number of chunk programs the run compiled (one "
              "per distinct plan of the schedule) and all of them together:", ""]
    lines += _table(["method", *envs.keys()], compile_rows)
    target = {"fits": fits, "compiles": compiles, "recompiled": recompiled,
              "rechecked": rechecked}
    return lines, target


def skiing_rows(part: dict) -> list[str]:
    def speed_up(cells):
        return next((v for k, v in cells.items() if k.startswith("speed-up")), "-")

    rows = [[r["workers"], r.get("rollout", "plain"), r.get("callback", "pure"),
             _f(r.get("rollout_sps")),
             _f(r.get("loop_sps")),
             _f(None if r.get("overhead") is None else 100 * r["overhead"], "{:+.1f}%"),
             speed_up(r["cells"]), r["cells"].get("rollout step: host + outside (ms)", "-"),
             _f(r.get("policy_loop_sps")),
             _f(None if r.get("vs_policy_loop") is None else 100 * r["vs_policy_loop"],
                "{:+.1f}%")]
            for r in part.get("rows", [])]
    lines = [f"Command: `{part.get('command', '')}` ({part.get('header', '')}). Overhead: the "
             "jitted PPO rollout (JAX policy, the emulators behind a host callback: `buffer` "
             "`jax.experimental.buffer_callback`, Skiing's default, `pure` `jax.pure_callback`; "
             "`plain` one host call per step, `pipelined` two half-batches in turn, one "
             "emulating while the policy acts on the other) against the same frames stepped from"
             " a Python loop. Speed-ups against 1 worker's plain rollout (the loop's: 1 worker's"
             " loop). The bare loop pays for emulation only; the policy loop is the host-driven "
             "design a trainer would use instead (the same frames, a jitted policy called and "
             "waited for every step), and `vs policy loop` the rollout's time against it.", ""]
    lines += _table(["workers", "rollout", "callback", "jitted rollout (agent steps/s)",
                     "Python loop, same frames", "callback overhead",
                     "speed-up vs 1 worker (rollout / loop)",
                     "rollout step: host + outside (ms)", "policy loop (agent steps/s)",
                     "vs policy loop"], rows)
    return lines


def rss_rows(parts: dict) -> list[str]:
    """Peak RSS of every benchmark process (each ran alone)."""
    rows = []
    if "env" in parts:
        rows.append(["env stepping (all envs and peers, every batch size)",
                     _f(parts["env"].get("peak_rss_mb"), "{:,.0f} MB")])
    for r in parts.get("ppo", {}).get("rows", []):
        rows.append([f"PPO {r['network']}, {r['impl']}, {r['seeds']} seed(s), "
                     f"{r.get('devices', 1)} device(s)", _f(r.get("peak_rss_mb"), "{:,.0f} MB")])
    for e, d in parts.get("art", {}).get("envs", {}).items():
        rows.append([f"ART pipeline, {e} (all its methods)", _f(d.get("peak_rss_mb"),
                                                                "{:,.0f} MB")])
    if "skiing" in parts:
        rows.append(["Skiing (main process; the emulator workers apart)",
                     _f(parts["skiing"].get("peak_rss_mb"), "{:,.0f} MB")])
    return _table(["process", "peak RSS"], rows)


def _lockstep_targets(ls: dict) -> list[list[str]]:
    """The three PPO target rows from the lockstep medians."""
    rows = []
    c5, cnn = ls.get("objects"), ls.get("authors_cnn")

    def where(r):
        return (f"lockstep median of {len(r['rounds'])} rounds, {r['jax']['impl']}, "
                f"{r['seeds']} seed(s); rounds {r['median']['ratio_min']:.2f}-"
                f"{r['median']['ratio_max']:.2f}x")

    five = c5 is not None and c5["seeds"] == 5
    rows.append(["PPO, compact network, 5 seeds: >= 20x the torch peer",
                 f"{c5['median']['ratio_vs_torch']:.2f}x ({where(c5)})" if five else "not measured",
                 _speed(c5["median"]["ratio_vs_torch"] >= 20 if five else None)])
    # The targets are at 5 seeds; a run read at another count (e.g. 2)
    # is shown, not judged.
    off = cnn is not None and cnn["seeds"] != 5
    unjudged = f"not judged (read at {cnn['seeds']} seeds, not 5)" if off else None
    rows.append(["PPO, paper-sized network, 5 seeds: >= 3x the torch peer",
                 f"{cnn['median']['ratio_vs_torch']:.2f}x ({where(cnn)})" if cnn
                 else "not measured",
                 unjudged or _speed(cnn["median"]["ratio_vs_torch"] >= 3 if cnn else None)])
    m = cnn and {**cnn["median"], **_conservative(cnn)}
    share = m and min(m["jax_fraction_of_matmul_peak"], m["jax_fraction_of_highest_peak"])
    rows.append(["PPO, paper-sized network, 5 seeds: >= 80% of the matmul peak",
                 f"{100 * share:.1f}% (nominal FLOPs, the lower of: the median of each round's "
                 f"share of its own peak reading, {100 * m['jax_fraction_of_matmul_peak']:.1f}%, "
                 f"and the median rate over the run's highest reading, "
                 f"{100 * m['jax_fraction_of_highest_peak']:.1f}%; the products executed: "
                 f"{100 * m['jax_fraction_of_matmul_peak_executed']:.1f}% / "
                 f"{100 * m['jax_fraction_of_highest_peak_executed']:.1f}%)" if cnn
                 else "not measured",
                 unjudged or _speed(share >= 0.8 if cnn else None)])
    return rows


def _conservative(r: dict) -> dict:
    """A lockstep run's shares of its highest peak reading (computed here for runs that
    predate them in the JSON; where the FLOPs are missing too, the per-round shares)."""
    m, j = r["median"], r["jax"]
    if "jax_fraction_of_highest_peak" in m or "flops_forward" not in j:
        return {k: m.get(k, m["jax_fraction_of_matmul_peak"]) for k in (
            "jax_fraction_of_highest_peak", "jax_fraction_of_highest_peak_executed")}
    return lockstep_conservative_shares(j, m)


def target_rows(env_t, ppo_t, art_t) -> list[str]:
    rows = []
    if ppo_t is not None and ppo_t.get("lockstep"):
        rows += _lockstep_targets(ppo_t["lockstep"])
    elif ppo_t is not None:
        c5 = ppo_t["compact5"]
        rows.append(["PPO, compact network, 5 seeds: >= 20x the torch peer",
                     f"{c5['ratio_vs_torch']:.2f}x (best 5-seed row: {_layout(c5)})"
                     if c5 else "not measured",
                     _speed(c5["ratio_vs_torch"] >= 20 if c5 else None)])
        cnn, cp = ppo_t["cnn"], ppo_t["cnn_peak"]
        rows.append(["PPO, paper-sized network: >= 3x the torch peer",
                     f"{cnn['ratio_vs_torch']:.2f}x (best JAX row: {cnn['seeds']} seed(s), "
                     f"{_layout(cnn)})" if cnn else "not measured",
                     _speed(cnn["ratio_vs_torch"] >= 3 if cnn else None)])
        executed = cp and cp.get("fraction_of_matmul_peak_executed")
        rows.append(["PPO, paper-sized network: >= 80% of the matmul peak",
                     (f"{100 * cp['fraction_of_matmul_peak']:.1f}%"
                      + (f" (nominal FLOPs; the products executed: {100 * executed:.1f}%)"
                         if executed and abs(executed - cp["fraction_of_matmul_peak"]) > 1e-9
                         else "")) if cp else "not measured",
                     _speed(cp["fraction_of_matmul_peak"] >= 0.8 if cp else None)])
    if env_t is not None:
        measured = "not measured"
        if env_t:
            where = ("pinned to one core, as the peer" if env_t.get("cores") == 1
                     else "1 device (XLA's threads on every core)")
            measured = f"{env_t['ratio']:.1f}x at {env_t['envs']:,} envs, {where}"
            if "wide" in env_t:
                d, ratio = env_t["wide"]
                measured += f" (with the envs over {d} devices, {d} cores: {ratio:.1f}x)"
        rows.append(["Env stepping (USAR): >= 50x the NumPy peer", measured,
                     _speed(env_t["ratio"] >= 50 if env_t else None)])
    if art_t is not None:
        fits = art_t["fits"]
        worst = max(fits) if fits else None
        at_scale = all(f[4] for f in fits)
        rows.append(["Reward-model fitting < 10% of an ART run (projected onto the preset's "
                     "schedule; the 5-update pass's share beside it)",
                     (f"at most {100 * worst[0]:.1f}% ({worst[2]}, {worst[3]}); pass shares "
                      + ", ".join(f"{f[2]} {f[3]} {100 * f[1]:.0f}%" for f in fits)
                      + ("" if at_scale else "; not at the preset's sizes (--quick)"))
                     if fits else "not measured",
                     _holds(worst[0] < 0.10 if fits and at_scale else None)])
        comp = art_t["compiles"]
        worst_c = max(comp) if comp else None
        rows.append(["First-chunk compile < 30 s per method",
                     f"at most {worst_c[0]:.1f} s ({worst_c[1]}, {worst_c[2]}) over "
                     f"{len(comp)} env x method runs" if comp else "not measured",
                     _holds(worst_c[0] < 30 if comp else None)])
        rc = art_t["recompiled"]
        rows.append(["No recompilation after the first chunk (chex.assert_max_traces(n=1) per "
                     "chunk program; no XLA compile for an already compiled plan)",
                     f"{len(rc)} run(s) recompiled over {art_t['rechecked']} re-run chunks"
                     + (": " + ", ".join(f"{e} {m}" for e, m in rc) if rc else ""),
                     _holds(not rc if comp else None)])
    return _table(["target", "measured", "holds"], rows)


def render(s: dict) -> str:
    parts, errors = s.get("parts", {}), s.get("errors", {})
    QUICK["on"] = bool(s.get("quick"))
    m = s.get("machine", {})
    cores = m.get("cores_usable") or m.get("cores") or 1
    start, end = m.get("load_average_start", 0.0), m.get("load_average_end", 0.0)
    # Loaded: others used half the cores when the suite began, or more than the cores
    # beside the suite's own process at its end.
    LOADED["why"] = (f"machine loaded: load average {start:.1f} / {end:.1f} at start / end "
                     f"on {cores} cores" if start > cores / 2 or end > cores + 1 else "")
    body = ["## `make bench`: the latest run (generated)", "",
            "Written by `benchmarks/results_section.py` from `benchmarks/suite.json` (`make "
            "bench`); everything between the markers is overwritten on the next run. Each "
            "comparison ran side by side in this one run.", ""]
    body += machine_lines(s)
    sections, env_t, ppo_t, art_t = [], None, None, None
    if "env" in parts:
        lines, env_t = env_rows(parts["env"])
        sections += [("Environment stepping", lines)]
    if "ppo" in parts:
        lines, ppo_t = ppo_rows(parts["ppo"])
        sections += [("PPO against the torch peer", lines)]
    if "art" in parts:
        lines, art_t = art_rows(parts["art"])
        sections += [("The ART pipeline: time split, compile time, recompilation", lines)]
    if "skiing" in parts:
        sections += [("Skiing: the callback's overhead", skiing_rows(parts["skiing"]))]
    body += ["", "### Speed targets", ""] + target_rows(env_t, ppo_t, art_t)
    for title, lines in sections:
        body += ["", f"### {title}", ""] + lines
    if parts:
        body += ["", "### Peak RSS", ""] + rss_rows(parts)
    if errors:
        body += ["", "### Benchmarks that failed in this run", ""]
        body += [f"- {k}: {v.splitlines()[0][:300]}" for k, v in errors.items()]
    return "\n".join([BEGIN, *body, END]) + "\n"


def update(text: str, section: str) -> str:
    """`text` with its generated section replaced by `section` (inserted before the first
    `## ` heading, or at the end, when there is none)."""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        return head + section.rstrip("\n") + tail
    lines = text.splitlines(keepends=True)
    at = next((i for i, ln in enumerate(lines) if ln.startswith("## ")), len(lines))
    return "".join(lines[:at]) + section + "\n" + "".join(lines[at:])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", type=Path, default=BENCH / "suite.json")
    ap.add_argument("--results", type=Path, default=BENCH / "RESULTS.md")
    args = ap.parse_args(argv)
    section = render(json.loads(args.suite.read_text()))
    text = args.results.read_text() if args.results.exists() else "# Benchmark results\n"
    args.results.write_text(update(text, section))
    print(f"wrote the generated section of {args.results}")


if __name__ == "__main__":
    main()
