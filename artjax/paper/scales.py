"""The scales of `artjax reproduce`: the student and teacher budgets of every env, as data.

A `Scale` gives each env an `EnvBudget` (student steps, teacher steps, seeds, evaluation
episodes, and dotted config overrides applied on top of the env's preset); `base_config`
turns one into the `RunConfig` every method of that env starts from.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from artjax import config as C
from artjax import presets


@dataclass(frozen=True)
class EnvBudget:
    """One env's budgets at a scale; None takes the scale's value."""

    steps: int
    teacher_steps: int = 0  # 0: the preset's
    seeds: int | None = None
    episodes: int | None = None  # teachers' evaluation episodes in the figure tables
    overrides: dict[str, Any] = field(default_factory=dict)  # dotted RunConfig fields
    # dotted fields for the authors' variants only (`variants.VARIANTS`), where their costs
    # need scaling at this scale
    variant_overrides: dict[str, Any] = field(default_factory=dict)
    authors_variant: bool = True  # False: the comparisons leave the authors' variants out


@dataclass(frozen=True)
class Scale:
    """Budgets for every env, and the job-wide numbers."""

    envs: dict[str, EnvBudget]
    episodes: int  # teachers' evaluation episodes (Fig. 3/5/12 tables)
    seeds: int
    devices: int = 1  # the seeds of a run split over this many (host) devices
    reference_episodes: int | None = None  # the authors' policies (None: `episodes`)
    sweep_episodes: int = 1000  # Fig. 6/7's final evaluation per member

    def budget(self, env: str) -> EnvBudget:
        if env not in self.envs:
            raise C.ConfigError(f"scale: no budget for env {env!r}; it has "
                                f"{', '.join(self.envs)}")
        return self.envs[env]

    def seeds_of(self, env: str) -> int:
        b = self.budget(env)
        return self.seeds if b.seeds is None else b.seeds

    def episodes_of(self, env: str) -> int:
        b = self.budget(env)
        return self.episodes if b.episodes is None else b.episodes

    @property
    def authors_episodes(self) -> int:
        return self.episodes if self.reference_episodes is None else self.reference_episodes


def base_config(scale: Scale, env: str, where: Path) -> C.RunConfig:
    """The env's preset at the scale's budgets (and its overrides), runs under `where`."""
    b = scale.budget(env)
    base = replace(presets.preset(env), seeds=scale.seeds_of(env), total_steps=b.steps,
                   chunk_updates=5, teacher_steps=b.teacher_steps, devices=scale.devices,
                   out=str(where))
    return C.override(base, b.overrides) if b.overrides else base


# "cpu" is `make reproduce`'s: the whole job in about 70 minutes on 2 cores, teachers
# included (benchmarks/RESULTS.md). Its schedules are the presets' scaled to its budgets:
# - USAR (1M student steps, 3M-step teachers): the preset's burn-in and its three
#   adaptations from 100k, advice to the cut-off at 800k with p ~ 0.19 there (the preset's
#   p at its 1.2M cut-off), TTI 35 (the paper's 150 x 7M scaled to 1M is 21).
# - Skiing (host emulators, about 3k agent steps/s here): 2 seeds x 100k steps (the
#   unadvised students reach 90% of the ideal teacher's return by about 90k), 200k-step
#   teachers (every gate by about 125k); its schedule (100k burn-in, advice to 2M, TTI 500)
#   scaled: p = 1 for 15k steps, ADR to p ~ 0.14 (the paper's p at 2M) at the 83k cut-off,
#   one adaptation at 16.8k (the authors' trigger, every 2 updates of 4192) of TTI 20, D_T
#   half the authors' 41,920 steps; one device (the emulators live in one process).
# - USAR 10 rubble (ADS 5e-7 to 0 at 1M, three adaptations of TTI 150 from 100k), at 300k
#   steps x 20 members: advice to 0 at 240k, one adaptation (at 106k) of TTI 25.
# - Navigation: 450k student steps, advice to the preset's cut-off at 300k, so that the
#   paper's claim about the students after advice stops can show. The authors' variant
#   (their CNN teacher: seconds per teacher PPO iteration here) trains 3 seeds and adapts
#   with TTI 100 instead of 500 (5 seeds at TTI 100 took 18 minutes on a shared machine).
# - USAR's authors' variant is left out at the cpu scales: with their shipped CNN M one
#   adaptation of 5 seeds ran over 25 minutes here without finishing (the CNN scores every
#   teacher step). Where it runs: 3 seeds (their CNN teacher advises every student step to
#   the cut-off), and the shipped M is not refit on D_T + D_S after each E (the refit of
#   their CNN M costs tens of minutes a run here; at lr 1e-5 it moves M little).
# - Pacman: 300k student steps, 1M-step teachers.
# - Teachers' evaluations 100 episodes, Skiing's 30 (1500-step episodes on the emulators);
#   the authors' policies 50 episodes each.
CPU = Scale(
    episodes=100, seeds=5, devices=2, reference_episodes=50, sweep_episodes=1000,
    envs={
        "navigation": EnvBudget(450_000, variant_overrides={"adapt.iterations": 100,
                                                            "seeds": 3}),
        "usar": EnvBudget(1_000_000, 3_000_000, overrides={
            "advice.cutoff": 800_000, "advice.adr": 0.9999976, "adapt.iterations": 35},
            variant_overrides={"reward_model.refit_m": False, "seeds": 3},
            authors_variant=False),
        "pacman": EnvBudget(300_000, 1_000_000),
        "skiing": EnvBudget(100_000, 200_000, seeds=2, episodes=30, overrides={
            "advice.burn_in": 15_000, "advice.adr": 0.99997109, "advice.cutoff": 83_000,
            "adapt.start": 15_000, "adapt.iterations": 20,
            "reward_model.teacher_steps": 20_960, "devices": 1}),
        "usar10": EnvBudget(300_000, 3_000_000, overrides={
            "advice.ads": 2.08e-6, "advice.cutoff": 240_000, "adapt.window": 10_000,
            "adapt.iterations": 25}),
    })

# About two hours on 2 cores: 1.5M-step USAR students with TTI 50, Skiing 2 seeds x 150k,
# USAR 10 rubble 500k steps.
CPU_LONG = Scale(
    episodes=200, seeds=5, devices=2, reference_episodes=100, sweep_episodes=1000,
    envs={
        "navigation": EnvBudget(450_000, variant_overrides={"adapt.iterations": 200}),
        "usar": EnvBudget(1_500_000, 3_000_000, overrides={"adapt.iterations": 50},
                          variant_overrides={"reward_model.refit_m": False},
                          authors_variant=False),
        "pacman": EnvBudget(300_000, 1_000_000),
        "skiing": EnvBudget(150_000, 250_000, seeds=2, overrides={
            "advice.burn_in": 15_000, "advice.adr": 0.999982, "advice.cutoff": 125_000,
            "adapt.start": 15_000, "adapt.iterations": 25, "devices": 1}),
        "usar10": EnvBudget(500_000, 3_000_000, overrides={
            "advice.ads": 1.25e-6, "advice.cutoff": 400_000, "adapt.window": 10_000,
            "adapt.iterations": 40}),
    })

# The paper's budgets (SPEC.md), with the presets' schedules as they are.
PAPER = Scale(
    episodes=1000, seeds=5, sweep_episodes=1000,
    envs={
        "navigation": EnvBudget(300_000),
        "usar": EnvBudget(7_000_000, 7_000_000),
        "pacman": EnvBudget(1_000_000, 1_000_000),
        "skiing": EnvBudget(3_000_000, 3_000_000),
        "usar10": EnvBudget(3_000_000, 7_000_000),
    })

SCALES: dict[str, Scale] = {"cpu": CPU, "cpu-long": CPU_LONG, "paper": PAPER}
