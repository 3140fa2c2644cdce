"""`make bench`: every benchmark in one run, side by side, written to one JSON file.

Each benchmark runs as its own process (its peak RSS is its own; host devices for the
seeds-over-devices rows must be set before JAX starts):

- env stepping: `env_throughput.py` (JAX envs, the NumPy USAR peer, Jumanji's PacMan);
- PPO: `ppo_throughput.py --one ...` per row (the torch peer, JAX with 1 and 5 seeds, the
  5 seeds over 1, 2 and 5 host devices and over 2 processes pinned to a core each; the
  authors' CNN), and the float32 matmul peak;
- the ART pipeline: `art_pipeline.py` per env (compile time per method, recompilation,
  the split of an ART run into fitting, student and teacher adaptation);
- Skiing's callback overhead: `skiing_throughput.py`, its Markdown table parsed.

Every timing inside them is a median of `--repeats` (3) timed runs after a compiling one.
`--quick` is a smoke run (tiny sizes, 1 repeat, a subset; its numbers mean nothing). Then
`python benchmarks/results_section.py` writes the generated section of `benchmarks/RESULTS.md`.

    python benchmarks/suite.py                      # the whole suite -> benchmarks/suite.json
    python benchmarks/suite.py --quick --out /tmp/suite.json
    python benchmarks/suite.py --only ppo,skiing    # a subset (the others are left out)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine_info import cpu_model  # noqa: E402
from benchmarks.ppo_throughput import add_flop_rates  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
PARTS = ("env", "ppo", "art", "skiing")
HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"  # artjax.run.parallel.FLAG


def machine(note: str = "") -> dict:
    """CPU model, cores, memory, load and the versions that matter."""
    cpu = cpu_model()
    ram_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                ram_gb = int(line.split()[1]) / 1024**2
    except OSError:
        pass
    versions = {}
    for pkg in ("jax", "jaxlib", "flax", "optax", "numpy", "torch", "jumanji", "ale-py"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {
        "cpu": cpu, "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "ram_gb": ram_gb, "python": platform.python_version(), "platform": platform.platform(),
        "versions": versions, "load_average_start": os.getloadavg()[0],
        "date": datetime.datetime.now().isoformat(timespec="seconds"), "note": note,
    }


def run(cmd: list[str], log: Path, env: dict | None = None, timeout: float | None = None):
    """Run `cmd` with output to `log`: `(returncode, wall_s, peak_rss_mb, output)`. The
    child's peak RSS comes from `os.wait4` (its own and its waited-for children's max)."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
                                env={**os.environ, **(env or {})})
        deadline = None if timeout is None else t0 + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if deadline is not None and time.perf_counter() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return (proc.returncode, time.perf_counter() - t0, usage.ru_maxrss / 1024,
            log.read_text(errors="replace"))


