"""The per-env presets: the paper's and the authors' numbers (SPEC.md) as `RunConfig`s.

`preset(env)` is what `artjax train --env ENV` starts from; `--config FILE` and flags
override it field by field.
"""

from __future__ import annotations

from dataclasses import replace

from artjax.config import (
    AdaptConfig,
    AdviceConfig,
    ConfigError,
    DistillConfig,
    IAAConfig,
    NetworkConfig,
    PPOConfig,
    RewardModelConfig,
    RunConfig,
    override,
)

PRESET_ENVS = ("navigation", "usar", "usar10", "pacman", "skiing")


def preset(env: str) -> RunConfig:
    """The settings SPEC.md gives for an env (unknown envs: a ConfigError listing them)."""
    nav_ppo = PPOConfig(
        lr=1e-3, gae_lambda=0.8, num_envs=16, rollout_length=32, minibatch_size=256,
        num_epochs=3, entropy_coef=0.01, network=NetworkConfig(kind="objects", hidden=(64, 64)),
    )
    # USAR's network: `objects` 32x32, the cheapest that learns its target task (past 0.9
    # mean return over 5 seeds by 4M steps; benchmarks/RESULTS.md, "PPO").
    usar_ppo = PPOConfig(
        lr=2e-3, gae_lambda=0.8, num_envs=64, rollout_length=128, minibatch_size=256,
        num_epochs=4, entropy_coef=0.01, network=NetworkConfig(kind="objects", hidden=(32, 32)),
    )
    presets = {
        "navigation": RunConfig(
            env="navigation",
            total_steps=300_000,
            ppo=nav_ppo,
            advice=AdviceConfig(burn_in=0, iftp=0.8, decay="adr", adr=0.999997, cutoff=300_000),
            adapt=AdaptConfig(
                start=40_000, window=3_000, every=4_000, iterations=500,
                teacher_ppo=replace(nav_ppo, lr=1e-4, entropy_coef=0.012),
            ),
            reward_model=RewardModelConfig(teacher_steps=20_480, buffer_size=65_536),
        ),
        "usar": RunConfig(
            env="usar",
            total_steps=3_000_000,
            ppo=usar_ppo,
            advice=AdviceConfig(
                burn_in=100_000, initial_rate=0.0, iftp=1.0, decay="adr", adr=0.9999985,
                cutoff=1_200_000,
            ),
            adapt=AdaptConfig(
                start=100_000, window=30_000, every=5_000, iterations=150,
                teacher_ppo=replace(usar_ppo, lr=1.5e-3),
            ),
            reward_model=RewardModelConfig(teacher_steps=65_536, buffer_size=131_072),
        ),
    }
    # USAR 10 rubble uses the 64x64 `objects` MLP: the narrower USAR network is not
    # checked on it.
    usar10_ppo = replace(usar_ppo, lr_schedule=((0, 2e-3), (3_000_000, 1e-4)),
                         network=NetworkConfig(kind="objects", hidden=(64, 64)))
    presets["usar10"] = replace(
        presets["usar"], env="usar10", task="rubble_0.5", teacher_task="teacher",
        ppo=usar10_ppo,
        advice=AdviceConfig(burn_in=0, iftp=0.5, decay="ads", ads=5e-7, cutoff=1_000_000),
        adapt=replace(presets["usar"].adapt,
                      teacher_ppo=replace(usar_ppo, lr=1.5e-3, network=usar10_ppo.network)),
    )
    # Pacman (SPEC.md, the code's values where paper and code differ): 24 binary features,
    # a 64x64 MLP; batch 1000 = 10 envs x 100 steps, minibatch 100, 10 epochs.
    pacman_ppo = PPOConfig(
        lr=1e-3, lr_schedule=((0, 1e-3), (200_000, 5e-5), (500_000, 1e-6)), gae_lambda=0.7,
        entropy_coef=0.012, entropy_schedule=((0, 0.012), (500_000, 0.006)), num_envs=10,
        rollout_length=100, minibatch_size=100, num_epochs=10,
        network=NetworkConfig(kind="mlp", hidden=(64, 64)),
    )
    presets["pacman"] = RunConfig(
        env="pacman", total_steps=1_000_000, ppo=pacman_ppo,
        advice=AdviceConfig(burn_in=0, iftp=0.83, decay="adr", adr=0.99996, cutoff=40_000),
        adapt=AdaptConfig(
            start=1_000, window=2_000, every=500, iterations=150,
            teacher_ppo=replace(
                pacman_ppo, lr=6e-4, lr_schedule=((0, 6e-4), (750_000, 5e-5)), gae_lambda=0.8,
                num_envs=50, minibatch_size=500,
            ),
        ),
        reward_model=RewardModelConfig(network="mlp", teacher_steps=20_000, buffer_size=40_000,
                                       scale_targets=True),
        # Baselines in the units of Pacman's returns (hundreds to thousands; USAR's and
        # navigation's are about 1, the defaults' scale).
        distill=DistillConfig(scale=1000.0),
        iaa=IAAConfig(tau=100.0),
    )
    # Skiing (SPEC.md; paper Table 2 and the code): lr 1e-3, lambda 1.0, minibatch 256,
    # 4 epochs, entropy 0.01, an MLP on the 9 RAM features. Batch 4192 = 8 envs x 524 steps,
    # minibatch 262 (16 per epoch): the authors' 4196 (= 4 x 1049) has no divisor near 256,
    # and the nearest batch that does keeps their single adaptation: with ILTF 5000 the
    # trigger fires every 2 updates (t = 8384 k), and k = 12 gives t = 100,608 inside
    # (TTST, TTST + window) = (100k, 105k), as their 4196 gives 100,704; 4096 (8192 k)
    # would skip the window and never adapt. 8 envs: the authors' 2 workers x 4 envs.
    # Advice as the code: p = 1 through the 100k burn-in, then IFTP 1.0 x ADR^(t - BI)
    # until 2M. Teacher PPO in adaptation: lr 5e-4, clip 0.1, entropy 0.005, TTI 500
    # (500 x 4192 = 2.1M teacher steps per adaptation, the table's "about 2.1M").
    ski_ppo = PPOConfig(
        lr=1e-3, gae_lambda=1.0, entropy_coef=0.01, num_envs=8, rollout_length=524,
        minibatch_size=262, num_epochs=4, network=NetworkConfig(kind="mlp", hidden=(64, 64)),
    )
    presets["skiing"] = RunConfig(
        env="skiing", total_steps=3_000_000, ppo=ski_ppo,
        advice=AdviceConfig(initial_rate=1.0, burn_in=100_000, iftp=1.0, decay="adr",
                            adr=0.999999, cutoff=2_000_000),
        adapt=AdaptConfig(
            start=100_000, window=5_000, every=5_000, iterations=500,
            teacher_ppo=replace(ski_ppo, lr=5e-4, clip=0.1, entropy_coef=0.005),
        ),
        # Rewards of 10,000 (source) and 100,000 (target) per gate: fit in units of the
        # targets' RMS. D_S keeps every student sample up to the adaptation (100,608).
        reward_model=RewardModelConfig(network="mlp", teacher_steps=41_920,
                                       buffer_size=131_072, scale_targets=True),
        # Baselines in the units of Skiing's target returns (100,000 per gate, 8 gates).
        distill=DistillConfig(scale=100_000.0),
        iaa=IAAConfig(tau=10_000.0),
    )
    if env not in presets:
        raise ConfigError(f"env: no preset for {env!r}; presets exist for {', '.join(presets)}")
    return presets[env]


