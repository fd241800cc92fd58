"""Several bodies' controllers as one program (remap_jax.low_level_group, experiments/low_level_group.py)."""

from __future__ import annotations

import dataclasses
import json
import re

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from remap_jax.config import (
    BODIES,
    LOW_LEVEL_BROADCAST,
    PRESETS,
    ConfigError,
    LowLevelConfig,
    LowLevelGroupConfig,
    SACConfig,
    from_dict,
    low_level_group_preset,
    low_level_preset,
)
from remap_jax.hparams import SACHParams
from remap_jax.runs import bench_group as bench_group_run
from remap_jax.runs import low_level_group as group_run
from remap_jax.sac import losses as L
from remap_jax.sac.agent import make_agent
from remap_jax.sac.networks import Actor, sample_action, squashed_gaussian

AGENTS = ["hopper", "ant"]  # 3 and 8 actions, 12 and 29 observations (+4 command channels)


def test_masked_policy_is_the_policy_over_the_unmasked_dimensions():
    actor = Actor((8,), 5, "tanh_log_std")
    obs = 0.2 * jax.random.normal(jax.random.PRNGKey(0), (64, 7))  # actions well inside (-1, 1), where tanh inverts
    params = actor.init(jax.random.PRNGKey(1), obs[0])
    mask = jnp.array([1.0, 1.0, 0.0, 1.0, 0.0])
    a, logp = sample_action(actor, params, obs, jax.random.PRNGKey(2), mask)
    assert np.all(np.asarray(a)[:, [2, 4]] == 0.0) and np.all(np.abs(np.asarray(a)[:, [0, 1, 3]]) > 0)
    # the log-probability is the squashed Gaussian's over the kept dimensions, evaluated at their values
    mean, log_std = actor.apply(params, obs)
    keep = np.array([0, 1, 3])
    ref = squashed_gaussian(mean[:, keep], log_std[:, keep]).log_prob(a[:, keep])
    np.testing.assert_allclose(np.asarray(logp), np.asarray(ref), rtol=2e-3, atol=1e-3)  # the reference inverts tanh(u) in float32
    # with every dimension kept it is the unmasked policy's log-probability of the same action
    a1, logp1 = sample_action(actor, params, obs, jax.random.PRNGKey(2), jnp.ones(5))
    np.testing.assert_allclose(np.asarray(logp1), np.asarray(squashed_gaussian(mean, log_std).log_prob(a1)), rtol=2e-3, atol=1e-3)
    # and nothing of the actor's output for the masked dimensions gets a gradient
    out_kernel = lambda p: p["params"]["MLP_0"]["Dense_1"]["kernel"]  # noqa: E731
    g = jax.grad(lambda p: jnp.sum(sample_action(actor, p, obs, jax.random.PRNGKey(2), mask)[1]))(params)
    cols = np.abs(np.asarray(out_kernel(g))).sum(0)  # (2 * 5,): mean columns then log_std columns
    assert np.all(cols[[2, 4, 7, 9]] == 0.0) and np.all(cols[[0, 1, 3, 5, 6, 8]] > 0)
    assert isinstance(squashed_gaussian(mean, log_std), distrax.Distribution)


def test_masked_agent_counts_only_the_kept_dimensions_in_the_target_entropy():
    # alpha_loss = alpha * (-logp - target_entropy): with logp from the same masked sample, the
    # masked agent's loss must use the target -scale * (kept dimensions), not * act_size
    cfg = SACConfig(hidden=(8,), batch_size=16)
    mask = jnp.array([1.0, 0.0, 0.0, 1.0])
    agent = make_agent(6, 4, cfg, mask)
    hp = SACHParams.default(target_entropy_scale=0.5)
    state = agent.init(jax.random.PRNGKey(0), hp)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    batch = L.Transition(jax.random.normal(k[0], (16, 6)), jax.random.uniform(k[1], (16, 4)) * mask, jnp.ones(16),
                         jax.random.normal(k[2], (16, 6)), jnp.zeros(16), jnp.zeros(16))  # fmt: skip
    _, info = agent.update(state, batch, hp, k[3])
    # update() fits the temperature on the actor loss's sample: the actor before its step, the
    # second key, normalised observations
    k_a = jax.random.split(k[3], 2)[1]
    _, logp = sample_action(agent.actor, state.actor_params, agent.normalize(state, batch.obs), k_a, mask)
    want = float(jnp.mean(jnp.exp(state.log_alpha) * (-logp - (-0.5 * 2))))  # 2 kept dimensions, not 4
    np.testing.assert_allclose(float(info["alpha_loss"]), want, rtol=1e-5, atol=1e-6)


