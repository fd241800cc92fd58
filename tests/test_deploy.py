"""Deployment: the residual update, the inferred target, stride mapping, eval.json metrics
against numpy, and that only the stride predictor learns (on the cheap simplified body)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks as T
from remap_jax import dpmm
from remap_jax import vae as V
from remap_jax.config import DeployConfig, LowLevelConfig, SACHParams, env_config, meta_preset
from remap_jax.deploy import Modules, episode_tasks, infer_target, make_deploy, residual_magnitude, stride_of, summarize
from remap_jax.meta import MetaModule
from remap_jax.sac.agent import make_agent


def test_residual_update_and_velocity_clip_by_hand():
    m = residual_magnitude(jnp.array([0.0, 2.0, 1.0, 0.0]), jnp.array([8.0, -1.0, 5.0, -9.0]), jnp.array([0.0, 1.0, 1.0, -1.0]),
                           jnp.array([False, False, True, True]), 3.0)  # fmt: skip
    # alpha = (a + 1)/2: 0.5 -> 4; 1 -> -1; 1 -> 5 clipped to 3; 0 -> 0
    np.testing.assert_allclose(m, [4.0, -1.0, 3.0, 0.0])
    np.testing.assert_array_equal(stride_of(jnp.array([[-1.0], [1.0], [0.0]]), 20), [1, 20, 11])  # 1 + round(9.5) = 1 + 10 (half to even)


def test_inferred_target_from_two_rewards():
    """Goal p* = 4: positions 1 then 2 give rewards -3, -2; candidates 2 +- 2 = {4, 0}; only 4 is 3
    away from 1.  One entry only: the channel's direction decides."""
    ctx = jnp.zeros((1, 4, 5))
    ctx = ctx.at[0, -2].set(jnp.array([0.0, 0, -3.0, 1.0, 0])).at[0, -1].set(jnp.array([1.0, 0, -2.0, 2.0, 0]))
    both = jnp.array([[0, 0, 1, 1]], jnp.float32)
    np.testing.assert_allclose(infer_target(ctx, both, jnp.array([T.GOAL_FORWARD]), jnp.array([2.0])), [4.0])
    one = jnp.array([[0, 0, 0, 1]], jnp.float32)
    np.testing.assert_allclose(infer_target(ctx, one, jnp.array([T.GOAL_BACKWARD]), jnp.array([2.0])), [0.0])
    np.testing.assert_allclose(infer_target(ctx, jnp.zeros((1, 4)), jnp.array([T.GOAL_FORWARD]), jnp.array([2.5])), [2.5])
    # velocity channel reads v' (column 4): v = 1 then 2 with v* = -1 -> rewards -2, -3
    vctx = jnp.zeros((1, 4, 5)).at[0, -2].set(jnp.array([0.0, 0, -2.0, 0, 1.0])).at[0, -1].set(jnp.array([0, 1.0, -3.0, 0, 2.0]))
    np.testing.assert_allclose(infer_target(vctx, both, jnp.array([T.VELOCITY_BACKWARD]), jnp.array([2.0])), [-1.0])


