"""The named configs of every stage: ``smoke``, ``cpu``, ``paper`` and ``fast`` (what each is
for: :data:`PRESET_DOCS`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from envs.config import BODIES, ConfigError, _one_of, env_config
from remap_jax.config.baselines import BASELINE_METHODS, BaselineRunConfig, PearlConfig, RL2Config, cemrl_config, melts_config
from remap_jax.config.common import PAPER_ENV_STEPS, PRESETS
from remap_jax.config.deploy import LEAKS, PROTOCOLS, DeployConfig
from remap_jax.config.low_level import (
    AUTHORS_GOAL_NEAR_BONUS,
    AUTHORS_VELOCITY_NEAR_BONUS,
    LOW_LEVEL_BROADCAST,
    CurriculumConfig,
    LowLevelConfig,
    LowLevelGroupConfig,
)
from remap_jax.config.meta import DPMMConfig, MetaConfig
from remap_jax.config.pipeline import PipelineConfig
from remap_jax.config.runs import MetaSweepConfig, SACRunConfig, SweepConfig
from remap_jax.config.sac import SACConfig
from remap_jax.config.validation import validate


def protocol_config(cfg: DeployConfig, protocol: str, leaks: Sequence[str] | None = None) -> DeployConfig:
    """``cfg`` under a deployment protocol: ``authors`` with ``leaks`` (default: all of
    :data:`LEAKS`), ``strict`` with the inferred target, ``paper_text`` as it is; validated."""
    _one_of("protocol", protocol, PROTOCOLS)
    if leaks is not None and protocol != "authors":
        raise ConfigError("leaks", tuple(leaks), f"only with protocol 'authors', not {protocol!r}")
    chosen = tuple(LEAKS if leaks is None else leaks) if protocol == "authors" else ()
    extra = {"target_source": "inferred", "channel_source": "model"} if protocol == "strict" else {}
    return validate(dataclasses.replace(cfg, protocol=protocol, leaks=chosen, **extra))


# Per-body low-level schedules from the authors' code (SPEC section 7); epochs of 20 rollouts.
_BODY_CURRICULA = {
    "halfcheetah": CurriculumConfig(
        horizons=(1000,), horizon_epochs=(), vel_half_until=200, switches=(0, 2, 3, 6), switch_epochs=(100, 200, 300)
    ),
    "walker2d": CurriculumConfig(
        horizons=(300, 500, 700), horizon_epochs=(350, 700), vel_half_until=200, switches=(0, 2, 4), switch_epochs=(250, 400)
    ),
    "ant": CurriculumConfig(
        horizons=(200, 250, 350, 500),
        horizon_epochs=(150, 400, 800),
        vel_half_until=200,
        switches=(0, 1, 2),
        switch_epochs=(450, 800),
        wide_reset_from=1200,
    ),
    "hopper": CurriculumConfig(
        horizons=(300, 500, 700), horizon_epochs=(350, 700), vel_half_until=200, switches=(0, 2, 4), switch_epochs=(250, 400)
    ),
}
_BODY_EPOCHS = {"halfcheetah": 300, "ant": 1500, "walker2d": 3000, "hopper": 3000}
# the `fast` preset: finished episodes per curriculum epoch, so that with 1024 envs each body
# reaches its last curriculum stage (HalfCheetah epoch 300, Hopper and Walker2d 700, Ant 1200)
# after about 2,400 vectorized steps, some 40% of a 12-minute GPU run at an estimated 100 ms per
# step of the four bodies x 2 seeds (episode lengths estimated from the paper-preset runs)
_FAST_ROLLOUTS = {"halfcheetah": 8, "ant": 7, "walker2d": 14, "hopper": 14}
FAST_ENV_STEPS = 10_240_000  # the `fast` preset's env-step budget per controller (10k steps of 1024 envs)
# the `fast` recipe's learner (docs/choices.md "The fast recipe"): 1024 envs, batch 4096, 16
# updates per vectorized step, LayerNorm critics of 3 x 512, delayed actor updates
FAST_SAC = SACConfig(
    hidden=(256, 256, 256),
    critic_hidden=(512, 512, 512),
    critic_layer_norm=True,
    num_envs=1024,
    batch_size=4096,
    replay_size=1_024_000,
    prefill_steps=16,
    grad_updates_per_step=16,
    policy_delay=2,
    normalize_observations=True,
    # a channel's first command, normalised by the std of a dimension that was 0 until then,
    # came out about 1e6 and sent a small learner's critic target to NaN (docs/benchmarks.md,
    # "The NaN of an unused channel")
    obs_clip=10.0,
    flat_optimizer=True,
    stacked_critics=True,
)
# the baselines' `fast` preset: that learner with 2 updates per vectorized step (each of PEARL's,
# CEMRL's and MELTS's also steps its encoder over a context of every row of the batch)
FAST_BASELINE_UPDATES = 2
CPU_LOW_LEVEL_ENV_STEPS = 300_000  # the `cpu` preset's env steps per body controller
# the smoke, cpu and paper presets' view of x (fast: "relative"): hidden on velocity channels,
# where a running body's x leaves the range seen in training and an "absolute" controller stops
# (docs/results/x-out-of-range-why-the-halfcheetah-controller-stops.md)
PRESET_X_OBSERVATION = "hidden_on_velocity"


def low_level_preset(preset: str, agent: str) -> LowLevelConfig:
    """Per-body low-level config for a preset."""
    _one_of("preset", preset, PRESETS)
    _one_of("agent", agent, BODIES)
    cur = _BODY_CURRICULA[agent]
    if preset == "paper":
        return LowLevelConfig(
            env=env_config(agent, horizon=max(cur.horizons)),
            epochs=_BODY_EPOCHS[agent],
            rollouts_per_epoch=20,
            # 256 envs x 256 updates of batch 256 per vectorized step: one update per env step,
            # the authors' update-to-data ratio.  Fewer updates learned far slower per env step,
            # also with a wider batch (1/16 at batch 256 and 1/4 at batch 1024, the earlier
            # values of this preset: docs/results/update-to-data-study-halfcheetah-cpu.md); at this
            # ratio the updates, not the MJX step, set the GPU time (docs/choices.md)
            sac=SACConfig(
                hidden=(300, 300, 300, 300),
                num_envs=256,
                batch_size=256,
                replay_size=1_024_000,
                prefill_steps=100,
                grad_updates_per_step=256,
                flat_optimizer=True,
                # 1.25x the updates/s of separate critics on an H100 (docs/benchmarks.md, "Stacked
                # critics"); a controller saved with separate critics goes on from its save
                # with --sac.no-stacked-critics
                stacked_critics=True,
            ),
            curriculum=cur,
            stagger_starts=True,
            x_observation=PRESET_X_OBSERVATION,
        )
    if preset == "fast":
        # thousands of envs, big batches, few updates per vectorized step (FastTD3 / FastSAC,
        # docs/choices.md "The fast recipe"): on a GPU an MJX step of 1024 envs costs about what
        # one of 128 does, and an update of batch 4096 about what one of 256 does, so the
        # sequential updates, not the env steps, are what a GPU minute buys.  The env-step
        # budget ends training; the curriculum runs its stages within its first third
        return LowLevelConfig(
            env=env_config(agent, horizon=max(cur.horizons)),
            epochs=1_000_000,
            rollouts_per_epoch=_FAST_ROLLOUTS[agent],
            max_env_steps=FAST_ENV_STEPS,
            chunk_steps=100,
            checkpoint_every=1_000,
            sac=FAST_SAC,
            curriculum=cur,
            stagger_starts=True,
            # x seen as x - m on goal channels (0 on velocity ones), and the speed toward the goal
            # paid: with both, Walker2d from scratch reached goals of 5-7 m that it stood off
            # with the near bonuses alone (docs/choices.md "Reward default")
            x_observation="relative",
            goal_progress=0.5,
            goal_progress_cap=1.5,
            reward="relative",  # the authors' form, measured against squared: docs/choices.md "Reward default"
            # beside the relative reward's -1..0 a step, a bonus of 10 made Hopper, Walker2d and Ant
            # stand; at 2 they walk on velocity commands (docs/choices.md "Reward default")
            healthy_bonus=2.0,
            # with them Hopper, Walker2d and Ant reach goals of 2-5 m that they stood off before
            # (docs/choices.md "Reward default")
            goal_near_bonus=AUTHORS_GOAL_NEAR_BONUS,
            velocity_near_bonus=AUTHORS_VELOCITY_NEAR_BONUS,
        )
    # small runs: short horizons, scaled schedules
    scale = 0.01 if preset == "smoke" else 0.1
    horizons = (16, 32) if preset == "smoke" else tuple(max(50, h // 5) for h in cur.horizons)
    horizons = tuple(sorted(set(horizons)))
    small = CurriculumConfig(
        horizons=horizons,
        horizon_epochs=tuple(range(1, len(horizons))),
        vel_half_until=max(1, int(cur.vel_half_until * scale)),
        switches=(0, 1, 2),
        switch_epochs=(1, 2),
        wide_reset_from=-1 if cur.wide_reset_from < 0 else max(1, int(cur.wide_reset_from * scale)),
    )
    if preset == "smoke":
        return LowLevelConfig(
            env=env_config(agent, horizon=max(horizons)),
            epochs=2,
            rollouts_per_epoch=4,
            chunk_steps=10,
            checkpoint_every=1,
            sac=SACConfig(hidden=(32, 32), num_envs=4, batch_size=32, replay_size=1024, prefill_steps=8, grad_updates_per_step=1),
            curriculum=small,
            x_observation=PRESET_X_OBSERVATION,
        )
    return LowLevelConfig(
        env=env_config(agent, horizon=max(horizons)),
        # an env-step budget ends every body's training (the epochs are a bound it reaches
        # first): counted in epochs of 4 finished episodes, bodies that fall in 13-36 steps were
        # done after about 20k env steps and 1,000 updates, and did not learn
        # (docs/results/the-pipeline-on-hopper-walker2d-and-ant-cpu-preset.md); 300k is where a
        # Hopper learned to stay up
        epochs=100_000,
        max_env_steps=CPU_LOW_LEVEL_ENV_STEPS,
        rollouts_per_epoch=4,
        sac=SACConfig(hidden=(128, 128), num_envs=16, batch_size=256, replay_size=100_000, prefill_steps=50, grad_updates_per_step=1),
        curriculum=small,
        x_observation=PRESET_X_OBSERVATION,
    )


def shared_low_level(preset: str, agent: str, source: LowLevelConfig) -> LowLevelConfig:
    """``agent``'s preset with ``source``'s shared and broadcast fields (:data:`LOW_LEVEL_BROADCAST`)."""
    return validate(dataclasses.replace(low_level_preset(preset, agent), **{n: getattr(source, n) for n in LOW_LEVEL_BROADCAST}))


def paper_budget(cfg: LowLevelConfig) -> LowLevelConfig:
    """``cfg`` with the paper's env steps for its body as the env-step budget
    (:data:`PAPER_ENV_STEPS`; a body then stops there or at its epochs, whichever comes first)."""
    if cfg.max_env_steps:
        raise ConfigError(
            "max_env_steps", cfg.max_env_steps, "0 with the paper's budget (it sets the budget; --max-env-steps 0 clears a preset's)"
        )
    return validate(dataclasses.replace(cfg, max_env_steps=int(PAPER_ENV_STEPS[cfg.env.name])))


def pipeline_low_level(cfg: PipelineConfig, agent: str) -> LowLevelConfig:
    """The controller config the pipeline trains ``agent`` with: :func:`shared_low_level` from
    ``cfg.low_level``; the first agent's is ``cfg.low_level`` itself; with ``paper_budgets``
    the paper's env steps for the body as its budget."""
    low = cfg.low_level if agent == cfg.agents[0] else shared_low_level(cfg.preset, agent, cfg.low_level)
    return paper_budget(low) if cfg.paper_budgets else low