# The authors' reward-model recipe per env (SPEC.md, "How the authors' code actually adapts
# the teacher"), as dotted overrides. The gridworlds follow their USAR code: binarised
# targets, the rounding-aware weighted loss (M: +10 wrong, +15 over; E, fit to M - r: +10
# wrong, +10 over, +10 where M - r > 0), the teacher's reward round(M - E), M refit on
# D_T + D_S after each E (100 epochs at 1e-5), M 1000 epochs at 2.5e-4 and E 100 at 1e-4 in
# batches of 4096, and the teacher's own episode limit in adaptation (USAR 250,
# navigation 90). Their D_T: a random policy's steps (10,000 USAR episodes; here as many
# random steps as the preset's teacher steps), the teacher's rewarded steps only, and near
# misses of a third of the rewarded ones. Pacman: ReLU'd heads (M >= 0, E >= 0, reward
# M - E), plain MSE on unscaled rewards, M 300 epochs at 1e-3 on the whole D_T.
_GRID_RECIPE = {
    "reward_model.binarize": True, "reward_model.rounding": "round",
    "reward_model.error_target": "m_minus_r",
    "reward_model.m_loss.wrong": 10.0, "reward_model.m_loss.over": 15.0,
    "reward_model.e_loss.wrong": 10.0, "reward_model.e_loss.over": 10.0,
    "reward_model.e_loss.positive": 10.0,
    "reward_model.epochs": 1000, "reward_model.lr": 2.5e-4,
    "reward_model.e_epochs": 100, "reward_model.e_lr": 1e-4,
    "reward_model.minibatch_size": 4096,
    "reward_model.refit_m": True, "reward_model.refit_epochs": 100,
    "reward_model.refit_lr": 1e-5,
    "reward_model.teacher_samples": "rewarded", "reward_model.near_misses": 1 / 3,
}
RECIPES = {
    "authors": {
        "usar": {**_GRID_RECIPE, "adapt.time_limit": 250,
                 "reward_model.random_steps": 65_536},
        "usar10": {**_GRID_RECIPE, "adapt.time_limit": 250,
                   "reward_model.random_steps": 65_536},
        "navigation": {**_GRID_RECIPE, "adapt.time_limit": 90,
                       "reward_model.random_steps": 20_480},
        "pacman": {
            "reward_model.nonnegative": True, "reward_model.error_target": "m_minus_r",
            "reward_model.scale_targets": False, "reward_model.epochs": 300,
            "reward_model.lr": 1e-3, "reward_model.minibatch_size": 65_536,
        },
    },
}


def with_recipe(cfg: RunConfig, recipe: str) -> RunConfig:
    """`cfg` with a named reward-model recipe's values for its env (`RECIPES`), recorded in
    `reward_model.recipe`; "" leaves it as it is."""
    if not recipe:
        return cfg
    if recipe not in RECIPES:
        raise ConfigError(f"reward_model.recipe: unknown recipe {recipe!r}; known: "
                          f"{', '.join(RECIPES)}")
    if cfg.env not in RECIPES[recipe]:
        raise ConfigError(f"reward_model.recipe: no {recipe!r} recipe for {cfg.env}; it has "
                          f"{', '.join(RECIPES[recipe])}")
    return override(cfg, {**RECIPES[recipe][cfg.env], "reward_model.recipe": recipe})