def test_summary_matches_direct_numpy():
    rng = np.random.default_rng(0)
    S, E, HL = 3, 8, 12
    task = np.repeat(np.arange(4), 2)
    fell = rng.random((S, E)) > 0.8
    rec = {"sq_error": rng.random((S, E, HL)), "decoded": rng.integers(0, 4, (S, E, HL)),
           "fall_step": np.where(fell, rng.integers(1, 500, (S, E)), -1), "task_id": np.broadcast_to(task, (S, E)),
           "target": rng.random((S, E))}  # fmt: skip
    out = summarize(rec)
    correct = rec["decoded"] == task[None, :, None]
    sq = rec["sq_error"]
    goal = np.stack([sq[s][task < 2].mean(0) for s in range(S)])
    vel = np.stack([sq[s][task >= 2].mean(0) for s in range(S)])
    np.testing.assert_allclose(out["goal_mse_mean"], np.mean([g.mean() for g in goal]))
    np.testing.assert_allclose(out["goal_mse_final"], goal[:, -1].mean())
    np.testing.assert_allclose(out["vel_mse_first10"], vel[:, :10].mean())
    np.testing.assert_allclose(out["vel_mse_final_std"], vel[:, -1].std())
    np.testing.assert_allclose(out["task_accuracy"], correct.mean())
    np.testing.assert_allclose(out["fall_rate"], fell.mean())
    np.testing.assert_allclose(out["fall_step_quartiles"], np.percentile(rec["fall_step"][fell], [25, 50, 75]))
    assert summarize({**rec, "fall_step": np.full((S, E), -1)})["fall_step_quartiles"] is None
    np.testing.assert_allclose(out["per_task"]["velocity_forward"]["mse_per_step"], sq[:, task == 2].reshape(-1, HL).mean(0))
    np.testing.assert_allclose(out["per_task"]["goal_backward"]["mse_std_per_step"], sq[:, task == 1].reshape(-1, HL).std(0))
    np.testing.assert_allclose(out["per_task"]["goal_backward"]["accuracy"], correct[:, task == 1].mean())
    np.testing.assert_allclose(out["per_task"]["velocity_backward"]["accuracy_per_step"], correct[:, task == 3].reshape(-1, HL).mean(0))


def _tiny_modules():
    """Random (untrained) modules and configs with the simplified agent standing in for a body."""
    meta_cfg = meta_preset("smoke")
    low_cfg = dataclasses.replace(LowLevelConfig(), env=env_config("simplified", horizon=64))
    low_cfg = dataclasses.replace(low_cfg, sac=dataclasses.replace(low_cfg.sac, hidden=(8,)))
    key = jax.random.PRNGKey(0)
    vae = V.make_vae(meta_cfg)
    params = vae.init(
        key, jnp.zeros((1, meta_cfg.context_len, 5)), jnp.zeros((1, meta_cfg.context_len)), jnp.zeros((1, 1)), jnp.zeros((1, 2)), key
    )
    prior = dpmm.init(key, meta_cfg.dpmm, jax.random.normal(key, (meta_cfg.latent_buffer_size, meta_cfg.latent_dim)))
    policy = make_agent(2 + meta_cfg.latent_dim, 1, meta_cfg.sac).init(key, SACHParams.default())
    controller = make_agent(2 + 4, 1, low_cfg.sac).init(jax.random.PRNGKey(1), SACHParams.default())
    return meta_cfg, low_cfg, Modules(MetaModule(params, prior, policy), controller)