def low_level_group_preset(preset: str, agents: Sequence[str]) -> LowLevelGroupConfig:
    """The bodies' own presets side by side (every preset gives all bodies the same SAC settings)."""
    return LowLevelGroupConfig(tuple(low_level_preset(preset, a) for a in agents))


# The meta presets' Normal-Gamma prior on the latents: component variances near 4x the latent
# buffer's (standardised) variance, with the weight of 10 pseudo-observations (why: docs/choices.md,
# numbers: docs/results/dpmm-prior-strength-cpu-preset.md).
META_DPMM_PRIOR = {"a0": 10.0, "sF": 4.0}


def meta_preset(preset: str) -> MetaConfig:
    _one_of("preset", preset, PRESETS)
    if preset in ("paper", "fast"):
        return MetaConfig(
            sac=SACConfig(
                hidden=(256, 256),
                num_envs=80,
                batch_size=512,
                replay_size=1_000_000,
                prefill_steps=200,
                grad_updates_per_step=1,
                prefill_policy="initial",
            ),
            dpmm=DPMMConfig(k_max=16, num_batches=4, passes=2, birth_components=4, **META_DPMM_PRIOR),
        )
    if preset == "smoke":
        return MetaConfig(
            env=env_config("simplified", horizon=32),
            context_len=8,
            gru_hidden=8,
            decoder_hidden=16,
            epochs=2,
            trajectories_per_epoch=4,
            rec_steps_per_epoch=2,
            rec_batch_size=32,
            latent_buffer_size=64,
            epochs_per_chunk=1,
            eval_rounds=1,
            sac=SACConfig(hidden=(32, 32), num_envs=4, batch_size=32, replay_size=512, prefill_steps=8, prefill_policy="initial"),
            dpmm=DPMMConfig(k_max=8, num_batches=2, passes=1, birth_components=2, **META_DPMM_PRIOR),
        )
    return MetaConfig(
        epochs=300,  # about 16 minutes on 2 CPU cores
        trajectories_per_epoch=32,
        rec_steps_per_epoch=32,
        rec_batch_size=512,
        latent_buffer_size=2048,
        sac=SACConfig(hidden=(128, 128), num_envs=32, batch_size=256, replay_size=200_000, prefill_steps=50, prefill_policy="initial"),
        dpmm=DPMMConfig(k_max=12, num_batches=4, passes=2, birth_components=4, **META_DPMM_PRIOR),
    )


