"""Deployment: the residual update, the inferred target, stride mapping, eval.json metrics
against numpy, that only the stride predictor learns (on the cheap simplified body), and the
deployment protocols (``DeployConfig.protocol`` / ``leaks``): each switch changes what it names
and nothing else, by hand and on random modules with the simplified agent as the body."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks as T
from remap_jax import dpmm
from remap_jax import vae as V
from remap_jax.config import LEAKS, ConfigError, DeployConfig, LowLevelConfig, env_config, meta_preset, protocol_config, validate
from remap_jax.deploy import (
    FINETUNED_LAYERS,
    Modules,
    episode_tasks,
    goal_lock_step,
    hysteresis_step,
    infer_target,
    make_deploy,
    residual_magnitude,
    stride_of,
    summarize,
)
from remap_jax.hparams import SACHParams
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


def test_inferred_target_under_the_relative_reward():
    """Relative reward (floor 1): goal 5, positions 2 then 3 give rewards -3/5, -2/5.  The newest
    entry's candidates are 3 +- 0.4 (not below the floor: dropped), 3 / 0.6 = 5 and 3 / 1.4 =
    2.14 (both 0.4 of themselves from 3); only 5 is 0.6 of itself from 2.  Goal 0.5 (below the
    floor): positions 0 then 0.2 give -0.5, -0.3; candidates 0.2 +- 0.3 = {0.5, -0.1}; 0.5 is
    0.5 from 0.  One entry: forward takes the largest candidate."""
    ctx = jnp.zeros((2, 4, 5))
    ctx = ctx.at[0, -2].set(jnp.array([0.0, 0, -0.6, 2.0, 0])).at[0, -1].set(jnp.array([2.0, 0, -0.4, 3.0, 0]))
    ctx = ctx.at[1, -2].set(jnp.array([0.0, 0, -0.5, 0.0, 0])).at[1, -1].set(jnp.array([0.0, 0, -0.3, 0.2, 0]))
    both, fwd = jnp.array([[0, 0, 1, 1]] * 2, jnp.float32), jnp.array([T.GOAL_FORWARD] * 2)
    np.testing.assert_allclose(infer_target(ctx, both, fwd, jnp.zeros(2), 1.0), [5.0, 0.5], rtol=1e-5)
    one = jnp.array([[0, 0, 0, 1]] * 2, jnp.float32)
    np.testing.assert_allclose(infer_target(ctx, one, fwd, jnp.zeros(2), 1.0), [5.0, 0.5], rtol=1e-5)


def test_inferred_target_with_a_floor_per_episode():
    """``relative_velocity`` contexts: one floor per episode (:func:`envs.tasks.reward_floor` of
    its channel), in one call.  A goal (floor 0, plain): positions 1 then 2 with rewards -3, -2
    give 4, as under the plain reward.  A velocity (floor 1, relative), v* = 2.5: v = 1 then 2
    give -1.5/2.5 and -0.5/2.5; the newest entry's candidates 2 +- 0.2 are above the floor
    (dropped), 2 / 0.8 = 2.5 and 2 / 1.2 = 1.67; only 2.5 is 0.6 of itself from 1."""
    ctx = jnp.zeros((2, 4, 5))
    ctx = ctx.at[0, -2].set(jnp.array([0.0, 0, -3.0, 1.0, 0])).at[0, -1].set(jnp.array([1.0, 0, -2.0, 2.0, 0]))
    ctx = ctx.at[1, -2].set(jnp.array([0.0, 0, -0.6, 0, 1.0])).at[1, -1].set(jnp.array([0, 1.0, -0.2, 0, 2.0]))
    both = jnp.array([[0, 0, 1, 1]] * 2, jnp.float32)
    channel = jnp.array([T.GOAL_FORWARD, T.VELOCITY_FORWARD])
    floor = T.reward_floor(env_config("simplified", reward="relative_velocity"), channel)
    np.testing.assert_allclose(infer_target(ctx, both, channel, jnp.zeros(2), floor), [4.0, 2.5], rtol=1e-5)


def test_strict_deployment_recovers_the_target_from_contexts_of_either_reward_form():
    """With the high-level policy's output pinned at ``alpha = 1`` (``m_t = m*``) and the oracle
    channel, strict deployment (``target_source = "inferred"``) commands the true goal once the
    context holds two entries, whether the module's reward is plain or relative: the contexts'
    rewards are written in the module's form and inverted in that form.  Under the relative
    reward the first entry, at the start, gives -1 for every goal beyond the floor (1 m): the
    command after it is the nearest such goal, +-1 m (a goal of 0.6 m is read at once)."""
    meta_cfg, low_cfg, mods = _tiny_modules()
    pol = mods.meta.policy
    last = max(k for k in pol.actor_params["params"]["MLP_0"] if k.startswith("Dense_"))
    layer = pol.actor_params["params"]["MLP_0"][last]
    pinned = {"kernel": jnp.zeros_like(layer["kernel"]), "bias": jnp.asarray([20.0, 0.0])}  # tanh(20) = 1: alpha = 1
    actor = {"params": {"MLP_0": {**pol.actor_params["params"]["MLP_0"], last: pinned}}}
    mods = mods._replace(meta=mods.meta._replace(policy=pol._replace(actor_params=actor)))
    dcfg = DeployConfig(episodes_per_task=2, high_level_steps=6, max_stride=2, seeds=1, adaptation_episodes=2, stride_hidden=(8,),
                        target_source="inferred", channel_source="oracle")  # fmt: skip
    goals = T.Task(jnp.array([0, 0, 1, 1], jnp.int32), jnp.array([4.0, 0.6, -3.0, -7.5]))
    for reward in ("task", "relative", "relative_velocity"):  # relative_velocity: plain on the goals
        cfg = dataclasses.replace(meta_cfg, env=dataclasses.replace(meta_cfg.env, reward=reward))
        prog = make_deploy(cfg, low_cfg, dcfg)
        st, buf = prog.init_stride(jax.random.PRNGKey(2))
        rec = prog.run(mods, st, buf, jax.random.PRNGKey(4), goals, False)[2]
        np.testing.assert_allclose(rec["command"][:, 2:], np.broadcast_to(np.asarray(goals.target)[:, None], (4, 4)), rtol=1e-4, atol=1e-4)
        first = [1.0, 0.6, -1.0, -1.0] if reward == "relative" else [4.0, 0.6, -3.0, -7.5]
        np.testing.assert_allclose(rec["command"][:, 1], first, rtol=1e-4)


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
    # a row of the confusion matrix: the true task's steps by the task decoded, summing to 1, its diagonal the accuracy
    for i, name in enumerate(("goal_forward", "goal_backward", "velocity_forward", "velocity_backward")):
        counts = np.bincount(rec["decoded"][:, task == i].ravel(), minlength=4)
        np.testing.assert_allclose(out["per_task"][name]["decoded_share"], counts / counts.sum())
        np.testing.assert_allclose(out["per_task"][name]["decoded_share"][i], out["per_task"][name]["accuracy"])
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
    st, buf, rec, steps, vae_params = jax.jit(lambda m, s, b: prog.run(m, s, b, jax.random.PRNGKey(4), task, True))(mods, st0, buf0)
    for a, b in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(mods), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    # paper_text: the decoder the run hands on is the module's, every leaf
    for a, b in zip(jax.tree_util.tree_leaves(before.meta.vae_params), jax.tree_util.tree_leaves(vae_params), strict=True):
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
    st_eval, *_ = jax.jit(lambda m, s, b: prog.run(m, s, b, jax.random.PRNGKey(5), task, False))(mods, st, buf)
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
    import pytest

    from remap_jax.checkpoint import CheckpointCorruptError, CheckpointNotFoundError
    from remap_jax.runs import deploy_eval as deploy_run

    with pytest.raises(CheckpointNotFoundError, match="meta-knowledge module"):
        deploy_run.load_modules(tmp_path, tmp_path, "halfcheetah")
    (tmp_path / "meta_module").mkdir()
    (tmp_path / "meta_module" / "meta_module.json").write_text("{}")
    with pytest.raises(CheckpointCorruptError, match=r"meta-knowledge module record .*meta_module\.json holds no config"):
        deploy_run.load_modules(tmp_path, tmp_path, "halfcheetah")
    (tmp_path / "meta_module" / "meta_module.json").write_text('{"config": {}}')
    with pytest.raises(CheckpointNotFoundError, match="controller"):
        deploy_run.load_modules(tmp_path, tmp_path / "nothing", "halfcheetah")


def test_controller_x_in_deployment_follows_training_or_hides_x_on_velocity():
    from remap_jax.config import ConfigError
    from remap_jax.deploy import controller_x

    absolute, relative = LowLevelConfig(), LowLevelConfig(x_observation="relative")
    assert controller_x(absolute, DeployConfig()) == "absolute" and controller_x(relative, DeployConfig()) == "relative"
    assert controller_x(absolute, DeployConfig(controller_x="hidden_on_velocity")) == "hidden_on_velocity"
    with pytest.raises(ConfigError, match=r"deploy\.controller_x"):  # its goal channels were trained on x - m
        controller_x(relative, DeployConfig(controller_x="hidden_on_velocity"))


SMALL = DeployConfig(episodes_per_task=2, high_level_steps=6, max_stride=3, seeds=1, adaptation_episodes=2, stride_batch=4,
                     stride_hidden=(8,))  # fmt: skip


def test_hysteresis_by_hand():
    """The authors' rule on one episode's decoded tasks: the first is executed at once; a new
    task needs 3 decisions in a row; a return to the executed task clears the candidate."""
    decoded = [2, 0, 0, 2, 0, 0, 0, 1, 1, 3, 3, 3]
    expect = [2, 2, 2, 2, 2, 2, 0, 0, 0, 0, 0, 3]
    ex, cand, cnt = jnp.int32(0), jnp.int32(-1), jnp.int32(0)
    got = []
    for i, d in enumerate(decoded):
        ex, cand, cnt = hysteresis_step(jnp.int32(d), ex, cand, cnt, 3, jnp.asarray(i == 0))
        got.append(int(ex))
    assert got == expect
    # threshold 1: the decoded task is executed at once
    ex, _, _ = hysteresis_step(jnp.int32(3), jnp.int32(1), jnp.int32(-1), jnp.int32(0), 1, jnp.asarray(False))
    assert int(ex) == 3


def test_goal_lock_by_hand():
    """From step 3 on, the most executed task locks if it is a goal task with share >= 0.6;
    velocity tasks never lock; a lock holds whatever is decoded after it."""
    counts, locked = jnp.zeros((2, 4)), jnp.full((2,), -1, jnp.int32)
    seq = [[0, 2], [0, 2], [1, 3], [0, 2], [3, 2], [2, 0]]
    out = []
    for hl, ex in enumerate(seq):
        e, counts, locked = goal_lock_step(jnp.asarray(ex, jnp.int32), counts, locked, jnp.int32(hl), 3, 0.6)
        out.append(np.asarray(e).tolist())
    # episode 0: at hl 3 counts {0: 3, 1: 1}: share 0.75 -> locked on 0 from then on;
    # episode 1: velocity forward dominates -> never locked, executes what it is given
    assert out == [[0, 2], [0, 2], [1, 3], [0, 2], [0, 2], [0, 0]]
    np.testing.assert_array_equal(locked, [0, -1])
    # a share below the ratio does not lock: 2 of 4 goal forward
    c = jnp.asarray([[1.0, 2.0, 0.0, 0.0]])
    e, _, lk = goal_lock_step(jnp.asarray([0], jnp.int32), c, jnp.asarray([-1], jnp.int32), jnp.int32(10), 3, 0.6)
    assert int(lk[0]) == -1 and int(e[0]) == 0


def test_protocols_validate_and_name_their_switches():
    assert protocol_config(DeployConfig(), "authors").leaks == LEAKS
    assert protocol_config(DeployConfig(), "authors", ["route_goal"]).leaks == ("route_goal",)
    strict = protocol_config(DeployConfig(), "strict")
    assert (strict.target_source, strict.channel_source, strict.leaks) == ("inferred", "model", ())
    with pytest.raises(ConfigError, match="leaks"):
        protocol_config(DeployConfig(), "paper_text", ["route_goal"])
    with pytest.raises(ConfigError, match=r"leaks\[0\]"):
        protocol_config(DeployConfig(), "authors", ["peek"])
    with pytest.raises(ConfigError, match="at most once"):
        protocol_config(DeployConfig(), "authors", ["route_goal", "route_goal"])
    with pytest.raises(ConfigError, match="protocol"):
        validate(DeployConfig(protocol="strict"))  # the true target as m* is not strict
    with pytest.raises(ConfigError, match="lock_ratio"):
        validate(DeployConfig(lock_ratio=1.5))


def _run(dcfg, mods, meta_cfg, low_cfg, adapt, key=4):
    prog = make_deploy(meta_cfg, low_cfg, dcfg)
    st, buf = prog.init_stride(jax.random.PRNGKey(2))
    task = episode_tasks(jax.random.PRNGKey(3), low_cfg.env.tasks, dcfg.episodes_per_task)
    return jax.jit(lambda m, s, b: prog.run(m, s, b, jax.random.PRNGKey(key), task, adapt))(mods, st, buf), task


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(tree)[0]


def test_finetune_decoder_changes_only_the_task_head_and_only_while_adapting():
    meta_cfg, low_cfg, mods = _tiny_modules()
    before = jax.tree_util.tree_map(np.array, mods.meta.vae_params)
    cfg = protocol_config(SMALL, "authors", ["finetune_decoder"])
    res, _ = _run(cfg, mods, meta_cfg, low_cfg, adapt=True)
    changed = {jax.tree_util.keystr(p) for (p, a), (_, b) in zip(_leaves(before), _leaves(res.vae_params), strict=True)
               if not np.array_equal(a, np.asarray(b))}  # fmt: skip
    trained = {jax.tree_util.keystr(p) for p, _ in _leaves(before) if any(getattr(k, "key", None) in FINETUNED_LAYERS for k in p)}
    assert len(trained) == 2 * len(FINETUNED_LAYERS)  # kernel and bias of each
    assert changed == trained
    # the module passed in is untouched
    for (_, a), (_, b) in zip(_leaves(before), _leaves(mods.meta.vae_params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    # without adaptation (evaluation) nothing changes, fine-tuning on or not
    res_eval, _ = _run(cfg, mods, meta_cfg, low_cfg, adapt=False)
    for (_, a), (_, b) in zip(_leaves(before), _leaves(res_eval.vae_params), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_finetuned_decoder_learns_the_true_task():
    """The fine-tuned task head reads the true tasks better: evaluation episodes decode them
    more often with the decoder an adaptation fine-tuned (32 episodes of 50 decisions) than with
    the module's random one (0.36 against 0.66 when written)."""
    meta_cfg, low_cfg, mods = _tiny_modules()
    cfg = dataclasses.replace(protocol_config(SMALL, "authors", ["finetune_decoder"]), finetune_lr=3e-3, high_level_steps=50,
                              episodes_per_task=8)  # fmt: skip
    res, task = _run(cfg, mods, meta_cfg, low_cfg, adapt=True)
    tuned = mods._replace(meta=mods.meta._replace(vae_params=res.vae_params))

    def accuracy(m):
        r, _ = _run(cfg, m, meta_cfg, low_cfg, adapt=False, key=7)
        return float(np.mean(np.asarray(r.records["decoded"]) == np.asarray(task.task_id)[:, None]))

    before, after = accuracy(mods), accuracy(tuned)
    assert after > before + 0.2, (before, after)


