"""One-line meanings of the config fields, for `artjax train --help`.

A field's meaning is `MEANINGS[(class, field)]` where given, else the comment on its line or
just above it in `artjax/config.py`, else the sentence of its class's docstring that names
it: the dataclasses stay the one place that documents the options.
"""

from __future__ import annotations

import ast
import functools
import inspect
import re
import textwrap

from artjax import config as C

# Fields whose comments and class docstrings do not say what they are.
MEANINGS = {
    ("RunConfig", "env"): "the environment (`artjax envs` lists them)",
    ("RunConfig", "task"): "the student's task (reward) in the env",
    ("RunConfig", "method"): f"how the student is taught: {', '.join(C.METHODS)}",
    ("RunConfig", "seeds"): "seeds trained together, vmapped (seed, seed + 1, ...)",
    ("RunConfig", "seed"): "the first seed",
    ("RunConfig", "total_steps"): "env steps per seed, rounded to whole chunks of updates",
    ("RunConfig", "chunk_updates"): "PPO updates per compiled chunk (between host work)",
    ("RunConfig", "checkpoint_every"): "save a checkpoint every this many chunks",
    ("RunConfig", "checkpoint_min_interval_s"): "but no sooner than this many seconds after "
                                                "the previous one (0: no limit)",
    ("RunConfig", "out"): "the run directory (config.json, metrics.jsonl, checkpoints/)",
    ("NetworkConfig", "kind"): f"the policy network: {', '.join(C.NETWORKS)}",
    ("NetworkConfig", "hidden"): "dense layer sizes, e.g. [64, 64]",
    ("NetworkConfig", "conv_channels"): "channels of the cnn kind's 2x2 convolutions",
    ("NetworkConfig", "one_hot"): "one-hot every channel of grid observations",
    ("NetworkConfig", "num_codes"): "the number of codes a one-hot grid channel takes",
    ("NetworkConfig", "activation"): "tanh or relu",
    ("NetworkConfig", "object_codes"): "the grid codes the objects kind locates",
    ("NetworkConfig", "conv_algorithm"): f"2x2 convolution kernels: {', '.join(C.CONV_ALGORITHMS)}",
    ("PPOConfig", "lr"): "Adam's learning rate",
    ("PPOConfig", "lr_schedule"): "piecewise-linear lr in env steps, [[0, lr0], [step, lr1]]",
    ("PPOConfig", "gamma"): "the discount factor",
    ("PPOConfig", "gae_lambda"): "GAE's lambda",
    ("PPOConfig", "clip"): "PPO's ratio clip",
    ("PPOConfig", "vf_clip"): "the value loss's clip (RLlib's vf_clip_param)",
    ("PPOConfig", "vf_coef"): "the value loss's weight",
    ("PPOConfig", "entropy_coef"): "the entropy bonus's weight",
    ("PPOConfig", "entropy_schedule"): "piecewise-linear entropy_coef in env steps",
    ("PPOConfig", "kl_coeff"): "the adaptive KL penalty's initial coefficient",
    ("PPOConfig", "kl_target"): "the KL the adaptive penalty aims at",
    ("PPOConfig", "grad_clip"): "the gradients' global-norm clip",
    ("PPOConfig", "num_envs"): "parallel envs per seed",
    ("PPOConfig", "rollout_length"): "steps per env per update (batch = num_envs x this)",
    ("PPOConfig", "minibatch_size"): "samples per minibatch (divides the batch)",
    ("PPOConfig", "num_epochs"): "passes over each batch",
    ("PPOConfig", "normalize_advantages"): "normalise advantages per minibatch",
    ("PPOConfig", "microbatch_size"): "gradient parts per minibatch, 0 = automatic",
    ("AdviceConfig", "initial_rate"): "the advice probability before burn_in",
    ("AdviceConfig", "burn_in"): "student steps before the decaying advice starts",
    ("AdviceConfig", "iftp"): "the advice probability when it starts to decay (IFTP)",
    ("AdviceConfig", "decay"): "adr (multiplicative) or ads (linear) decay",
    ("AdviceConfig", "adr"): "the per-step multiplicative decay (decay adr)",
    ("AdviceConfig", "ads"): "the per-step decrement (decay ads)",
    ("AdviceConfig", "cutoff"): "student step from which no advice is given",
    ("AdviceConfig", "coin"): "env (a coin per env per step) or batch (one per step)",
    ("AdviceConfig", "log_prob"): "behaviour log-probability of advised steps: "
                                  + ", ".join(C.LOG_PROBS),
    ("LossWeights", "wrong"): "extra weight where round(prediction) != round(target)",
    ("LossWeights", "over"): "extra weight where round(prediction) > round(target)",
    ("LossWeights", "positive"): "extra weight where the target is > 0",
    ("RewardModelConfig", "hidden"): "the reward models' dense layer sizes",
    ("RewardModelConfig", "network"): "the observation encoding: objects or mlp",
    ("RewardModelConfig", "lr"): "M's Adam learning rate",
    ("RewardModelConfig", "epochs"): "M's passes over its data",
    ("RewardModelConfig", "minibatch_size"): "the reward models' minibatch",
    ("RewardModelConfig", "holdout"): "fraction of the data held out for the reported loss",
    ("RewardModelConfig", "nonzero_weight"): "squared-error weight of non-zero-reward samples",
    ("RewardModelConfig", "teacher_steps"): "omega: the teacher's own steps collected for D_T",
    ("RewardModelConfig", "random_steps"): "random-policy steps added to D_T",
    ("RewardModelConfig", "teacher_samples"): "all, or rewarded (the teacher's rewarded steps)",
    ("RewardModelConfig", "near_misses"): "probability of a near-miss sample per rewarded one",
    ("RewardModelConfig", "buffer_size"): "student samples kept for D_S",
    ("RewardModelConfig", "rounding"): "none, or round the adapted reward",
    ("RewardModelConfig", "binarize"): "fit M to 1[r > 0] instead of r",
    ("RewardModelConfig", "scale_targets"): "fit in units of the targets' RMS",
    ("RewardModelConfig", "error_target"): "r_minus_m (eq. 3) or m_minus_r (the authors')",
    ("RewardModelConfig", "nonnegative"): "ReLU on both models' outputs",
    ("RewardModelConfig", "pretrained"): "one of the authors' shipped reward models as M",
    ("RewardModelConfig", "refit_m"): "refit M on D_T + D_S after each E fit",
    ("RewardModelConfig", "refit_epochs"): "epochs of that refit",
    ("RewardModelConfig", "refit_lr"): "learning rate of that refit",
    ("RewardModelConfig", "recipe"): "'authors': the env's authors' recipe sets these fields",
    ("AdaptConfig", "start"): "TTST: the student step of the first adaptation",
    ("AdaptConfig", "window"): "the adaptation window, in student steps",
    ("AdaptConfig", "every"): "ILTF: student steps between adaptations",
    ("AdaptConfig", "iterations"): "TTI: teacher PPO iterations per adaptation",
    ("RewardModelConfig", "e_epochs"): "E's passes over D_S (0: epochs)",
    ("RewardModelConfig", "e_lr"): "E's learning rate (0: lr)",
    ("AdaptConfig", "time_limit"): "the teacher's episode limit in adaptation (0: the task's)",
    ("AdaptConfig", "eval_episodes"): "episodes of each adaptation's diagnostics (0: none)",
    ("AdaptConfig", "eval_length"): "steps per diagnostic episode (0: the task's limit)",
    ("RunConfig", "ideal_teacher_seeds"): "seeds of the store's ideal teacher, the best kept",
    ("RunConfig", "devices"): "devices the seeds are split over (CPU: host devices)",
    ("RunConfig", "sweep_tasks"): "a reward sweep: these tasks x the seeds as one program",
    ("RunConfig", "member_loop"): "auto, vmap or map: how a device runs its members",
    ("KickstartConfig", "lambda_0"): "the cross-entropy weight at step 0",
    ("KickstartConfig", "schedule"): "linear or exponential decay of lambda_k",
    ("KickstartConfig", "steps"): "decay length in steps (0: advice.cutoff)",
    ("DistillConfig", "scale"): "the RMS the potential c V_T is scaled to",
    ("DistillConfig", "samples"): "states used to measure that RMS",
    ("IAAConfig", "tau"): "advise where |V_tgt - V_src| <= tau",
    ("IAAConfig", "lr"): "the critic copy's learning rate",
    ("IAAConfig", "epochs"): "the critic copy's passes per update",
}