def deploy_preset(preset: str) -> DeployConfig:
    _one_of("preset", preset, PRESETS)
    if preset == "smoke":
        return DeployConfig(
            episodes_per_task=2, high_level_steps=8, max_stride=4, seeds=2, adaptation_episodes=2, stride_batch=8, stride_hidden=(8,)
        )
    if preset == "cpu":
        return DeployConfig(episodes_per_task=10, high_level_steps=100, seeds=5, adaptation_episodes=10)
    return DeployConfig()  # paper and fast


# the pipeline's `cpu` deployment size, the README's main command: each body's deployment in
# about 3 minutes on a 2-core CPU, most of it compiling; `pipeline.py --study` deploys at
# deploy_preset("cpu")'s 5 seeds x 10 episodes per task
QUICK_DEPLOY: dict[str, int] = {"seeds": 2, "episodes_per_task": 4, "adaptation_episodes": 4}


def get_preset(preset: str, agents: tuple[str, ...] = BODIES, study: bool = False) -> PipelineConfig:
    """The named pipeline preset; the low-level config is that of ``agents[0]``.  ``cpu``
    deploys at :data:`QUICK_DEPLOY`'s size unless ``study``."""
    _one_of("preset", preset, PRESETS)
    deploy = deploy_preset(preset)
    cfg = PipelineConfig(
        preset=preset,
        agents=tuple(agents),
        meta=meta_preset(preset),
        low_level=low_level_preset(preset, agents[0]) if agents else LowLevelConfig(),
        deploy=dataclasses.replace(deploy, **QUICK_DEPLOY) if preset == "cpu" and not study else deploy,
    )
    return validate(cfg)


