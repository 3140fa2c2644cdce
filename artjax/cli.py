"""The `artjax` command line (also `python -m artjax`).

    artjax train --env navigation --task target --seeds 5 --total-steps 300000 --out runs/nav
    artjax train --resume runs/nav                # continue a stopped run
    artjax evaluate runs/nav --episodes 1000      # eval.json: statistics per seed, aggregated
    artjax evaluate runs/ski --task target        # on another task: eval_target.json
    artjax reproduce --scale cpu --out results/   # every figure and table of the paper
    artjax envs                                   # the environments and their tasks
    artjax plot results/usar --methods art,iaa --figure fig5   # redraw from metric files
    artjax teacher --env usar --task source       # train (or finish) a teacher in the store
    artjax compare --env usar --methods art,non_adaptive,ideal,no_advice --seeds 5 --out runs/usar

`train` takes every field of `artjax.config.RunConfig` as a flag, generated from the
dataclasses (`--seeds 5`, `--ppo.lr 3e-4`, `--ppo.network.hidden "[128, 128]"`); the
precedence is env preset < `--config FILE` (only the fields it holds) < flags.
`--resume DIR` trains DIR's own config.json wherever DIR now is; flags that would change the
run are refused, except `RESUME_FLAGS` (when checkpoints are written), which apply to
that session.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import jax

import envs
from artjax import config as C
from artjax import config_help, presets
from artjax.paper import compare, redraw, reproduce
from artjax.paper.scales import SCALES
from artjax.run import evaluate, launch, loggers, parallel, teachers
from artjax.run.errors import RunError


def _enable_compile_cache() -> None:
    """JAX's persistent compilation cache: a 12 s compile became 0.5 s on the next start."""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(
        Path.home() / ".cache" / "artjax" / "jax"
    )
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def cmd_reproduce(args) -> int:
    parts = reproduce.parts_of(args.only)
    try:
        sinks = loggers.parse(getattr(args, "log", ""))
    except C.ConfigError as e:
        raise SystemExit(f"artjax reproduce: {e}") from None
    _enable_compile_cache()
    try:
        with loggers.logging_to(sinks):
            reproduce.run(args.scale, SCALES[args.scale], Path(args.out), parts,
                          log=lambda s: print(s, flush=True))
    except KeyboardInterrupt as e:
        return _stopped(e)
    return 0


def _config_flags(ap: argparse.ArgumentParser, cls, prefix: str = "",
                  default=None) -> list[str]:
    """Add one `--a.b` flag per (nested) dataclass field, its help the field's meaning
    (`config_help.meaning`) and its default `default`'s value (an env's preset, else the
    dataclass default); returns the dotted names."""
    names = []
    default = cls() if default is None else default
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        dotted = prefix + f.name
        if dataclasses.is_dataclass(value):
            names += _config_flags(ap, type(value), dotted + ".", value)
            continue
        opts = ["--" + dotted]
        if "_" in dotted:
            opts.append("--" + dotted.replace("_", "-"))
        shown = json.dumps(value) if isinstance(value, tuple | list) else repr(value)
        ap.add_argument(*opts, dest="cfg:" + dotted, default=None,
                        metavar=type(value).__name__.upper(),
                        help=f"{config_help.meaning(cls, f.name)} (default {shown})")
        names.append(dotted)
    return names