def meaning(cls, name: str) -> str:
    """A field's one-line meaning (see the module docstring)."""
    key = (cls.__name__, name)
    if key in MEANINGS:
        return MEANINGS[key]
    found = _comments(cls).get(name) or _from_docstring(cls, name)
    return found or f"see artjax.config.{cls.__name__}"


@functools.cache
def _comments(cls) -> dict[str, str]:
    """field -> the first sentence of the comment on its line or in the lines above it."""
    lines = textwrap.dedent(inspect.getsource(cls)).splitlines()
    out = {}
    for node in ast.parse("\n".join(lines)).body[0].body:
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        line = lines[node.lineno - 1]
        text = line.split("#", 1)[1] if "#" in line else ""
        if not text:
            above = []
            for prev in reversed(lines[:node.lineno - 1]):
                if not prev.strip().startswith("#"):
                    break
                above.insert(0, prev.strip()[1:].strip())
            text = " ".join(above)
        if text.strip():
            out[node.target.id] = _sentence(text)
    return out


def _from_docstring(cls, name: str) -> str:
    doc = " ".join((cls.__doc__ or "").split())
    for sentence in re.split(r"(?<=[.;])\s+", doc):
        if f"`{name}`" in sentence:
            return _sentence(sentence)
    return ""


def _sentence(text: str, limit: int = 110) -> str:
    text = " ".join(text.split()).strip()
    first = re.split(r"(?<=[.;])\s", text)[0].rstrip(".;")
    return first if len(first) <= limit else first[:limit - 3].rstrip() + "..."