class Suite:
    def __init__(self, args):
        self.args = args
        self.py = sys.executable
        self.tmp = Path(tempfile.mkdtemp(prefix="artjax-bench-"))
        self.logs = Path(args.logs) if args.logs else self.tmp
        self.logs.mkdir(parents=True, exist_ok=True)
        self.errors: dict[str, str] = {}
        self.env = {"PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}

    def say(self, msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    def script(self, name: str, *extra, env=None, log=None):
        log = self.logs / (log or f"{Path(name).stem}.log")
        rc, wall, rss, out = run([self.py, str(BENCH / name), *map(str, extra)], log,
                                 env={**self.env, **(env or {})})
        if rc != 0:
            tail = "\n".join(out.strip().splitlines()[-15:])
            raise RuntimeError(f"{name} {' '.join(map(str, extra))} exited {rc}; log "
                               f"{log}:\n{tail}")
        return wall, rss, out

    # --- env stepping ---------------------------------------------------------------------
    def env_stepping(self) -> dict:
        """Two runs: pinned to one core (`--pin-core`: the one-core rows the target is
        judged on, as the peers have one core) and on every core, with the env axis also
        sharded over 2 host devices."""
        a = self.args
        if a.quick:
            common = ["--envs", "usar,navigation,pacman", "--sizes", "64", "--steps", "10",
                      "--peer-steps", "2"]
            runs = [("pinned", ["--pin-core"])]
        else:
            common = ["--envs", "usar,usar10,navigation,pacman", "--sizes", "64,256,1024,4096",
                      "--steps", "200", "--peer-steps", "20"]
            runs = [("pinned", ["--pin-core"]), ("all cores", ["--devices", "2"])]
        rows, commands, wall, rss, data = [], [], 0.0, 0.0, {}
        for name, extra in runs:
            slug = f"env_{name.replace(' ', '_')}"
            out = self.tmp / f"{slug}.json"
            w, r, _ = self.script("env_throughput.py", *common, *extra, "--repeats", a.repeats,
                                  "--json", out, log=f"{slug}.log")
            data = json.loads(out.read_text())
            rows += data["rows"]
            wall, rss = wall + w, max(rss, r)
            commands.append(f"python benchmarks/env_throughput.py {' '.join(common)} "
                            f"{' '.join(extra)} --repeats {a.repeats}")
        return {"command": "; ".join(commands), "wall_s": wall, "peak_rss_mb": rss,
                "machine": data.get("machine"), "rows": rows}

    # --- PPO ------------------------------------------------------------------------------
    def ppo_plan(self):
        """(network, impl, seeds, devices) rows, as ppo_throughput.py's own plan."""
        if self.args.quick:
            return [("objects", "torch", 1, 1), ("objects", "jax", 1, 1)]
        # `pinned`: the seeds over 2 processes, each pinned to a core (devices: 1 each),
        # where there are 2 cores to pin them to.
        two_cores = len(os.sched_getaffinity(0)) >= 2
        plan = [("objects", "torch", 1, 1), ("objects", "jax", 1, 1), ("objects", "jax", 5, 1),
                ("objects", "jax", 5, 2), ("objects", "jax", 5, 5)]
        plan += [("objects", "pinned", 5, 1)] if two_cores else []
        plan += [("authors_cnn", "torch", 1, 1), ("authors_cnn", "jax", 1, 1),
                 ("authors_cnn", "jax", 2, 2), ("authors_cnn", "jax", 5, 5)]
        plan += [("authors_cnn", "pinned", 2, 1)] if two_cores else []
        return plan

    def ppo(self) -> dict:
        a = self.args
        updates = 1 if a.quick else a.repeats

        def one(*extra, devices=1, log):
            env = {}
            if devices > 1:  # host devices exist only if XLA hears of them before it starts
                env["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                    f" {HOST_DEVICES_FLAG}={devices}").strip()
            _, rss, out = self.script("ppo_throughput.py", "--one", *extra, "--devices",
                                      devices, env=env, log=log)
            return json.loads(out.strip().splitlines()[-1])

        # The peak is read before and after the rows and the higher kept: a reading taken
        # in a slow spell of this shared machine (131 against 170-180 GFLOP/s in one run)
        # would overstate every row's share of it.
        peak_before = one("matmul", log="ppo_matmul.log")["flops_per_s"]
        self.say(f"  float32 matmul peak {peak_before / 1e9:.0f} GFLOP/s")
        rows, base = [], {}
        for network, impl, seeds, devices in self.ppo_plan():
            row = one(impl, "--network", network, "--seeds", seeds, "--updates", updates,
                      devices=devices, log=f"ppo_{network}_{impl}_{seeds}s_{devices}d.log")
            row["network"] = network
            if impl == "torch":
                base[network] = row["steps_per_s"]
            row["ratio_vs_torch"] = (row["steps_per_s"] / base[network]
                                     if network in base else None)
            rows.append(row)
            self.say(f"  {network} {row['impl']} seeds {seeds} devices {devices}: "
                     f"{row['steps_per_s']:,.0f} steps/s ({row['ratio_vs_torch'] or 0:.2f}x torch)")
        peak_after = one("matmul", log="ppo_matmul_after.log")["flops_per_s"]
        peak = max(peak_before, peak_after)
        self.say(f"  float32 matmul peak after the rows {peak_after / 1e9:.0f} GFLOP/s; "
                 f"{peak / 1e9:.0f} used")
        for row in rows:
            add_flop_rates(row, peak)
        return {"command": "python benchmarks/ppo_throughput.py --one IMPL --network NET "
                           f"--seeds S --devices D --updates {updates} (one process per row)",
                "timed_updates": updates, "matmul_peak": peak,
                "matmul_peak_readings": [peak_before, peak_after], "rows": rows,
                **self.ppo_lockstep()}

    def ppo_lockstep(self) -> dict:
        """torch, JAX (each regime's best layout) and the matmul peak timed in turn, update
        by update (`ppo_throughput.py --lockstep`): the ratios the targets are read from,
        since this machine's speed moves between the separate rows' processes."""
        a = self.args
        regimes = "objects" if a.quick else "objects,authors_cnn"
        extra = ["--lockstep", "--regimes", regimes, "--rounds", 2 if a.quick else 7]
        extra += ["--lockstep-seeds", 1] if a.quick else []
        path = self.tmp / "ppo_lockstep.json"
        self.script("ppo_throughput.py", *extra, "--json", path, log="ppo_lockstep.log")
        results = json.loads(path.read_text())["lockstep"]
        for r in results:
            m = r["median"]
            self.say(f"  lockstep {r['network']}: {m['ratio_vs_torch']:.2f}x torch (rounds "
                     f"{m['ratio_min']:.2f}-{m['ratio_max']:.2f}x), JAX at "
                     f"{100 * m['jax_fraction_of_matmul_peak']:.1f}% of its round's peak")
        return {"lockstep_command": "python benchmarks/ppo_throughput.py "
                                    + " ".join(map(str, extra)),
                "lockstep": results}

    # --- the ART pipeline -----------------------------------------------------------------
    def art(self) -> dict:
        a = self.args
        envs_ = ["navigation"] if a.quick else ["navigation", "usar", "pacman"]
        out = {}
        for name in envs_:
            path = self.tmp / f"art_{name}.json"
            extra = ["--env", name, "--repeats", a.repeats, "--json", path]
            if a.quick:
                extra += ["--quick", "--methods", "no_advice,art", "--teachers", "untrained"]
            try:
                wall, rss, _ = self.script("art_pipeline.py", *extra, log=f"art_{name}.log")
            except RuntimeError as e:  # the other envs still run
                self.errors[f"art/{name}"] = str(e)
                self.say(f"  {name} failed: {e}")
                continue
            data = json.loads(path.read_text())
            data["wall_s"], data["child_peak_rss_mb"] = wall, rss
            out[name] = data
            self.say(f"  {name}: {wall:.0f} s, peak RSS {data['peak_rss_mb']:.0f} MB")
        return {"command": "python benchmarks/art_pipeline.py --env ENV "
                           f"--repeats {a.repeats}" + (" --quick ..." if a.quick else ""),
                "envs": out}

    # --- Skiing -----------------------------------------------------------------------------
    def skiing(self) -> dict:
        a = self.args
        if a.quick:
            extra = ["--seeds", "1", "--envs", "2", "--steps", "20", "--workers", "1"]
        else:
            extra = ["--seeds", "2", "--envs", "8", "--steps", "500", "--workers", "1", "2"]
        wall, rss, out = self.script("skiing_throughput.py", *extra, "--repeats", a.repeats)
        rows = parse_skiing(out)
        if not rows:
            raise RuntimeError("skiing_throughput.py printed no table this suite can read")
        header = next((ln.strip() for ln in out.splitlines() if ln.startswith("ALE Skiing")), "")
        return {"command": f"python benchmarks/skiing_throughput.py {' '.join(extra)} "
                           f"--repeats {a.repeats}",
                "wall_s": wall, "peak_rss_mb": rss, "header": header, "rows": rows}

    def run_all(self) -> dict:
        parts = self.args.only.split(",") if self.args.only else list(PARTS)
        result = {"suite": "benchmarks/suite.py", "quick": self.args.quick,
                  "repeats": self.args.repeats, "machine": machine(self.args.note),
                  "parts": {}, "errors": self.errors}
        fns = {"env": self.env_stepping, "ppo": self.ppo, "art": self.art,
               "skiing": self.skiing}
        for part in parts:
            self.say(f"[{part}]")
            t0 = time.perf_counter()
            try:
                result["parts"][part] = fns[part]()
            except Exception as e:  # one failing benchmark must not lose the others
                result["errors"][part] = f"{type(e).__name__}: {e}"
                self.say(f"  failed: {e}")
            self.say(f"  [{part}: {time.perf_counter() - t0:.0f} s]")
        result["machine"]["load_average_end"] = os.getloadavg()[0]
        return result


SKIING_ROW = re.compile(r"^\|\s*(\d+)\s*\|(.*)\|\s*$")


def parse_skiing(text: str) -> list[dict]:
    """The rows of skiing_throughput.py's Markdown table, by its header's column names."""
    lines = text.splitlines()
    head = next((i for i, ln in enumerate(lines) if ln.startswith("| workers")), None)
    if head is None:
        return []
    names = [c.strip() for c in lines[head].strip().strip("|").split("|")]
    rows = []
    for ln in lines[head + 2:]:
        if not SKIING_ROW.match(ln.strip()):
            break
        cells = dict(zip(names, (c.strip() for c in ln.strip().strip("|").split("|")),
                         strict=False))

        def num(prefix, percent=False, cells=cells):
            cell = next((v for k, v in cells.items() if k.startswith(prefix)), None)
            return None if cell is None else _number(cell, percent)

        rows.append({"cells": cells, "workers": int(cells["workers"]),
                     "rollout": cells.get("rollout", "plain"),
                     # (tables before the column existed were all pure_callback's)
                     "callback": cells.get("callback", "pure"),
                     "rollout_sps": num("jitted rollout"), "loop_sps": num("Python loop"),
                     "overhead": num("callback overhead", percent=True),
                     "policy_loop_sps": num("policy loop"),
                     "vs_policy_loop": num("vs policy loop", percent=True)})
    return rows


def _number(cell: str, percent: bool = False):
    m = re.search(r"[-+]?[\d,]*\.?\d+", cell)
    if not m:
        return None
    value = float(m.group().replace(",", ""))
    return value / 100 if percent else value


def merged(base: dict, rerun: dict, note: str) -> dict:
    """`base` (a whole suite run) with `rerun`'s parts in place of its own, their errors
    replacing theirs, and a sentence added to the machine note: which parts were rerun,
    when, the load average then, and `note`. The machine and date stay `base`'s."""
    out = {**base, "parts": {**base["parts"], **rerun["parts"]}}
    names = list(dict.fromkeys([*rerun["parts"], *(k.split("/")[0] for k in rerun["errors"])]))
    out["errors"] = {k: v for k, v in base.get("errors", {}).items()
                     if k.split("/")[0] not in names}
    out["errors"].update(rerun["errors"])
    m = rerun["machine"]
    said = (f"The {' and '.join(names)} part{'s' if len(names) > 1 else ''} "
            f"{'are reruns' if len(names) > 1 else 'is a rerun'} on the same machine, merged "
            f"in: {m['date']} (load average {m['load_average_start']:.1f} / "
            f"{m['load_average_end']:.1f} at its start / end)"
            + (f"; failed: {', '.join(rerun['errors'])}" if rerun["errors"] else "")
            + (f"; {note}" if note else "") + ".")
    before = base["machine"].get("note", "").rstrip()
    before += "." if before and not before.endswith(".") else ""
    out["machine"] = {**base["machine"], "note": " ".join(x for x in (before, said) if x)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: tiny sizes, 1 repeat")
    ap.add_argument("--repeats", type=int, help="timed repeats per measurement (default 3; "
                                                "--quick: 1)")
    ap.add_argument("--only", help=f"comma-separated parts of {','.join(PARTS)}")
    ap.add_argument("--out", type=Path, default=BENCH / "suite.json")
    ap.add_argument("--logs", help="folder for each benchmark's output (default: a temp dir)")
    ap.add_argument("--note", default="", help="a line about the machine's state")
    ap.add_argument("--merge", action="store_true",
                    help="with --only: put the rerun parts into the existing --out file, "
                         "keeping its other parts, and add to its note which parts were "
                         "rerun, when, and --note")
    args = ap.parse_args(argv)
    if args.repeats is None:
        args.repeats = 1 if args.quick else 3
    if not args.quick and args.repeats < 3:
        ap.error("--repeats: at least 3 outside --quick (medians of 3 or more)")
    if args.only and set(args.only.split(",")) - set(PARTS):
        ap.error(f"--only: parts are {', '.join(PARTS)}")
    base = None
    if args.merge:  # read and checked before anything runs: a bad file loses no run's time
        if not args.only:
            ap.error("--merge: name the parts to rerun with --only")
        try:
            base = json.loads(args.out.read_text())
            if not (isinstance(base, dict) and isinstance(base.get("parts"), dict)
                    and isinstance(base.get("machine"), dict)):
                raise ValueError("no 'parts' and 'machine'")
        except (OSError, ValueError) as e:
            ap.error(f"--merge: {args.out} is not a suite file to merge into ({e}); "
                     "run the whole suite first, or leave out --merge")
        if bool(base.get("quick")) != args.quick:
            kind = "a --quick" if base.get("quick") else "a full"
            ap.error(f"--merge: {args.out} is {kind} run; rerun its parts the same way "
                     "(with or without --quick as it was)")
    t0 = time.perf_counter()
    result = Suite(args).run_all()
    result["wall_s"] = wall = time.perf_counter() - t0
    if base is not None:  # the merged file keeps the whole run's wall time
        result = merged(base, result, args.note)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out} ({wall:.0f} s"
          + (f"; failed: {', '.join(result['errors'])}" if result["errors"] else "") + ")",
          file=sys.stderr)
    return result


if __name__ == "__main__":
    main()