def test_route_goal_sends_executed_goal_tasks_to_the_true_channel():
    """With ``route_goal`` the channel is the true task wherever the executed task is a goal
    task, else the executed task; without it the channel is the executed (= decoded) task."""
    meta_cfg, low_cfg, mods = _tiny_modules()
    plain, _ = _run(SMALL, mods, meta_cfg, low_cfg, adapt=False)
    routed, task = _run(protocol_config(SMALL, "authors", ["route_goal"]), mods, meta_cfg, low_cfg, adapt=False)
    r0, r1 = jax.tree_util.tree_map(np.asarray, plain.records), jax.tree_util.tree_map(np.asarray, routed.records)
    np.testing.assert_array_equal(r0["channel"], r0["decoded"])
    np.testing.assert_array_equal(r0["executed"], r0["decoded"])
    true = np.broadcast_to(np.asarray(task.task_id)[:, None], r1["executed"].shape)
    goal = ~np.asarray(T.IS_VELOCITY)[r1["executed"]]
    np.testing.assert_array_equal(r1["channel"], np.where(goal, true, r1["executed"]))
    # random modules decode some goal tasks of velocity episodes and the reverse: the case is exercised
    assert goal.any() and (~goal).any()


def test_stochastic_controller_samples_and_the_mean_is_reproducible():
    meta_cfg, low_cfg, mods = _tiny_modules()
    det = [np.asarray(_run(SMALL, mods, meta_cfg, low_cfg, adapt=False, key=k)[0].records["x"]) for k in (4, 9)]
    np.testing.assert_array_equal(det[0][:, 0], det[1][:, 0])  # the first stride: same state, same mean action
    cfg = protocol_config(SMALL, "authors", ["stochastic_controller"])
    sto = np.asarray(_run(cfg, mods, meta_cfg, low_cfg, adapt=False, key=4)[0].records["x"])
    assert not np.allclose(sto[:, 0], det[0][:, 0])