@pytest.mark.xdist_group("ant")
def test_low_level_group_smoke_trains_each_body_as_alone_writes_its_run_and_resumes(tmp_path):
    import low_level_group

    from remap_jax.low_level import controller_record, load_controller
    from remap_jax.low_level_group import action_masks, make_low_level_group, pad, param_slicers, unpad

    out = tmp_path / "group"
    argv = ["--agents", *AGENTS, "--preset", "smoke", "--out", str(out)]
    first = low_level_group.main([*argv, "--max-wall-s", "1e-6"])  # stopped after one chunk
    assert not first["finished"] and set(first["bodies"]) == set(AGENTS)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and all(f"{a}/critic_loss" in rows[0] and f"{a}/epoch" in rows[0] for a in AGENTS)
    group = low_level_group_preset("smoke", AGENTS)
    res, state, prog = group_run.run(group, out, resume=True)
    assert res["finished"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10 * (i + 1) for i in range(len(rows))]  # the resumed run goes on from step 10
    assert prog.obs_sizes == (16, 33) and prog.act_sizes == (3, 8) and (prog.obs_size, prog.act_size) == (33, 8)

    sac = group.bodies[0].sac  # 4 envs, 8 prefill steps, one update per vectorized step
    for b, a in enumerate(AGENTS):
        r, last = res["bodies"][a], rows[-1]
        assert r["finished"] and r["epochs_done"] >= group.bodies[b].epochs and r["trained_in_group"] == AGENTS
        # a body steps while its curriculum runs and learns after each of those steps but the one
        # that finished it: its env steps are its own (then it waits, frozen, for the others)
        grads, steps = last[f"{a}/grad_steps"], last[f"{a}/env_steps"]
        assert steps == sac.num_envs * (sac.prefill_steps + grads + 1) == r["env_steps"]
        own = [json.loads(line) for line in (out / a / "metrics.jsonl").read_text().splitlines()]
        assert len(own) == len(rows) and own[-1]["env_steps"] == steps and own[-1]["grad_steps"] == grads
        assert json.loads((out / a / "eval_commands.json").read_text())["env_steps"] == steps
        assert (out / a / "reward_curve.png").stat().st_size > 0 and (out / a / "command_tracking.png").stat().st_size > 0

        # the saved controller is the padded learner without its padding: same actions, values, Adam steps
        directory, record = controller_record(out / a)
        assert record["env_steps"] == steps and (record["obs_size"], record["act_size"]) == (prog.obs_sizes[b], prog.act_sizes[b])
        small = load_controller(directory, from_dict(LowLevelConfig, record["config"]), record["obs_size"], record["act_size"])
        for x, y in zip(jax.tree_util.tree_leaves(small), jax.tree_util.tree_leaves(unpad(prog, state, b)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        own_agent = prog.bodies[b].agent
        padded = jax.tree_util.tree_map(lambda x, b=b: x[b], state.agent)
        wide = make_agent(prog.obs_size, prog.act_size, sac, action_masks(prog.act_sizes)[b])
        obs = 3.0 * jax.random.normal(jax.random.PRNGKey(b), (6, prog.obs_sizes[b]))
        obs_p = jnp.pad(obs, ((0, 0), (0, prog.obs_size - prog.obs_sizes[b])))
        a_small, a_wide = own_agent.act_deterministic(small, obs), wide.act_deterministic(padded, obs_p)
        np.testing.assert_allclose(np.asarray(a_wide[:, : prog.act_sizes[b]]), np.asarray(a_small), atol=1e-6)
        assert np.all(np.asarray(a_wide[:, prog.act_sizes[b] :]) == 0.0)
        q_small = own_agent.critic.apply(small.critic_params, own_agent.normalize(small, obs), a_small)
        q_wide = wide.critic.apply(padded.critic_params, wide.normalize(padded, obs_p), a_wide)
        np.testing.assert_allclose(np.asarray(q_wide), np.asarray(q_small), rtol=1e-5, atol=1e-5)
        actor_slice, _ = param_slicers(prog, b)
        g = jax.tree_util.tree_map(lambda x: jnp.sin(jnp.arange(x.size, dtype=jnp.float32).reshape(x.shape)), padded.actor_params)
        opt = optax.flatten(optax.adam(3e-4)) if sac.flat_optimizer else optax.adam(3e-4)
        step_wide, _ = opt.update(g, padded.actor_opt)
        step_small, _ = opt.update(actor_slice(g), small.actor_opt)
        for x, y in zip(jax.tree_util.tree_leaves(actor_slice(step_wide)), jax.tree_util.tree_leaves(step_small), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)
        assert int(small.grad_steps) == grads > 0

    # pad is unpad's inverse: a body's own learner placed into another group state comes back
    # exactly, the other body and the padding keep that state's values
    fresh = jax.jit(prog.init)(jax.random.PRNGKey(5), SACHParams.default(), prog.budget)
    for b in range(2):
        placed = pad(prog, fresh, b, unpad(prog, state, b))
        for x, y in zip(jax.tree_util.tree_leaves(unpad(prog, placed, b)), jax.tree_util.tree_leaves(unpad(prog, state, b)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree_util.tree_leaves(placed.agent), jax.tree_util.tree_leaves(fresh.agent), strict=True):
            np.testing.assert_array_equal(np.asarray(x)[1 - b], np.asarray(y)[1 - b])
        first_layer = lambda st, b=b: np.asarray(st.agent.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"][b])  # noqa: E731
        np.testing.assert_array_equal(first_layer(placed)[prog.obs_sizes[b] :], first_layer(fresh)[prog.obs_sizes[b] :])
    assert prog.obs_sizes[0] < prog.obs_size  # hopper has padding rows to keep

    # a new group goes on from a saved controller (hopper, finished: it stays frozen) and starts
    # ant afresh, with an env-step budget of its prefill and 5 steps: ant stops inside the first
    # chunk, exactly there, having learned after each of its steps but the last
    out2 = tmp_path / "group2"
    hopper_dir, hopper_rec = controller_record(out / "hopper")
    budget = sac.num_envs * (sac.prefill_steps + 5)
    argv2 = ["--agents", *AGENTS, "--preset", "smoke", "--out", str(out2), "--max-wall-s", "1e-6"]
    second = low_level_group.main([*argv2, "--max-env-steps", str(budget), "--continue-from", f"hopper={out / 'hopper'}"])
    assert second["bodies"]["hopper"]["continued_from"]["env_steps"] == hopper_rec["env_steps"]
    assert second["bodies"]["hopper"]["env_steps"] == hopper_rec["env_steps"] + sac.num_envs * sac.prefill_steps
    ant = second["bodies"]["ant"]
    assert ant["env_steps"] == budget and ant["finished"] and ant["budget_reached"] and "continued_from" not in ant
    assert ant["epochs_done"] < group.bodies[1].epochs and second["finished"]
    rows2 = [json.loads(line) for line in (out2 / "metrics.jsonl").read_text().splitlines()]
    row = rows2[0]
    assert len(rows2) == 1 and row["ant/env_steps"] == budget and row["ant/grad_steps"] == 4
    assert row["hopper/epoch"] == hopper_rec["epochs"] and row["hopper/grad_steps"] == int(unpad(prog, state, 0).grad_steps)
    # the budgets are data: the budgeted group lowers to the same init and chunk as the first
    # (so it reads both from the compile cache instead of compiling them again)
    budgeted = make_low_level_group(LowLevelGroupConfig(tuple(dataclasses.replace(c, max_env_steps=budget) for c in group.bodies)))
    assert budgeted.budget.tolist() == [budget, budget] and prog.budget.tolist() == [0, 0]
    hp, key = SACHParams.default(), jax.random.PRNGKey(0)

    # (private functions' numeric suffixes, e.g. `@_take_74`, are numbered in the order this
    # process first traced them, so they are compared without it; a fresh process numbers both
    # programs alike)
    def text(lowered) -> str:
        return re.sub(r"(@_?\w+?)_\d+\b", r"\1_N", lowered.as_text())

    lowered = [jax.jit(p.init).lower(key, hp, p.budget) for p in (prog, budgeted)]
    assert text(lowered[0]) == text(lowered[1])
    st = jax.eval_shape(prog.init, key, hp, prog.budget)
    chunks = [text(jax.jit(p.run_chunk, static_argnums=2).lower(st, hp, group.bodies[0].chunk_steps)) for p in (prog, budgeted)]
    assert chunks[0] == chunks[1]
    again_dir, again_rec = controller_record(out2 / "hopper")  # saved with the run's budget (every body's)
    assert again_rec["config"]["max_env_steps"] == budget
    again = load_controller(again_dir, from_dict(LowLevelConfig, again_rec["config"]), prog.obs_sizes[0], prog.act_sizes[0])
    for x, y in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(unpad(prog, state, 0)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # an AGENT=DIR for a body not in the group is refused before anything is written
    with pytest.raises(ConfigError, match="continue_from"):
        low_level_group.main([*argv2[:5], "--out", str(tmp_path / "bad2"), "--continue-from", f"walker2d={hopper_dir}"])
    assert not (tmp_path / "bad2").exists()

    # the group shares only the SAC settings and the chunking: any other override is refused by name
    with pytest.raises(ConfigError, match="epochs"):
        low_level_group.main([*argv[:-1], str(tmp_path / "bad"), "--epochs", "5"])
    assert not (tmp_path / "bad").exists()


@pytest.mark.xdist_group("ant")
def test_bench_group_smoke_times_each_body_alone_and_the_group(tmp_path):
    import bench_group

    rows = bench_group.main(
        ["--preset", "smoke", "--agents", *AGENTS, "--steps", "10", "--repeats", "1", "--no-docs", "--out", str(tmp_path)]
    )
    assert [r["run"] for r in rows] == [*AGENTS, "one after another", "group"]
    alone, seq, grp = rows[:2], rows[2], rows[3]
    assert seq["chunk_s"] == pytest.approx(sum(r["chunk_s"] for r in alone)) and seq["env_steps"] == grp["env_steps"] == 2 * 10 * 4
    assert grp["speedup_vs_one_after_another"] == pytest.approx(seq["chunk_s"] / grp["chunk_s"])
    assert all(r["env_steps_per_s"] == pytest.approx(r["env_steps"] / r["chunk_s"]) for r in rows)
    assert json.loads((tmp_path / "bench_group.json").read_text()) == rows
    table = bench_group_run.table(rows)
    assert table.count("\n| ") == 5 and "| group | 2 |" in table  # header and four rows


def test_group_broadcasts_the_reward_and_budget_fields_to_every_body_and_refuses_the_rest():
    """``low_level_group.py --reward squared --healthy-bonus 5``: every body takes them (each
    preset gives all bodies the same values of the broadcast fields, so nothing body-specific
    is lost); a per-body field such as ``epochs`` is refused by name."""
    for preset in PRESETS:
        for name in LOW_LEVEL_BROADCAST:
            assert len({repr(getattr(low_level_preset(preset, b), name)) for b in BODIES}) == 1, (preset, name)
    near = ((1.0, 0.5), (0.4, 0.7))
    first = dataclasses.replace(low_level_preset("fast", "hopper"), reward="squared", healthy_bonus=5.0, goal_near_bonus=near)
    group = group_run.group_config("fast", ["hopper", "ant", "walker2d"], first, seeds=2)
    assert [(b.env.name, b.reward, b.healthy_bonus, b.goal_near_bonus) for b in group.bodies] == [
        ("hopper", "squared", 5.0, near), ("ant", "squared", 5.0, near), ("walker2d", "squared", 5.0, near)]  # fmt: skip
    assert group.bodies[1].rollouts_per_epoch == low_level_preset("fast", "ant").rollouts_per_epoch  # its own curriculum pace
    with pytest.raises(ConfigError, match=r"epochs.*overrides only"):
        group_run.group_config("fast", ["hopper", "ant"], dataclasses.replace(first, epochs=7))


def test_seed_hparams_each_member_learns_as_with_its_value_for_all_and_the_run_records_them(tmp_path):
    """``member_hparams`` / ``--seed-hp``: in a sweep across the seeds, member ``k`` learns
    exactly as it does when every member has seed ``k``'s values (and differently from the
    other value); the run records each member's values and refuses others on ``--resume``, and
    a count that is not one per seed before anything is written."""
    import low_level_group

    from remap_jax.low_level_group import make_low_level_group, member_hparams

    group = LowLevelGroupConfig((low_level_preset("smoke", "hopper"),), seeds=2)
    prog = make_low_level_group(group)
    swept = member_hparams(1, 2, per_seed={"gamma": [0.5, 0.9], "lr_critic": [1e-3, 3e-4]})
    np.testing.assert_allclose(swept.gamma, [0.5, 0.9]) and np.testing.assert_allclose(swept.tau, [0.005, 0.005])
    alike = [member_hparams(1, 2, {"gamma": 0.5, "lr_critic": 1e-3}), member_hparams(1, 2, {"gamma": 0.9, "lr_critic": 3e-4})]
    init, chunk = jax.jit(prog.init), jax.jit(prog.run_chunk, static_argnums=2)

    def critics(hp) -> np.ndarray:  # (members, every critic parameter) after 3 steps and updates
        params = chunk(init(jax.random.PRNGKey(0), hp, prog.budget), hp, 3)[0].agent.critic_params
        return np.concatenate([np.asarray(x).reshape(2, -1) for x in jax.tree_util.tree_leaves(params)], axis=1)

    critics = [critics(hp) for hp in (swept, *alike)]
    np.testing.assert_allclose(critics[0][0], critics[1][0], rtol=1e-6, atol=1e-7)  # seed 0 as with gamma 0.5 for all
    np.testing.assert_allclose(critics[0][1], critics[2][1], rtol=1e-6, atol=1e-7)  # seed 1 as with gamma 0.9 for all
    assert np.max(np.abs(critics[1][1] - critics[0][1])) > 1e-6  # and the values matter

    argv = ["--agents", "hopper", "--preset", "smoke", "--seeds", "2", "--eval-steps", "8", "--eval-episodes", "1"]
    with pytest.raises(ConfigError, match="seed_hp"):
        low_level_group.main([*argv, "--out", str(tmp_path / "bad"), "--seed-hp", "gamma=0.5"])
    with pytest.raises(ConfigError, match="seed_hp"):
        low_level_group.main([*argv, "--out", str(tmp_path / "bad"), "--seed-hp", "gamma=0.5,2"])  # outside gamma's range
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "swept"
    low_level_group.main([*argv, "--out", str(out), "--hp", "tau=0.01", "--seed-hp", "gamma=0.5,0.9", "--max-wall-s", "1e-6"])
    rec = json.loads((out / "hparams.json").read_text())
    assert [rec[m]["gamma"] for m in ("hopper_s0", "hopper_s1")] == pytest.approx([0.5, 0.9]) and rec["hopper_s1"]["tau"] == pytest.approx(
        0.01
    )
    kept = json.loads((out / "hopper" / "selection.json").read_text())
    assert kept["hparams"] == rec and json.loads((out / "hopper" / "hparams.json").read_text()) == rec[kept["kept"]]
    with pytest.raises(ConfigError, match="gamma"):
        low_level_group.main([*argv, "--out", str(out), "--resume", "--hp", "tau=0.01", "--seed-hp", "gamma=0.5,0.95"])