def _given_flags(args) -> dict:
    return {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:") and v is not None}


def _train_config(args) -> C.RunConfig:
    """The env preset < the fields `--config FILE` holds < flags, validated."""
    flags = _given_flags(args)
    from_file = C.flatten(C.read_json(args.config)) if args.config else {}
    env = flags.get("env") or from_file.get("env") or "navigation"
    if not isinstance(env, str):
        raise C.ConfigError(f"env: expected a name, got {env!r}")
    cfg = presets.preset(env) if env in presets.PRESET_ENVS else C.RunConfig(env=env)
    # a named recipe sits between the preset and the file and flags, which may refine it
    recipe = flags.get("reward_model.recipe") or from_file.get("reward_model.recipe", "")
    if not isinstance(recipe, str):
        raise C.ConfigError(f"reward_model.recipe: expected a name, got {recipe!r}")
    cfg = presets.with_recipe(replace(cfg, env=env), recipe)
    if from_file:
        cfg = C.override(cfg, from_file)
    cfg = C.override(cfg, flags)
    if cfg.sweep_tasks and "task" not in flags and cfg.task not in cfg.sweep_tasks:
        cfg = replace(cfg, task=cfg.sweep_tasks[0])  # --sweep-tasks alone names the tasks
    return C.validate(cfg)


# The fields a resume may change: when checkpoints are written, not what is trained.
# They apply to the resumed session; the run's config.json keeps its own values.
RESUME_FLAGS = ("checkpoint_every", "checkpoint_min_interval_s")


def _resume_config(args) -> C.RunConfig:
    """The config of the run in `--resume DIR`, with `out` = DIR wherever it now is; a
    ConfigError naming every flag that would change the run (`RESUME_FLAGS` apply)."""
    run_dir = Path(args.resume)
    if args.config:
        raise C.ConfigError(f"--config: a resumed run keeps its own {run_dir}/config.json; "
                            "drop --config (or start a new run with it)")
    if not (run_dir / C.RUN_CONFIG).exists():
        raise C.ConfigError(f"--resume {run_dir}: no config.json there (the directory "
                            f"{'exists' if run_dir.is_dir() else 'does not exist'}); give "
                            "the run directory itself")
    cfg = C.validate(C.load(run_dir / C.RUN_CONFIG))
    flags = _given_flags(args)
    if not flags:
        return cfg
    changed = C.to_dict(C.override(cfg, {k: v for k, v in flags.items() if k != "out"}))
    old = C.flatten(C.to_dict(cfg))
    new = C.flatten(changed)
    differ = [k for k in flags if k != "out" and old.get(k) != new.get(k)]
    if "out" in flags and Path(flags["out"]).absolute() != run_dir.absolute():
        differ.append("out")
    refused = [k for k in differ if k not in RESUME_FLAGS]
    if refused:
        shown = ", ".join(f"--{k.replace('_', '-')} ({old.get(k, run_dir)} -> {flags[k]})"
                          for k in refused)
        raise C.ConfigError(
            f"--resume {run_dir}: a resumed run keeps its config; these flags would change it: "
            f"{shown}. Drop them, or start a new run (--out elsewhere); only "
            f"{', '.join('--' + k.replace('_', '-') for k in RESUME_FLAGS)} may change on a "
            "resume")
    return C.validate(C.override(cfg, {k: flags[k] for k in differ}))


def _rounding_note(cfg: C.RunConfig) -> str:
    """How `total_steps` rounds to whole updates and chunks, if it does ("" if not)."""
    if cfg.run_steps == cfg.total_steps:
        return ""
    return (f"note: total_steps {cfg.total_steps:,} trains {cfg.run_steps:,} steps per seed: "
            f"whole chunks of {cfg.chunk_updates} update(s) of {cfg.ppo.batch_size} steps "
            f"(ppo.num_envs x ppo.rollout_length = {cfg.ppo.num_envs} x "
            f"{cfg.ppo.rollout_length}); give a multiple of "
            f"{cfg.chunk_updates * cfg.ppo.batch_size:,} to train exactly that")


def _stopped(e: KeyboardInterrupt) -> int:
    """The exit status of a run stopped by a signal: 128 + its number (Ctrl-C 130)."""
    return getattr(e, "exit_code", 130)


def cmd_train(args) -> int:
    try:
        cfg = _resume_config(args) if args.resume else _train_config(args)
        sinks = loggers.parse(getattr(args, "log", ""))
    except C.ConfigError as e:
        raise SystemExit(f"artjax train: bad config: {e}") from None
    _enable_compile_cache()
    print(f"artjax train: {cfg.env}/{','.join(cfg.tasks)}, method {cfg.method}, "
          f"{cfg.seeds} seed(s), {cfg.total_steps:,} steps -> {cfg.out}", flush=True)
    if _rounding_note(cfg):
        print(_rounding_note(cfg), flush=True)
    try:
        with loggers.logging_to(sinks):
            launch.train(cfg, resume=bool(args.resume))
    except RunError as e:
        raise SystemExit(f"artjax train: {e}") from None
    except KeyboardInterrupt as e:
        return _stopped(e)
    if jax.process_index() == 0:
        print(f"done: {cfg.out}/metrics.jsonl, checkpoints in {cfg.out}/checkpoints",
              flush=True)
    return 0


def cmd_teacher(args) -> int:
    root = Path(args.root) if args.root else None
    try:
        cfg = teachers.teacher_config(args.env, args.task, args.total_steps or 0, root,
                                      seeds=args.seeds)
    except C.ConfigError as e:
        raise SystemExit(f"artjax teacher: bad config: {e}") from None
    _enable_compile_cache()
    try:
        path = teachers.ensure_teacher(args.env, args.task, args.total_steps or 0, root,
                                       seeds=args.seeds)
    except RunError as e:
        raise SystemExit(f"artjax teacher: {e}") from None
    print(f"teacher {args.env}/{args.task}: {path} ({cfg.total_steps:,} steps)")
    return 0


def cmd_compare(args) -> int:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in compare.known_methods()]
    if not methods or unknown:
        raise SystemExit(f"artjax compare: --methods: unknown method(s) {', '.join(unknown)}; "
                         f"known: {', '.join(compare.known_methods())}")
    try:
        base = _train_config(args)
        for m in methods:  # every method's config is checked before anything trains
            compare.method_config(base, m, Path(base.out))
        sinks = loggers.parse(getattr(args, "log", ""))
    except C.ConfigError as e:
        raise SystemExit(f"artjax compare: bad config: {e}") from None
    _enable_compile_cache()
    out = Path(base.out)
    if _rounding_note(base):
        print(_rounding_note(base), flush=True)
    try:
        with loggers.logging_to(sinks):
            compare.run_methods(base, methods, out, log=lambda s: print(s, flush=True))
            compare.report(base, methods, out, episodes=args.episodes)
    except RunError as e:
        raise SystemExit(f"artjax compare: {e}") from None
    except KeyboardInterrupt as e:
        return _stopped(e)
    return 0