def test_hysteresis_and_lock_in_the_loop_follow_the_rules_on_the_decoded_tasks():
    """In the closed loop the executed tasks are the hand rules applied to the decoded ones."""
    meta_cfg, low_cfg, mods = _tiny_modules()
    cfg = dataclasses.replace(protocol_config(SMALL, "authors", ["hysteresis", "goal_lock"]), lock_start_step=2, high_level_steps=8)
    res, _ = _run(cfg, mods, meta_cfg, low_cfg, adapt=False)
    dec, ex = np.asarray(res.records["decoded"]), np.asarray(res.records["executed"])
    n, hl = dec.shape
    e, cand, cnt = jnp.zeros((n,), jnp.int32), jnp.full((n,), -1, jnp.int32), jnp.zeros((n,), jnp.int32)
    counts, locked = jnp.zeros((n, 4)), jnp.full((n,), -1, jnp.int32)
    for t in range(hl):
        e, cand, cnt = hysteresis_step(jnp.asarray(dec[:, t]), e, cand, cnt, cfg.task_switch_threshold, jnp.asarray(t == 0))
        e_locked, counts, locked = goal_lock_step(e, counts, locked, jnp.int32(t), cfg.lock_start_step, cfg.lock_ratio)
        np.testing.assert_array_equal(ex[:, t], e_locked)
        e = e_locked


