import dataclasses

import pytest

import envs
from remap_jax.config import (
    BASELINE_METHODS,
    BODIES,
    FAST_ENV_STEPS,
    PRESETS,
    ConfigError,
    CurriculumConfig,
    DeployConfig,
    DPMMConfig,
    ParallelConfig,
    SACConfig,
    SimplifiedConfig,
    TaskConfig,
    baseline_preset,
    env_config,
    get_preset,
    low_level_preset,
    meta_preset,
    sac_run_preset,
    to_dict,
    validate,
    validate_sac_split,
)


@pytest.mark.parametrize("preset", PRESETS)
def test_presets_validate(preset):
    cfg = get_preset(preset)
    assert cfg.preset == preset
    for agent in cfg.agents:
        validate(low_level_preset(preset, agent))
    d = to_dict(cfg)
    assert d["meta"]["context_len"] == cfg.meta.context_len


def _raises(field: str, fn):
    with pytest.raises(ConfigError) as e:
        fn()
    assert e.value.field_name == field
    assert field in str(e.value) and "allowed" in str(e.value)
    return e.value


def test_unknown_env_name():
    err = _raises("env.name", lambda: envs.make("humanoid"))
    assert "halfcheetah" in err.allowed


def test_unknown_env_override():
    _raises("env.horizn", lambda: env_config("hopper", horizn=3))


@pytest.mark.parametrize("horizon", [0, -5])
def test_non_positive_horizon(horizon):
    _raises("env.horizon", lambda: envs.make("simplified", horizon=horizon))


def test_context_longer_than_horizon():
    cfg = dataclasses.replace(meta_preset("smoke"), context_len=64)
    err = _raises("meta.context_len", lambda: validate(cfg))
    assert "horizon=32" in str(err)


def test_empty_target_range():
    _raises("env.tasks.velocity_forward", lambda: envs.make("simplified", tasks=TaskConfig(velocity_forward=(3.0, 3.0))))


def test_disabled_all_tasks_and_unknown_task():
    _raises("env.tasks.enabled", lambda: envs.make("simplified", tasks=TaskConfig(enabled=())))
    _raises("env.tasks.enabled", lambda: envs.make("simplified", tasks=TaskConfig(enabled=("jump",))))


def test_speed_scale_range():
    for bad in ((0.0, 1.0), (2.0, 1.0), (0.5, float("inf"))):
        _raises("env.simplified.speed_scale", lambda b=bad: envs.make("simplified", simplified=SimplifiedConfig(speed_scale=b)))


def test_abstract_state_choice():
    _raises("env.abstract_state", lambda: envs.make("ant", abstract_state="head"))


def test_batch_not_divisible_by_shards():
    four = ParallelConfig(data_shards=4)
    _raises("sac.num_envs", lambda: validate_sac_split(SACConfig(num_envs=6, batch_size=8, replay_size=1024), four))
    _raises("sac.batch_size", lambda: validate_sac_split(SACConfig(num_envs=8, batch_size=6, replay_size=1024), four))
    # every stage that shards checks its SAC sizes (and the meta stage its own batches) against its parallel config
    three = ParallelConfig(data_shards=3)
    err = _raises("sac.num_envs", lambda: validate(dataclasses.replace(sac_run_preset("smoke", "simplified"), parallel=three)))
    assert "a multiple of parallel.data_shards=3" in str(err)
    _raises("low_level.sac.num_envs", lambda: validate(dataclasses.replace(low_level_preset("smoke", "hopper"), parallel=three)))
    err = _raises("meta.sac.num_envs", lambda: validate(dataclasses.replace(meta_preset("smoke"), parallel=three)))
    assert "a multiple of meta.parallel.data_shards=3" in str(err)
    _raises("meta.rec_batch_size", lambda: validate(dataclasses.replace(meta_preset("smoke"), rec_batch_size=30, parallel=four)))
    _raises("meta.latent_buffer_size", lambda: validate(dataclasses.replace(meta_preset("smoke"), latent_buffer_size=66, parallel=four)))
    _raises("parallel.data_shards", lambda: validate(ParallelConfig(data_shards=0)))
    gpu = ParallelConfig(placement="gpu")
    _raises("meta.parallel.placement", lambda: validate(dataclasses.replace(meta_preset("smoke"), parallel=gpu)))


def test_unknown_std_head():
    _raises("sac.std_head", lambda: validate(SACConfig(std_head="exp")))


def test_buffer_not_divisible_by_memovb_batches():
    cfg = dataclasses.replace(meta_preset("smoke"), latent_buffer_size=63)
    _raises("meta.latent_buffer_size", lambda: validate(cfg))


def test_dpmm_bounds():
    _raises("dpmm.k_max", lambda: validate(DPMMConfig(k_max=0)))
    _raises("dpmm.prior", lambda: validate(DPMMConfig(prior="beta")))
    _raises("dpmm.birth_components", lambda: validate(DPMMConfig(k_max=4, birth_components=0)))
    _raises("dpmm.gmm_k", lambda: validate(DPMMConfig(k_max=4, gmm_k=5)))
    _raises("dpmm.sF", lambda: validate(DPMMConfig(sF=0.0)))