def cmd_evaluate(args) -> int:
    if args.episodes <= 0:
        raise SystemExit("artjax evaluate: --episodes must be positive")
    try:
        result = evaluate.evaluate_run(args.run_dir, args.episodes, seed=args.seed,
                                       task=args.task or None)
    except RunError as e:
        raise SystemExit(f"artjax evaluate: {e}") from None
    tables = result.get("per_task") or {result["task"]: result}
    for task, table in tables.items():
        agg = table["aggregate"]
        print(f"{task}: " + ", ".join(f"{k} {v:.3f}" for k, v in agg.items()
                                      if not k.endswith("_se")))
    print(f"wrote {result['file']}")
    return 0


def cmd_plot(args) -> int:
    """Redraw a figure from metric files alone (no training, no teacher evaluation)."""
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        written = redraw.redraw(Path(args.dir), methods, args.figure, args.table)
    except ValueError as e:
        raise SystemExit(f"artjax plot: {e}") from None
    for path in written:
        print(f"wrote {path}")
    return 0


def cmd_envs(args) -> int:
    for name in envs.names():
        try:
            env = envs.make(name)
        except ImportError as e:  # Skiing without ale-py: say how to get it
            print(f"{name:>11}: not available ({e})")
            continue
        print(f"{name:>11}: obs {env.observation_shape}, {env.num_actions} actions, "
              f"events {', '.join(env.event_names)}; tasks {', '.join(env.task_names())} "
              f"(default {env.default_task})")
    return 0



def _add_log(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--log", default="", metavar="KINDS",
                    help="also log every metric row as it is written, comma-separated: "
                    "tensorboard (RUN_DIR/tensorboard/; the `log` extra), wandb (offline, "
                    "RUN_DIR/wandb/; the `wandb` extra)")


