"""Run configuration: frozen dataclasses, validation, JSON round trip (presets: `presets`).

Everything is validated on the host before anything compiles, with errors that name the
field and the fix. Schedules are piecewise-linear in environment steps, as RLlib's
`lr_schedule` (`((0, 2e-3), (3_000_000, 1e-4))`); an empty schedule means constant.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import envs
from artjax import authors_files

METHODS = ("no_advice", "random", "non_adaptive", "ideal", "art", "art_joint", "finetune",
           "kickstarting", "distill_reward", "iaa")
# Methods that use a teacher (the source-task teacher; `ideal`: one trained on the task).
TEACHER_METHODS = ("non_adaptive", "ideal", "art", "art_joint", "finetune", "kickstarting",
                   "distill_reward", "iaa")
# Methods that advise actions (decaying advice under `advice`), and those that fit the
# reward models and adapt the teacher (under `reward_model` and `adapt`).
ADVISING_METHODS = ("non_adaptive", "ideal", "art", "art_joint", "iaa")
ADAPTING_METHODS = ("art", "art_joint")
NETWORKS = ("mlp", "cnn", "authors_cnn", "objects")
MEMBER_LOOPS = ("auto", "vmap", "map")
CONV_ALGORITHMS = ("auto", "im2col", "winograd")
# The advice schedule's options (`AdviceConfig`; `artjax.advising` implements them).
DECAYS = ("adr", "ads")
COINS = ("env", "batch")
LOG_PROBS = ("student", "sampled", "mixture", "teacher")
# The reward models' options (`RewardModelConfig`; `artjax.reward_model` implements them).
ROUNDINGS = ("none", "round")
ERROR_TARGETS = ("r_minus_m", "m_minus_r")
TEACHER_SAMPLES = ("all", "rewarded")
RECIPES = ("", "authors")


class ConfigError(ValueError):
    """A bad configuration value; the message names the field and the fix."""


@dataclass(frozen=True)
class NetworkConfig:
    """Actor and critic towers (separate, as the authors' `critic_share_layers: False`).

    `mlp`: dense layers of `hidden` on the flattened float observation.
    `cnn`: `conv_channels` 2x2 convolutions (stride 1), then dense `hidden`.
    `authors_cnn`: the authors' 32-64-128 2x2 CNN with a 2x2 max-pool after the first.
    `objects`: dense `hidden` on a compact fixed encoding of grid observations: for each
    code of `object_codes`, the columns and rows that hold it, and the agent's direction.
    `one_hot`: one-hot every channel of grid observations instead of raw integer codes.
    `conv_algorithm`: how the 2x2 convolutions are computed, the same function either way
    up to float32 rounding: `im2col` (one matrix product of the four shifted views),
    `winograd` (F(m x m, 2 x 2) minimal filtering, `artjax.nn.winograd`: F(6x6, 2x2) on the
    authors' CNN's last layer, 2.94x fewer multiply-adds, F(7x7, 2x2) on its second, 3.06x)
    or `auto`: Winograd where it measured faster on the CPU (layers tiled whole by
    `winograd.tile_for`'s m of 3 or 6 with at least 64 input channels, or of 7 with at
    least 32: the authors' CNN's second and last layers, `nn.conv.conv_algorithm`),
    im2col elsewhere. The authors' CNN's first layer (convolution, ReLU and pool in one,
    `Conv2x2ReLUPool`) always takes the im2col product.
    """

    kind: str = "mlp"
    hidden: tuple[int, ...] = (64, 64)
    conv_channels: tuple[int, ...] = (16, 32)
    one_hot: bool = False
    num_codes: int = 11
    activation: str = "tanh"
    object_codes: tuple[int, ...] = (6, 8, 10)
    conv_algorithm: str = "auto"


@dataclass(frozen=True)
class PPOConfig:
    """PPO as RLlib runs it (adaptive KL penalty, clipped squared value loss)."""

    lr: float = 3e-4
    lr_schedule: tuple[tuple[int, float], ...] = ()
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_clip: float = 10.0
    vf_coef: float = 0.5
    entropy_coef: float = 0.01
    entropy_schedule: tuple[tuple[int, float], ...] = ()
    kl_coeff: float = 0.5
    kl_target: float = 0.01
    grad_clip: float = 0.5
    num_envs: int = 16
    rollout_length: int = 32
    minibatch_size: int = 256
    num_epochs: int = 3
    normalize_advantages: bool = True
    network: NetworkConfig = field(default_factory=NetworkConfig)
    # The minibatch's gradient is the mean of `minibatch_size / microbatch_size` gradients
    # of equal parts, taken one after another (the same gradient up to float32 rounding:
    # every loss term is a mean over samples). 0 = automatic: `ppo.AUTO_MICROBATCH` (64)
    # for the convolutional kinds on the CPU, where a 256-sample pass of the authors' CNN
    # outgrows the caches and its element-wise work runs at memory speed (RESULTS.md,
    # "PPO"); the whole minibatch otherwise.
    microbatch_size: int = 0

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_length

    @property
    def num_minibatches(self) -> int:
        return self.batch_size // self.minibatch_size


@dataclass(frozen=True)
class AdviceConfig:
    """The advice probability p(t) (SPEC.md "ART (Algorithm 1)" step 4), in student env steps.

    Before `burn_in`, p = `initial_rate`; after it, p = `iftp * adr**(t - burn_in)` (`decay`
    "adr") or `max(0, iftp - ads * (t - burn_in))` ("ads"); p = 0 from `cutoff` on.
    `coin` "env" draws the advice coin per environment per step, "batch" one per step for all
    envs (the authors' per-worker coin). `log_prob` is what PPO stores as the behaviour
    log-probability of a step: "mixture" (default: the log of the behaviour actually run,
    (1 - p) pi_S + p pi_T, the exact correction), "student" (the student's log-probability
    of the executed action, SPEC.md step 5's choice) or "sampled" (of the action the student
    had sampled: the authors' bias, to reproduce them). The default departs from SPEC.md on
    measurement: on USAR, "student" collapsed the student's entropy and left it at 0.27
    return after advice stopped, against 1.02 with "mixture" and 0.49 without advice
    (benchmarks/RESULTS.md, "ART and the paper's figures").
    """

    initial_rate: float = 0.0
    burn_in: int = 0
    iftp: float = 0.8
    decay: str = "adr"
    adr: float = 0.999997
    ads: float = 0.0
    cutoff: int = 300_000
    coin: str = "env"
    log_prob: str = "mixture"


@dataclass(frozen=True)
class LossWeights:
    """Extra per-sample weights of a reward model's squared error, on top of 1 (and of
    `nonzero_weight`): `wrong` where round(prediction) != round(target), `over` where
    round(prediction) > round(target) (a rounded false positive costs 1 + wrong + over),
    `positive` where the target is > 0. All 0: plain weighted MSE. The authors' USAR M used
    wrong 10, over 15; their E (fit to M - r) wrong 10, over 10, positive 10."""

    wrong: float = 0.0
    over: float = 0.0
    positive: float = 0.0


@dataclass(frozen=True)
class RewardModelConfig:
    """The reward model M (eq. 2) and the error model E (eq. 3): MLPs on the observation
    (encoded as the policy network's `network.kind` encodes it) and the one-hot action.

    Fitting is Adam minibatch regression for `epochs` passes over the data, `holdout` of it
    kept aside for the reported held-out loss (E: `e_epochs` and `e_lr` where set).
    `nonzero_weight` multiplies the squared error of samples with a non-zero reward (1 =
    plain MSE); `m_loss` and `e_loss` add the authors' rounding-aware weights
    (`LossWeights`). `teacher_steps` is omega, the teacher's own steps collected in its task
    for D_T; `buffer_size` the student samples kept for D_S (a ring buffer on the device).
    D_T as the authors built theirs (USAR): `random_steps` steps of a uniformly random legal
    policy in the source task, `teacher_samples` "rewarded" keeps only the teacher's
    rewarded steps (the rest of its coverage comes from the random policy), and each
    rewarded sample of D_T has a near miss with probability `near_misses`: the same state
    with the agent turned (facing-grid envs) or another legal action, labelled with the
    env's own reward of that (s, a), which is 0 nearly always (the authors assumed 0). D_T
    then holds its samples in `random_steps` + `teacher_steps` slots ("all") or
    `random_steps` + `teacher_steps // 4` ("rewarded": room for rewarded steps and near
    misses on up to a quarter of the teacher's steps; metrics `d_t_samples`, `d_t_dropped`).
    `rounding` "round" rounds the adapted reward to the nearest integer and `binarize` fits
    M (and E's targets) to 1[r > 0] instead of r, as the authors did in USAR (together they
    turn the adapted reward into an event indicator, leaving no small spurious reward for
    the teacher to farm; rounding alone rounds USAR's decayed rubble reward, < 0.5, to 0).
    `scale_targets` fits in units of the targets' RMS (for rewards in the thousands, as
    Pacman's; the model still predicts in the original units).
    `error_target` "r_minus_m": E is fit to r - M and the teacher's reward is M + E (eq. 3
    and 4); "m_minus_r": E is fit to M - r and the reward is M - E (the authors' code; the
    same reward unless the heads are `nonnegative` or `e_loss` is asymmetric).
    `nonnegative` puts a ReLU on both models' outputs (the authors' Pacman: M >= 0, E >= 0).
    `pretrained` names one of the authors' shipped reward models as M (`authors_models`),
    used as shipped instead of fit on D_T. `refit_m` refits M on D_T + D_S after each E
    fit (the authors' USAR: E then lags M by one adaptation), for `refit_epochs` at
    `refit_lr`. `recipe` "authors" records that the env's authors' recipe
    (`presets.with_recipe`) set these fields.
    """

    hidden: tuple[int, ...] = (64, 64)
    network: str = "objects"
    lr: float = 1e-3
    epochs: int = 10
    minibatch_size: int = 256
    holdout: float = 0.1
    nonzero_weight: float = 1.0
    teacher_steps: int = 50_000
    random_steps: int = 0
    teacher_samples: str = "all"
    near_misses: float = 0.0
    buffer_size: int = 65_536
    rounding: str = "none"
    binarize: bool = False
    scale_targets: bool = False
    m_loss: LossWeights = field(default_factory=LossWeights)
    e_loss: LossWeights = field(default_factory=LossWeights)
    e_epochs: int = 0  # 0: `epochs`
    e_lr: float = 0.0  # 0: `lr`
    error_target: str = "r_minus_m"
    nonnegative: bool = False
    pretrained: str = ""
    refit_m: bool = False
    refit_epochs: int = 100
    refit_lr: float = 1e-5
    recipe: str = ""


@dataclass(frozen=True)
class AdaptConfig:
    """When and how the ART teacher adapts (SPEC.md schedule table): from student step
    `start` (TTST) for `window` steps, every `every` (ILTF) steps, fit E on D_S, then
    `iterations` (TTI) teacher PPO iterations with the reward M + E under `teacher_ppo`."""

    start: int = 40_000
    window: int = 3_000
    every: int = 4_000
    iterations: int = 500
    teacher_ppo: PPOConfig = field(default_factory=PPOConfig)
    # The teacher's episodes in its adaptation PPO end at this many steps (0: the task's
    # own limit); the authors' teachers adapted with their own limit (USAR 250, nav 90).
    time_limit: int = 0
    # Diagnostics of every adaptation (evaluation only, never seen by the teacher): the
    # teacher before and after it on the student's true reward over `eval_episodes`
    # episodes (one per env, each at most `eval_length` steps; 0: the task's limit), its
    # drift from the original teacher and the spurious part of its adapted reward. 0
    # episodes: no diagnostics.
    eval_episodes: int = 32
    eval_length: int = 0


@dataclass(frozen=True)
class KickstartConfig:
    """Kickstarting (Schmitt et al. 2018): the student's loss adds `lambda_k(t)` times the
    cross-entropy H(pi_T, pi_S) on the student's own states. Schmitt et al. tuned lambda_k
    by population-based training; we replace that by a fixed schedule from `lambda_0` at
    step 0: "linear" to 0 at `steps`, or "exponential", halving every `steps` (cut to 0 at
    `advice.cutoff` as for the advising methods). `steps` 0 means `advice.cutoff`, so the
    teacher's influence lasts as long as the advising methods' advice."""

    lambda_0: float = 1.0
    schedule: str = "linear"
    steps: int = 0


@dataclass(frozen=True)
class DistillConfig:
    """Distillation reward (Czarnecki et al. 2019): the student's reward becomes
    r + gamma * Phi(s') - Phi(s) with the potential Phi = c * V_T, V_T the teacher's critic
    (Phi of a terminal state 0; truncated episodes use Phi of their final observation).
    The teacher's value scale belongs to the source reward, so c normalises it: c makes
    the RMS of Phi over `samples` states the teacher visits in the student's environment
    equal to `scale` (the order of one episode's target return: shaping neither drowns the
    reward nor vanishes). Potential-based, so the optimal policies are unchanged."""

    scale: float = 1.0
    samples: int = 4096


@dataclass(frozen=True)
class IAAConfig:
    """Introspective Action Advising (Campbell et al. 2023): decaying advice under
    `advice`, given only in states where |V_tgt(s) - V_src(s)| <= `tau`: V_src is the
    teacher's critic, V_tgt a copy of it fine-tuned (Adam, `lr`, `epochs` passes of the
    student's minibatches) on the student's lambda-returns of each advising update, actor
    frozen. Advised steps enter the student's PPO with the importance ratio pi_S / pi_T
    (behaviour log-probability = the teacher's), clipped by PPO's clip. `tau` is in units
    of the env's return (per-env defaults in the presets)."""

    tau: float = 0.1
    lr: float = 1e-3
    epochs: int = 1


@dataclass(frozen=True)
class RunConfig:
    """One run: which env and task, how many seeds and steps, where its files go."""

    env: str = "navigation"
    task: str = "target"
    method: str = "no_advice"
    seeds: int = 1
    seed: int = 0
    total_steps: int = 300_000
    chunk_updates: int = 10
    checkpoint_every: int = 1
    # ... but no sooner than this many seconds after the previous checkpoint (0: no limit).
    # A save of a whole vmapped state costs 0.2-0.6 s here, against a few tenths of a second
    # per chunk for a small env: saving every chunk cost navigation's ART a third of its
    # time. The last chunk, Ctrl-C and a non-finite loss always save.
    checkpoint_min_interval_s: float = 30.0
    out: str = "runs/run"
    ppo: PPOConfig = field(default_factory=PPOConfig)
    advice: AdviceConfig = field(default_factory=AdviceConfig)
    reward_model: RewardModelConfig = field(default_factory=RewardModelConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    kickstart: KickstartConfig = field(default_factory=KickstartConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    iaa: IAAConfig = field(default_factory=IAAConfig)
    teacher: str = ""  # the source teacher's run directory; "" = the teacher store's
    ideal_teacher: str = ""  # the `ideal` method's teacher (trained on `task`); "" = the store's
    # The store trains the ideal teacher over this many seeds and keeps the best on the
    # task, so that `ideal` is an upper line rather than one seed's luck.
    ideal_teacher_seeds: int = 3
    teacher_task: str = "source"  # the task of the (non-ideal) teacher
    teacher_steps: int = 0  # steps to train a missing teacher; 0 = the env preset's total_steps
    devices: int = 1  # seeds split over this many devices (on the CPU: host devices)
    # A reward sweep: one program over these tasks x the seeds (members task-major: every
    # seed of the first task, then the second's ...), each member trained on its own task's
    # params. Empty: the run trains `task` alone. When set, `task` must be one of them.
    sweep_tasks: tuple[str, ...] = ()
    # How a device runs its members: "vmap" (vectorised), or "map" (one after another in a
    # loop: each member's result then does not depend on how many members share its
    # device, so sharding over devices and processes is bit-exact; vmapped members agree
    # across device counts only up to float rounding, which grows over many gradient
    # steps). "auto" is vmap: on this 2-core CPU map ran at half vmap's speed for the
    # USAR, Pacman and navigation presets (benchmarks/RESULTS.md), and an env stepped on
    # the host needs vmap's one batched callback per step.
    member_loop: str = "auto"

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks trained: the sweep's, or `task` alone."""
        return self.sweep_tasks or (self.task,)

    @property
    def members(self) -> list[tuple[str, int]]:
        """`(task, seed)` of every member of the vmapped run, in its order."""
        return [(t, self.seed + i) for t in self.tasks for i in range(self.seeds)]

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.ppo.batch_size

    @property
    def num_chunks(self) -> int:
        return -(-self.num_updates // self.chunk_updates)

    @property
    def run_steps(self) -> int:
        """Env steps each member really takes: `total_steps` down to whole updates, then up
        to whole chunks (e.g. 300,000 at batch 512 in chunks of 5 updates: 299,520)."""
        return self.num_chunks * self.chunk_updates * self.ppo.batch_size


def teacher_dir_of(cfg: RunConfig) -> str:
    """The teacher directory a run's config names for its method ("" for none)."""
    return cfg.ideal_teacher if cfg.method == "ideal" else cfg.teacher


def teacher_task(cfg: RunConfig) -> str:
    """The task of the teacher a method advises from: the student's own for `ideal`."""
    return cfg.task if cfg.method == "ideal" else cfg.teacher_task


# --- validation ----------------------------------------------------------------------------
def validate(cfg: RunConfig) -> RunConfig:
    """Raise ConfigError naming the bad field and the fix; return cfg unchanged otherwise."""

    check_types(cfg)
    if cfg.env not in envs.names():
        raise ConfigError(f"env: unknown env {cfg.env!r}; known envs: {', '.join(envs.names())}")
    tasks = envs.make(cfg.env).task_names()
    if cfg.task not in tasks:
        raise ConfigError(
            f"task: unknown task {cfg.task!r} for env {cfg.env!r}; known tasks: {', '.join(tasks)}"
        )
    if cfg.method not in METHODS:
        raise ConfigError(f"method: unknown method {cfg.method!r}; known: {', '.join(METHODS)}")
    _validate_sweep(cfg, tasks)
    if cfg.member_loop not in MEMBER_LOOPS:
        raise ConfigError(f"member_loop: use one of {', '.join(MEMBER_LOOPS)}, got "
                          f"{cfg.member_loop!r}")
    for name in ("seeds", "total_steps", "chunk_updates", "checkpoint_every", "devices",
                 "ideal_teacher_seeds"):
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{name}: must be positive, got {getattr(cfg, name)}")
    if not cfg.checkpoint_min_interval_s >= 0:
        raise ConfigError("checkpoint_min_interval_s: must be >= 0 seconds (0: save every "
                          f"checkpoint_every chunks), got {cfg.checkpoint_min_interval_s}")
    p = cfg.ppo
    _validate_ppo(p, "ppo.")
    if cfg.total_steps < p.batch_size:
        raise ConfigError(
            f"total_steps: {cfg.total_steps} is less than one batch ({p.batch_size} steps); "
            "raise total_steps or shrink ppo.num_envs / ppo.rollout_length"
        )
    if cfg.teacher_task not in tasks:
        raise ConfigError(
            f"teacher_task: unknown task {cfg.teacher_task!r} for env {cfg.env!r}; known tasks: "
            f"{', '.join(tasks)}"
        )
    _validate_advice(cfg.advice)
    _validate_teachers(cfg)
    _validate_reward_model(cfg)
    _validate_adapt(cfg)
    _validate_baselines(cfg)
    return cfg


def check_types(cfg, prefix: str = "") -> None:
    """Every field of `cfg` (a config dataclass, recursively) has its annotated type: floats
    finite numbers, integers whole numbers, bools bools, tuples of their element type, so a
    malformed value is one ConfigError naming the field rather than a traceback later."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        value, name = getattr(cfg, f.name), prefix + f.name
        if is_dataclass(value):
            check_types(value, name + ".")
            continue
        problem = _type_problem(hints[f.name], value)
        if problem:
            raise ConfigError(f"{name}: {problem}, got {value!r}")


def _type_problem(hint, value) -> str:
    """Why `value` is not of type `hint` ("" if it is)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        example = _example(hint)
        if not isinstance(value, tuple):
            return f"expected a list such as {example}"
        items = (zip(args, value, strict=False) if args[-1] is not Ellipsis
                 else ((args[0], v) for v in value))
        if args[-1] is not Ellipsis and len(value) != len(args):
            return f"expected a list of {len(args)} values such as {example}"
        for h, v in items:
            if _type_problem(h, v):
                return f"expected a list such as {example}"
        return ""
    if hint is bool:
        return "" if isinstance(value, bool) else "expected true or false"
    if hint is int:
        return "" if isinstance(value, int) and not isinstance(value, bool) else \
            "expected a whole number"
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return "expected a number"
        return "" if math.isfinite(value) else "expected a finite number"
    if hint is str:
        return "" if isinstance(value, str) else "expected a string"
    return ""


def _example(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if args and args[-1] is Ellipsis:
            if typing.get_origin(args[0]) is tuple:  # a schedule of (step, value) pairs
                return "[[0, 0.001], [100000, 0.0001]]"
            inner = _example(args[0])
            return f"[{inner}, {inner}]"
        return "[" + ", ".join(_example(a) for a in args) + "]"
    return {int: "64", float: "0.001", str: '"name"', bool: "true"}.get(hint, "?")


def _validate_advice(cfg: AdviceConfig, prefix: str = "advice.") -> None:
    """Raise ConfigError naming the bad field of an AdviceConfig."""
    for name, allowed in (("decay", DECAYS), ("coin", COINS), ("log_prob", LOG_PROBS)):
        if getattr(cfg, name) not in allowed:
            raise ConfigError(
                f"{prefix}{name}: unknown value {getattr(cfg, name)!r}; use one of "
                f"{', '.join(allowed)}"
            )
    for name in ("initial_rate", "iftp"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ConfigError(f"{prefix}{name}: a probability in [0, 1], got {getattr(cfg, name)}")
    if not 0.0 < cfg.adr <= 1.0:
        raise ConfigError(f"{prefix}adr: the per-step decay rate must be in (0, 1], got {cfg.adr}")
    if cfg.ads < 0:
        raise ConfigError(f"{prefix}ads: the per-step decrement must be >= 0, got {cfg.ads}")
    for name in ("burn_in", "cutoff"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{prefix}{name}: must be >= 0, got {getattr(cfg, name)}")


def _validate_sweep(cfg: RunConfig, tasks) -> None:
    if not cfg.sweep_tasks:
        return
    bad = [t for t in cfg.sweep_tasks if t not in tasks]
    if bad:
        raise ConfigError(f"sweep_tasks: unknown task(s) {', '.join(map(repr, bad))} for env "
                          f"{cfg.env!r}; known tasks: {', '.join(tasks)}")
    if len(set(cfg.sweep_tasks)) != len(cfg.sweep_tasks):
        raise ConfigError(f"sweep_tasks: {list(cfg.sweep_tasks)} names a task twice; list "
                          "each once (seeds give the repeats)")
    if cfg.task not in cfg.sweep_tasks:
        raise ConfigError(f"task: {cfg.task!r} is not one of sweep_tasks "
                          f"{list(cfg.sweep_tasks)}; set task to one of them (the CLI's "
                          "--sweep-tasks sets it to the first)")
    if cfg.method == "ideal":
        raise ConfigError("sweep_tasks: the ideal method's teacher is trained on the student's "
                          "task, one teacher per task; run `ideal` once per task instead")


def _validate_ppo(p: PPOConfig, prefix: str) -> None:
    """The checks of one PPOConfig (the student's `ppo.`, the teacher's
    `adapt.teacher_ppo.`), naming fields with `prefix`."""
    for name in ("num_envs", "rollout_length", "minibatch_size", "num_epochs"):
        if getattr(p, name) <= 0:
            raise ConfigError(f"{prefix}{name}: must be positive, got {getattr(p, name)}")
    if p.batch_size % p.minibatch_size:
        raise ConfigError(
            f"{prefix}minibatch_size: {p.minibatch_size} does not divide the batch "
            f"num_envs x rollout_length = {p.num_envs} x {p.rollout_length} = {p.batch_size}; "
            "pick a divisor"
        )
    if p.microbatch_size < 0 or (p.microbatch_size and p.minibatch_size % p.microbatch_size):
        raise ConfigError(
            f"{prefix}microbatch_size: {p.microbatch_size} must be 0 (automatic) or a "
            f"positive divisor of minibatch_size {p.minibatch_size}"
        )
    for name in ("lr", "gamma", "clip", "vf_clip"):
        if getattr(p, name) <= 0:
            raise ConfigError(f"{prefix}{name}: must be positive, got {getattr(p, name)}")
    if not 0 <= p.gae_lambda <= 1 or not 0 < p.gamma <= 1:
        raise ConfigError(f"{prefix}gamma must be in (0, 1] and {prefix}gae_lambda in [0, 1]")
    for name in ("lr_schedule", "entropy_schedule"):
        sched = getattr(p, name)
        steps = [s for s, _ in sched]
        if steps != sorted(steps) or (sched and steps[0] != 0):
            raise ConfigError(
                f"{prefix}{name}: give (step, value) pairs starting at step 0 in increasing "
                f"order, got {sched}"
            )
    if p.network.kind not in NETWORKS:
        raise ConfigError(
            f"{prefix}network.kind: unknown network {p.network.kind!r}; known: "
            f"{', '.join(NETWORKS)}"
        )
    if p.network.activation not in ("tanh", "relu"):
        raise ConfigError(f"{prefix}network.activation: use 'tanh' or 'relu'")
    if p.network.conv_algorithm not in CONV_ALGORITHMS:
        raise ConfigError(
            f"{prefix}network.conv_algorithm: unknown algorithm {p.network.conv_algorithm!r}; "
            f"known: {', '.join(CONV_ALGORITHMS)}"
        )


def _validate_teachers(cfg: RunConfig) -> None:
    """An `authors:NAME` teacher names a shipped policy of this env."""
    for name in ("teacher", "ideal_teacher"):
        value = getattr(cfg, name)
        if not value.startswith(authors_files.PREFIX):
            continue
        policy = value[len(authors_files.PREFIX):]
        known = [n for n in authors_files.names(authors_files.TEACHERS)
                 if n in authors_files.TEACHER_TASKS]
        if policy not in known:
            raise ConfigError(f"{name}: no shipped policy {policy!r} in "
                              f"{authors_files.default_dir(authors_files.TEACHERS)} (known: "
                              f"{', '.join(known) or 'none'}; set "
                              f"{authors_files.ENV_VARS[authors_files.TEACHERS]})")
        spec = authors_files.spec(policy, authors_files.TEACHERS)
        if spec["env"] != cfg.env:
            raise ConfigError(f"{name}: {policy!r} is a {spec['env']} policy, not {cfg.env}'s")
    if cfg.reward_model.pretrained:
        known = authors_files.names(authors_files.REWARD_MODELS)
        if cfg.reward_model.pretrained not in known:
            raise ConfigError(f"reward_model.pretrained: no shipped reward model "
                              f"{cfg.reward_model.pretrained!r} (known: "
                              f"{', '.join(known) or 'none'}; set "
                              f"{authors_files.ENV_VARS[authors_files.REWARD_MODELS]})")


def _validate_reward_model(cfg: RunConfig) -> None:
    r = cfg.reward_model
    for name in ("lr", "epochs", "minibatch_size", "nonzero_weight", "teacher_steps",
                 "buffer_size", "refit_epochs", "refit_lr"):
        if getattr(r, name) <= 0:
            raise ConfigError(f"reward_model.{name}: must be positive, got {getattr(r, name)}")
    for name in ("e_epochs", "e_lr"):
        if getattr(r, name) < 0:
            raise ConfigError(f"reward_model.{name}: must be >= 0 (0: the M value), got "
                              f"{getattr(r, name)}")
    for which in ("m_loss", "e_loss"):
        for f in fields(LossWeights):
            v = getattr(getattr(r, which), f.name)
            if not v >= 0:
                raise ConfigError(f"reward_model.{which}.{f.name}: a weight >= 0, got {v}")
    if not 0.0 <= r.holdout < 1.0:
        raise ConfigError(f"reward_model.holdout: a fraction in [0, 1), got {r.holdout}")
    if r.random_steps < 0:
        raise ConfigError(f"reward_model.random_steps: random-policy steps for D_T, >= 0, got "
                          f"{r.random_steps}")
    if not 0.0 <= r.near_misses <= 1.0:
        raise ConfigError(f"reward_model.near_misses: a probability in [0, 1], got "
                          f"{r.near_misses}")
    for name, allowed in (("rounding", ROUNDINGS), ("error_target", ERROR_TARGETS),
                          ("recipe", RECIPES), ("teacher_samples", TEACHER_SAMPLES)):
        if getattr(r, name) not in allowed:
            raise ConfigError(f"reward_model.{name}: use one of "
                              f"{', '.join(repr(a) for a in allowed)}, got {getattr(r, name)!r}")
    if r.teacher_samples == "rewarded" and r.random_steps == 0 and not r.pretrained:
        raise ConfigError("reward_model.teacher_samples: 'rewarded' keeps only the teacher's "
                          "rewarded steps, so D_T needs reward_model.random_steps > 0 for its "
                          "unrewarded ones")
    if r.network not in ("objects", "mlp"):
        raise ConfigError(
            f"reward_model.network: the observation encoding, 'objects' or 'mlp', got {r.network!r}"
        )
    if any(h <= 0 for h in r.hidden):
        raise ConfigError(f"reward_model.hidden: layer sizes must be positive, got {r.hidden}")
    if cfg.method in ADAPTING_METHODS and r.buffer_size < cfg.ppo.batch_size:
        raise ConfigError(
            f"reward_model.buffer_size: {r.buffer_size} is smaller than one student batch "
            f"({cfg.ppo.batch_size}); raise it"
        )


def _validate_adapt(cfg: RunConfig) -> None:
    a = cfg.adapt
    if a.start < 0:
        raise ConfigError(f"adapt.start: must be >= 0, got {a.start}")
    for name in ("window", "every", "iterations"):
        if getattr(a, name) <= 0:
            raise ConfigError(f"adapt.{name}: must be positive, got {getattr(a, name)}")
    for name, zero in (("time_limit", "the task's limit"), ("eval_episodes", "off"),
                       ("eval_length", "the task's limit")):
        if getattr(a, name) < 0:
            raise ConfigError(f"adapt.{name}: must be >= 0 (0: {zero}), got "
                              f"{getattr(a, name)}")
    _validate_ppo(a.teacher_ppo, "adapt.teacher_ppo.")


def _validate_baselines(cfg: RunConfig) -> None:
    k, d, i = cfg.kickstart, cfg.distill, cfg.iaa
    if k.schedule not in ("linear", "exponential"):
        raise ConfigError(
            f"kickstart.schedule: use 'linear' or 'exponential', got {k.schedule!r}"
        )
    if k.lambda_0 < 0 or k.steps < 0:
        raise ConfigError("kickstart.lambda_0 and kickstart.steps must be >= 0")
    if k.steps == 0 and cfg.advice.cutoff == 0 and cfg.method == "kickstarting":
        raise ConfigError(
            "kickstart.steps: 0 means advice.cutoff, which is 0; give kickstart.steps > 0"
        )
    if d.scale <= 0 or d.samples <= 0:
        raise ConfigError("distill.scale and distill.samples must be positive")
    if i.tau < 0:
        raise ConfigError(f"iaa.tau: the value-gap threshold must be >= 0, got {i.tau}")
    if i.lr <= 0 or i.epochs <= 0:
        raise ConfigError("iaa.lr and iaa.epochs must be positive")


# --- JSON ----------------------------------------------------------------------------------
def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _build(cls, data: dict, path: str = ""):
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ConfigError(
            f"{path}{sorted(unknown)[0]}: unknown field; known fields: {', '.join(known)}"
        )
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        if is_dataclass(default):
            if not isinstance(value, dict):
                raise ConfigError(f"{path}{name}: expected a mapping of fields, got {value!r}")
            kwargs[name] = _build(type(default), value, f"{path}{name}.")
        elif isinstance(default, tuple):
            kwargs[name] = _tuplify(value)
        else:
            kwargs[name] = _coerce(f"{path}{name}", default, value)
    return cls(**kwargs)


def _tuplify(value):
    if isinstance(value, list | tuple):
        return tuple(_tuplify(v) for v in value)
    return value


def _coerce(name: str, default: Any, value: Any):
    """Parse a value (possibly a string from the command line) to the default's type."""
    kind = type(default)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    if kind is int:  # a whole number: 2.5, inf and nan are errors, never truncated
        if isinstance(value, bool):
            raise ConfigError(f"{name}: expected a whole number, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not math.isfinite(number) or not number.is_integer():
            raise ConfigError(f"{name}: expected a whole number, got {value!r}")
        return int(number)
    if kind is float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not math.isfinite(number):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}")
        return number
    try:
        return kind(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected {kind.__name__}, got {value!r}") from None


def from_dict(data: dict) -> RunConfig:
    return _build(RunConfig, data)


def save(cfg: RunConfig, path: str | Path) -> None:
    Path(path).write_text(json.dumps(to_dict(cfg), indent=1) + "\n")


def load(path: str | Path) -> RunConfig:
    """The config of a JSON file. A run's own `config.json` gets `out` = the folder that
    holds it, so a run directory works wherever it has been moved (the `out` recorded at
    its start names where it was then)."""
    data = read_json(path)
    if Path(path).name == RUN_CONFIG and isinstance(data.get("out"), str):
        data = {**data, "out": str(Path(path).parent)}
    return from_dict(data)


RUN_CONFIG = "config.json"  # a run directory's own config


def read_json(path: str | Path) -> dict:
    """The JSON object of a config file (ConfigError if missing, malformed or not a mapping)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {path} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping of fields, got "
                          f"{type(data).__name__}")
    return data


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """`{"ppo": {"lr": 1e-3}}` -> `{"ppo.lr": 1e-3}` (the keys `override` takes)."""
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


def override(cfg: RunConfig, dotted: dict[str, Any]) -> RunConfig:
    """Apply `{"ppo.lr": "3e-4", "seeds": "5"}` style overrides (values may be strings)."""
    data = to_dict(cfg)
    for key, value in dotted.items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], dict):
                raise ConfigError(f"{key}: unknown field")
            node = node[part]
        if parts[-1] not in node:
            raise ConfigError(f"{key}: unknown field; known: {', '.join(node)}")
        if isinstance(node[parts[-1]], dict):
            raise ConfigError(f"{key}: a group of fields, not a value; set its fields "
                              f"({', '.join(key + '.' + k for k in node[parts[-1]])})")
        if isinstance(node[parts[-1]], tuple | list) and isinstance(value, str):
            try:
                value = json.loads(value.replace("(", "[").replace(")", "]"))
            except json.JSONDecodeError:  # a comma-separated list of names: a,b,c
                if any(c in value for c in "[]()"):
                    raise ConfigError(f"{key}: not a well-formed list: {value!r}") from None
                value = [v.strip() for v in value.split(",") if v.strip()]
        node[parts[-1]] = value
    return from_dict(data)