def test_only_the_stride_predictor_changes_during_adaptation():
    meta_cfg, low_cfg, mods = _tiny_modules()
    dcfg = DeployConfig(
        episodes_per_task=2, high_level_steps=6, max_stride=3, seeds=1, adaptation_episodes=2, stride_batch=4, stride_hidden=(8,)
    )
    prog = make_deploy(meta_cfg, low_cfg, dcfg)
    before = jax.tree_util.tree_map(np.array, mods)
    st0, buf0 = prog.init_stride(jax.random.PRNGKey(2))
    task = episode_tasks(jax.random.PRNGKey(3), low_cfg.env.tasks, dcfg.adaptation_episodes)
    st, buf, rec, steps = jax.jit(lambda m, s, b: prog.run(m, s, b, jax.random.PRNGKey(4), task, True))(mods, st0, buf0)
    for a, b in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(mods), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    changed = [
        not np.array_equal(a, b)
        for a, b in zip(jax.tree_util.tree_leaves(st0.actor_params), jax.tree_util.tree_leaves(st.actor_params), strict=True)
    ]
    assert all(changed) and int(st.grad_steps) > 0
    assert int(buf.size) == 8 * 6  # one predictor transition per finished high-level step
    # every episode ran exactly 6 high-level steps of 1..3 low-level steps each
    strides = np.asarray(rec["stride"])
    assert strides.shape == (8, 6) and strides.min() >= 1 and strides.max() <= 3
    assert int(steps) == strides.sum()
    # the simplified agent cannot fall: no episode has a fall step
    np.testing.assert_array_equal(rec["fall_step"], -1)
    # evaluation: the predictor is frozen
    st_eval, _, _, _ = jax.jit(lambda m, s, b: prog.run(m, s, b, jax.random.PRNGKey(5), task, False))(mods, st, buf)
    for a, b in zip(jax.tree_util.tree_leaves(st), jax.tree_util.tree_leaves(st_eval), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_oracle_channel_is_the_true_task_and_model_channel_is_the_decoders_argmax():
    """``channel_source="oracle"`` records the true task as the channel at every high-level step
    and still scores the decoder's argmax; with ``model`` the channel is the decoder's argmax at
    the decision (``decoded`` is the same class in both sources), checked at the first
    decision, where the context is empty and ``z`` is the encoder's output on it."""
    meta_cfg, low_cfg, mods = _tiny_modules()
    base = DeployConfig(episodes_per_task=2, high_level_steps=4, max_stride=2, seeds=1, adaptation_episodes=2, stride_hidden=(8,))
    task = episode_tasks(jax.random.PRNGKey(3), low_cfg.env.tasks, 2)
    recs = {}
    for source in ("oracle", "model"):
        prog = make_deploy(meta_cfg, low_cfg, dataclasses.replace(base, channel_source=source))
        st, buf = prog.init_stride(jax.random.PRNGKey(2))
        recs[source] = prog.run(mods, st, buf, jax.random.PRNGKey(4), task, False)[2]
    np.testing.assert_array_equal(recs["oracle"]["channel"], np.broadcast_to(np.asarray(task.task_id)[:, None], (8, 4)))
    # the decoder's reading is scored in both sources: at the first decision (same empty context) they agree
    np.testing.assert_array_equal(recs["oracle"]["decoded"][:, 0], recs["model"]["decoded"][:, 0])
    vae = V.make_vae(meta_cfg)
    H, n = meta_cfg.context_len, 8
    z = vae.apply(mods.meta.vae_params, jnp.zeros((n, H, 5)), jnp.zeros((n, H)), method=V.VAE.encode)[0]
    sbar = jnp.zeros((n, 2))  # the simplified agent starts at rest at the origin
    policy = make_agent(2 + meta_cfg.latent_dim, 1, meta_cfg.sac)
    a_high = policy.act_deterministic(mods.meta.policy, jnp.concatenate([sbar, z], -1))
    logits = vae.apply(mods.meta.vae_params, z, a_high, sbar, method=V.VAE.decode)[2]
    np.testing.assert_array_equal(recs["model"]["channel"][:, 0], np.argmax(np.asarray(logits), -1))
    np.testing.assert_array_equal(recs["model"]["decoded"], recs["model"]["channel"])


def test_missing_modules_give_clear_errors(tmp_path):
    import deploy_eval
    import pytest

    from remap_jax.checkpoint import CheckpointCorruptError, CheckpointNotFoundError

    with pytest.raises(CheckpointNotFoundError, match="meta-knowledge module"):
        deploy_eval.load_modules(tmp_path, tmp_path, "halfcheetah")
    (tmp_path / "meta_module").mkdir()
    (tmp_path / "meta_module" / "meta_module.json").write_text("{}")
    with pytest.raises(CheckpointCorruptError, match=r"meta-knowledge module record .*meta_module\.json holds no config"):
        deploy_eval.load_modules(tmp_path, tmp_path, "halfcheetah")
    (tmp_path / "meta_module" / "meta_module.json").write_text('{"config": {}}')
    with pytest.raises(CheckpointNotFoundError, match="controller"):
        deploy_eval.load_modules(tmp_path, tmp_path / "nothing", "halfcheetah")


def test_controller_x_in_deployment_follows_training_or_hides_x_on_velocity():
    from remap_jax.config import ConfigError
    from remap_jax.deploy import controller_x

    absolute, relative = LowLevelConfig(), LowLevelConfig(x_observation="relative")
    assert controller_x(absolute, DeployConfig()) == "absolute" and controller_x(relative, DeployConfig()) == "relative"
    assert controller_x(absolute, DeployConfig(controller_x="hidden_on_velocity")) == "hidden_on_velocity"
    with pytest.raises(ConfigError, match=r"deploy\.controller_x"):  # its goal channels were trained on x - m
        controller_x(relative, DeployConfig(controller_x="hidden_on_velocity"))