def build_parser(defaults: C.RunConfig | None = None) -> argparse.ArgumentParser:
    """The parser; `defaults` (an env's preset) gives the config flags' shown defaults."""
    ap = argparse.ArgumentParser(prog="artjax", description="Adaptive Reward Teaching in JAX")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("reproduce", help="regenerate the paper's figures and tables")
    rp.add_argument("--scale", choices=tuple(SCALES), default="cpu")
    rp.add_argument("--out", default="results")
    rp.add_argument("--only", default="",
                    help=f"comma-separated parts of {', '.join(reproduce.PARTS)}")
    _add_log(rp)
    rp.set_defaults(func=cmd_reproduce)
    tp = sub.add_parser("train", help="train PPO students (and teachers) over seeds",
                        description="The defaults shown are the preset of --env ENV "
                        "(default navigation): `artjax train --env usar --help`.")
    tp.add_argument("--config", help="a JSON file of fields to set (only those it holds) over "
                    "the env's preset; flags override it")
    tp.add_argument("--resume", metavar="RUN_DIR",
                    help="continue the stopped run in RUN_DIR (wherever it now is); flags "
                    "that would change the run are refused")
    _add_log(tp)
    _config_flags(tp, C.RunConfig, default=defaults)
    mp = tp.add_argument_group(
        "several processes (hosts)", "each trains its share of the seeds on its own devices "
        "and writes its own files; process 0 merges metrics.jsonl at the end. Default: the "
        "environment variables " + ", ".join(ENV_DISTRIBUTED))
    mp.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    mp.add_argument("--num-processes", type=int, metavar="N")
    mp.add_argument("--process-id", type=int, metavar="I")
    tp.set_defaults(func=cmd_train)
    cp = sub.add_parser("compare", help="run several methods and write figures and results.md")
    cp.add_argument("--methods", default="art,non_adaptive,ideal,no_advice")
    cp.add_argument("--episodes", type=int, default=500,
                    help="episodes to evaluate the teachers on the student's task")
    cp.add_argument("--config", help="a JSON file of fields to set (only those it holds) over "
                    "the env's preset; flags override it")
    _add_log(cp)
    _config_flags(cp, C.RunConfig, default=defaults)
    cp.set_defaults(func=cmd_compare)
    pp = sub.add_parser("plot", help="redraw a figure from a run's or a compare's metric files")
    pp.add_argument("dir", help="a run directory, or a compare directory of method runs")
    pp.add_argument("--methods", default="", help="comma-separated (default: every run there)")
    pp.add_argument("--figure", default="fig3", help="file name of the figure, without .png")
    pp.add_argument("--table", default="",
                    help="the table whose reference line to draw (default FIGURE.json, "
                    "else results.json)")
    pp.set_defaults(func=cmd_plot)
    hp = sub.add_parser("teacher", help="train (or finish) a teacher in the teacher store")
    hp.add_argument("--env", required=True)
    hp.add_argument("--task", default="source")
    hp.add_argument("--total-steps", type=int, default=0, help="0: the env preset's budget")
    hp.add_argument("--seeds", type=int, default=1,
                    help="seeds trained together; the best on the task teaches (an ideal "
                    "teacher of the store has 3, `--ideal-teacher-seeds`)")
    hp.add_argument("--root", help="the store's folder (default $ARTJAX_TEACHERS or teachers/)")
    hp.set_defaults(func=cmd_teacher)
    vp = sub.add_parser("evaluate", help="evaluate a run's final policies")
    vp.add_argument("run_dir")
    vp.add_argument("--episodes", type=int, default=1000)
    vp.add_argument("--seed", type=int, default=12345)
    vp.add_argument("--task", default="",
                    help="evaluate on this task (default: the run's own); writes eval_TASK.json")
    vp.set_defaults(func=cmd_evaluate)
    ep = sub.add_parser("envs", help="list environments and tasks")
    ep.set_defaults(func=cmd_envs)
    return ap


ENV_DISTRIBUTED = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _join_processes(argv: list[str]) -> None:
    """`train --coordinator/--num-processes/--process-id` (or the JAX_* variables): join
    the other processes before JAX does anything else."""
    def num(name):
        v = _flag(argv, name)
        try:
            return None if v is None else int(v)
        except ValueError:
            raise SystemExit(f"artjax train: {name} must be an integer, got {v!r}") from None

    try:
        parallel.init_distributed(_flag(argv, "--coordinator"), num("--num-processes"),
                                  num("--process-id"))
    except ValueError as e:
        raise SystemExit(f"artjax train: {e}") from None


def _flag(argv: list[str], name: str) -> str | None:
    """The value of `name VALUE` or `name=VALUE` in argv, if there."""
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def _devices_asked(argv: list[str]) -> int:
    """`--devices N` (or a resumed run's `devices`), read before JAX starts: on the CPU the
    host devices must be requested before its backend exists."""
    for i, a in enumerate(argv):
        try:
            if a == "--devices" and i + 1 < len(argv):
                return int(argv[i + 1])
            if a.startswith("--devices="):
                return int(a.split("=", 1)[1])
            if a == "--resume" and i + 1 < len(argv):
                return int(json.loads((Path(argv[i + 1]) / "config.json").read_text())
                           .get("devices", 1))
        except (ValueError, OSError):
            return 1  # the parser or the run reports the bad value
    return 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    devices = _devices_asked(argv)
    if argv and argv[0] == "reproduce":  # the scale's devices
        scale = _flag(argv, "--scale") or "cpu"
        devices = SCALES[scale].devices if scale in SCALES else 1
    if devices > 1:
        parallel.configure_host_devices(devices)
    if argv and argv[0] == "train":
        _join_processes(argv)
    args = build_parser(_help_defaults(argv)).parse_args(argv)
    return args.func(args)


def _help_defaults(argv: list[str]) -> C.RunConfig | None:
    """With `--help`, the preset of `--env X` (default navigation, as `train` without
    --env), so the help shows the defaults that env runs with."""
    env = _flag(argv, "--env") or "navigation"
    if ("-h" in argv or "--help" in argv) and env in presets.PRESET_ENVS:
        return presets.preset(env)
    return None


if __name__ == "__main__":
    sys.exit(main())