def sac_run_preset(name: str, env: str, reward: str = "task") -> SACRunConfig:
    """``sac_train.py``'s config for a preset on env ``env``."""
    _one_of("preset", name, PRESETS)
    horizon = {"smoke": 16, "cpu": 100}.get(name)
    ecfg = env_config(env, reward=reward) if horizon is None else env_config(env, horizon=horizon, reward=reward)
    if name == "smoke":
        return SACRunConfig(
            ecfg, SACConfig(hidden=(32, 32), num_envs=4, batch_size=32, replay_size=1024, prefill_steps=8), total_steps=20, chunk_steps=10
        )
    if name == "cpu":
        return SACRunConfig(
            ecfg,
            SACConfig(hidden=(64, 64), num_envs=16, batch_size=256, replay_size=64_000, prefill_steps=50),
            total_steps=4000,
            chunk_steps=500,
        )
    return SACRunConfig(
        ecfg,
        SACConfig(hidden=(256, 256), num_envs=128, batch_size=512, replay_size=1_024_000, prefill_steps=100, grad_updates_per_step=8),
        50_000,
        1000,
    )


def baseline_preset(name: str, method: str, env: str) -> BaselineRunConfig:
    """``baseline_train.py``'s config for a preset, a method and a body (or the simplified
    agent): the env and learner of :func:`sac_run_preset` at ``smoke`` and ``cpu``; at ``paper``
    PEARL's own settings (three hidden layers of 300, batch 256, a latent of 5) on 128 envs, RL2
    on 1024 envs (a GRU of 256, PPO over rollouts of 50 steps); CEMRL and MELTS with the task
    inference of :func:`meta_preset` and the learner of :func:`sac_run_preset`, the prior refitted
    every 100 env steps (10 at ``smoke``).  ``fast``: every method on 1024 envs for
    :data:`FAST_ENV_STEPS` (a `fast` controller's budget; PEARL, CEMRL and MELTS also spend
    :data:`FAST_SAC`'s prefill), the SAC methods with :data:`FAST_SAC` at
    :data:`FAST_BASELINE_UPDATES` updates per vectorized step, the prior refitted every 250
    steps.  Past ``cpu``, the deterministic evaluation (a horizon's episode on every env, twice
    a chunk's steps at ``fast``) runs after every fifth chunk and the last.
    Scored at :func:`deploy_preset`'s size."""
    _one_of("method", method, BASELINE_METHODS)
    base = sac_run_preset(name, env)
    fast = dataclasses.replace(FAST_SAC, grad_updates_per_step=FAST_BASELINE_UPDATES)
    sac, ctx = {
        "smoke": (base.sac, dict(latent_dim=2, context_len=8, encoder_hidden=(32,))),
        "cpu": (base.sac, dict(latent_dim=5, context_len=32, encoder_hidden=(64, 64))),
        "fast": (fast, dict(latent_dim=5, context_len=32)),
    }.get(name, (dataclasses.replace(base.sac, hidden=(300, 300, 300), batch_size=256), dict(latent_dim=5, context_len=32)))
    rl2 = {
        "smoke": RL2Config(base.env, num_envs=4, hidden=16, head_hidden=(16,), rollout_len=10, epochs=1, minibatches=2),
        "cpu": RL2Config(base.env, num_envs=16, hidden=64, head_hidden=(64,), rollout_len=100, minibatches=2),
    }.get(name, RL2Config(base.env, num_envs=1024, rollout_len=50, minibatches=8))
    total, chunk = (FAST_ENV_STEPS // FAST_SAC.num_envs, 500) if name == "fast" else (base.total_steps, base.chunk_steps)
    meta = meta_preset(name)  # CEMRL and MELTS: the meta stage's task inference at this preset, the body's SAC
    latent = dict(sac=fast if name == "fast" else base.sac, context_len=min(meta.context_len, base.env.horizon), latent_dim=meta.latent_dim,
                  gru_hidden=meta.gru_hidden, decoder_hidden=meta.decoder_hidden, latent_buffer_size=meta.latent_buffer_size, dpmm=meta.dpmm,
                  refit_every={"smoke": 10, "fast": 250}.get(name, 100))  # fmt: skip
    return BaselineRunConfig(PearlConfig(base.env, sac, **ctx), rl2, total, chunk, deploy_preset(name), method=method,
                             eval_every=1 if name in ("smoke", "cpu") else 5,
                             cemrl=cemrl_config(base.env, **latent), melts=melts_config(base.env, **latent))  # fmt: skip


def sweep_preset(name: str, env: str) -> SweepConfig:
    """``sweep.py``'s config: :func:`sac_run_preset`'s env and learner, rounds by preset."""
    base = sac_run_preset(name, env)
    rounds, steps = {"smoke": (2, 10), "cpu": (4, 500)}.get(name, (10, 5000))
    return SweepConfig(base.env, base.sac, rounds=rounds, steps_per_round=steps)


def meta_sweep_preset(name: str) -> MetaSweepConfig:
    return MetaSweepConfig(meta_preset(name))