def test_leaks_as_data_equal_leaks_as_config():
    """A protocol's leaks given as ``run``'s traced switches to the program of the default
    config give the records (and the fine-tuned decoder) of the program built with the leaks."""
    from remap_jax.deploy import leak_switches, program_config

    meta_cfg, low_cfg, mods = _tiny_modules()
    cfg = protocol_config(SMALL, "authors", ["finetune_decoder", "hysteresis", "route_goal"])
    assert program_config(cfg) == program_config(protocol_config(SMALL, "strict")) == program_config(SMALL)
    task = episode_tasks(jax.random.PRNGKey(3), low_cfg.env.tasks, SMALL.episodes_per_task)
    out = []
    for c, sw in ((cfg, None), (program_config(cfg), leak_switches(cfg.leaks))):
        prog = make_deploy(meta_cfg, low_cfg, c)
        st, buf = prog.init_stride(jax.random.PRNGKey(2))
        out.append(jax.jit(lambda m, s, b, prog=prog, sw=sw: prog.run(m, s, b, jax.random.PRNGKey(4), task, True, None, sw))(mods, st, buf))
    for a, b in zip(jax.tree_util.tree_leaves((out[0].records, out[0].vae_params)), jax.tree_util.tree_leaves((out[1].records, out[1].vae_params)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_committed_modules_load_and_deploy(tmp_path):
    """``checkpoints/meta`` and every body's committed controller load with the configs they
    were saved with (older saves read through ``from_dict``), their parameters finite; the meta
    module and ``checkpoints/halfcheetah`` deploy (one seed, the smoke size): every task's
    per-step error finite, the adaptation's env steps counted beside the modules' own."""
    from pathlib import Path

    from remap_jax.config import BODIES, deploy_preset
    from remap_jax.runs import deploy_eval as deploy_run

    root = Path(__file__).resolve().parent.parent / "checkpoints"
    # the GPU runs the committed controllers come from, continuations counted in full (checkpoints/README.md)
    low_steps = {"halfcheetah": 6_979_584, "walker2d": 10_240_000, "hopper": 10_240_000, "ant": 10_240_000}
    for body in BODIES:
        meta_cfg, low_cfg, mods, steps = deploy_run.load_modules(root / "meta", root / body, body)
        assert meta_cfg.env.name == "simplified" and low_cfg.env.name == body, body
        assert steps == {"meta": 15_856_000, "low_level": low_steps[body]}, body
        for leaf in jax.tree_util.tree_leaves((mods.meta.vae_params, mods.controller.actor_params, mods.controller.obs_stats)):
            assert np.all(np.isfinite(np.asarray(leaf))), body
    dcfg = dataclasses.replace(deploy_preset("smoke"), seeds=1)
    ev = deploy_run.deploy(dcfg, "halfcheetah", root / "meta", root / "halfcheetah", tmp_path, modes=("task",))["task"]
    assert ev["seeds"] == 1 and ev["horizon"] == dcfg.high_level_steps
    for name in T.TASK_NAMES:
        curve = ev["per_task"][name]["mse_per_step"]
        assert len(curve) == dcfg.high_level_steps and np.all(np.isfinite(curve)), name
    assert ev["env_steps"]["meta"] == 15_856_000 and ev["env_steps"]["deploy_adaptation"] > 0
    assert (tmp_path / "halfcheetah" / "task" / "eval.json").exists() and (tmp_path / "halfcheetah" / "config.json").exists()