def test_curriculum_schedules():
    _raises("curriculum.horizons", lambda: validate(CurriculumConfig(horizons=(500, 300), horizon_epochs=(10,))))
    _raises("curriculum.horizon_epochs", lambda: validate(CurriculumConfig(horizons=(300, 500), horizon_epochs=())))
    _raises("curriculum.perf_switch_prob", lambda: validate(CurriculumConfig(perf_switch_prob=1.5)))


def test_deploy_choices():
    _raises("deploy.target_source", lambda: validate(DeployConfig(target_source="guess")))
    _raises("deploy.channel_source", lambda: validate(DeployConfig(channel_source="label")))


def test_replay_smaller_than_batch():
    _raises("sac.replay_size", lambda: validate(SACConfig(batch_size=512, replay_size=256, num_envs=16)))


def test_unknown_preset_and_agent():
    _raises("preset", lambda: get_preset("huge"))
    _raises("agent", lambda: low_level_preset("cpu", "simplified"))


@pytest.mark.parametrize("budget", [-1, 2**31, 4 * (8 + 1) - 1])  # the last: below the smoke prefill and one step
def test_low_level_env_step_budget_out_of_range(budget):
    cfg = dataclasses.replace(low_level_preset("smoke", "hopper"), max_env_steps=budget)
    _raises("low_level.max_env_steps", lambda: validate(cfg))


def test_low_level_budget_covers_the_one_prefill_step_of_a_zero_prefill():
    cfg = low_level_preset("smoke", "hopper")  # 4 envs
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, prefill_steps=0), max_env_steps=4)
    _raises("low_level.max_env_steps", lambda: validate(cfg))  # the prefill still runs one step
    validate(dataclasses.replace(cfg, max_env_steps=8))


def test_low_level_training_ends_at_epochs_or_budget():
    import numpy as np

    from remap_jax.low_level import training_done

    cfg = low_level_preset("smoke", "hopper")  # epochs 2, no budget
    assert [training_done(cfg, e, 10**9) for e in (1, 2)] == [False, True]
    cfg = dataclasses.replace(cfg, max_env_steps=100)
    done = training_done(cfg, np.array([0, 0, 1, 2]), np.array([99, 100, 5, 0]))
    assert done.tolist() == [False, True, False, True]


def test_paper_budgets_are_the_paper_env_steps_per_body():
    from remap_jax.config import PAPER_ENV_STEPS, paper_budget, pipeline_low_level

    assert paper_budget(low_level_preset("paper", "hopper")).max_env_steps == 5_520_000
    assert paper_budget(low_level_preset("smoke", "ant")).max_env_steps == 3_300_000
    _raises("max_env_steps", lambda: paper_budget(dataclasses.replace(low_level_preset("smoke", "ant"), max_env_steps=10)))
    cfg = dataclasses.replace(get_preset("smoke", ("hopper", "walker2d", "ant")), paper_budgets=True)
    validate(cfg)
    assert {a: pipeline_low_level(cfg, a).max_env_steps for a in cfg.agents} == {a: int(PAPER_ENV_STEPS[a]) for a in cfg.agents}
    both = dataclasses.replace(cfg, low_level=dataclasses.replace(cfg.low_level, max_env_steps=100))
    _raises("low_level.max_env_steps", lambda: validate(both))


def test_unknown_x_observation_and_controller_x():
    _raises("low_level.x_observation", lambda: validate(dataclasses.replace(low_level_preset("smoke", "hopper"), x_observation="none")))
    _raises("deploy.controller_x", lambda: validate(DeployConfig(controller_x="relative")))


@pytest.mark.parametrize("method", BASELINE_METHODS)
def test_fast_baselines_spend_a_fast_controllers_env_steps_with_its_learner(method):
    """At ``fast`` every baseline, on every body, runs 1024 envs for a `fast` controller's
    10,240,000 env steps (PEARL, CEMRL and MELTS also their 16 prefill steps of 1024 envs) in 20
    chunks; the SAC methods learn with the controllers' learner at 2 updates a vectorized step
    (20,000 updates of batch 4096), the latent ones refit their prior 40 times; the deterministic
    evaluation runs after every fifth chunk."""
    for body in BODIES:
        cfg = validate(baseline_preset("fast", method, body))
        assert cfg.method == method and cfg.total_steps // cfg.chunk_steps == 20
        assert [c for c in range(20) if (c + 1) % cfg.eval_every == 0] == [4, 9, 14, 19]  # evaluated after 4 of the 20 chunks
        if method == "rl2":
            assert cfg.rl2.num_envs * cfg.total_steps == FAST_ENV_STEPS == 10_240_000
            assert cfg.chunk_steps % cfg.rl2.rollout_len == 0
            continue
        own = cfg.pearl if method == "pearl" else getattr(cfg, method)
        assert own.sac == dataclasses.replace(low_level_preset("fast", body).sac, grad_updates_per_step=2)
        assert own.sac.num_envs * (cfg.total_steps + own.sac.prefill_steps) == 10_240_000 + 16 * 1024
        assert cfg.total_steps * own.sac.grad_updates_per_step == 20_000 and own.sac.batch_size == 4096
        if method != "pearl":
            assert cfg.total_steps // own.refit_every == 40
            assert own.dpmm.prior == ("gmm" if method == "cemrl" else "dpmm") and (method == "melts" or own.dpmm.gmm_k == 4)
