"""The baselines' own parts (remap_jax/baselines/): PEARL's product of Gaussians and context
encoder, the context methods' loop and scorer (PEARL, CEMRL, MELTS), CEMRL's task inference and
prior, RL2's trial clock and recurrent core; every method's run through ``baseline_train.py``."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax import vae as V
from remap_jax.baselines import pearl, rl2


def test_product_of_gaussians_is_the_hand_computed_posterior_and_masked_factors_are_none():
    """Factors N(1, 1), N(3, 1) and N(0, 0.5) in one dimension: precision 1 + 1 + 2 = 4, so
    variance 1/4 and mean (1 + 3 + 0) / 4 = 1; in a second dimension N(2, 4) and N(-2, 4/3) and
    a third factor masked out: precision 1/4 + 3/4 = 1, mean 2/4 - 6/4 = -1.  An empty context is
    the prior N(0, 1)."""
    mean = jnp.array([[1.0, 2.0], [3.0, -2.0], [0.0, 100.0]])
    var = jnp.array([[1.0, 4.0], [1.0, 4.0 / 3.0], [0.5, 1e-3]])
    m, v = pearl.product_of_gaussians(mean[:, :1], var[:, :1], jnp.ones(3))
    np.testing.assert_allclose([m[0], v[0]], [1.0, 0.25], rtol=1e-6)
    m, v = pearl.product_of_gaussians(mean[:, 1:], var[:, 1:], jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose([m[0], v[0]], [-1.0, 1.0], rtol=1e-6)
    m, v = pearl.product_of_gaussians(mean, var, jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(m), [0.0, 0.0]) and np.testing.assert_array_equal(np.asarray(v), [1.0, 1.0])
    # the KL of the loss to N(0, I), by hand for N(1, 1/4): (1/4 + 1 - 1 - ln 1/4) / 2
    np.testing.assert_allclose(V.kl_standard_normal(jnp.array([1.0]), jnp.log(jnp.array([0.25]))), (0.25 - np.log(0.25)) / 2, rtol=1e-6)


def test_context_encoder_ignores_order_and_padding_and_sharpens_with_more_transitions():
    """The encoder's posterior of a context is that of any permutation of it (to float
    rounding), padded rows (any values) change nothing, and each further transition can only
    shrink the posterior variance (a product of more Gaussian factors)."""
    obs, act = 5, 2
    enc = pearl.ContextEncoder(latent_dim=3, hidden=(16, 16))
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    rows = pearl.transition_rows(
        jax.random.normal(keys[0], (6, obs)), jax.random.normal(keys[1], (6, act)), jax.random.normal(keys[2], (6,)),
        jax.random.normal(keys[3], (6, obs)),
    )  # fmt: skip
    assert rows.shape == (6, 2 * obs + act + 1)
    params = enc.init(keys[4], rows, jnp.ones(6))
    mask = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    m, v = enc.apply(params, rows, mask)
    perm = jnp.array([2, 0, 3, 1, 5, 4])
    mp, vp = enc.apply(params, rows[perm], mask[perm])
    np.testing.assert_allclose(np.asarray(mp), np.asarray(m), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(vp), np.asarray(v), rtol=1e-5)
    junk = rows.at[4:].set(1e6)
    mj, vj = enc.apply(params, junk, mask)
    np.testing.assert_array_equal(np.asarray(mj), np.asarray(m)) and np.testing.assert_array_equal(np.asarray(vj), np.asarray(v))
    variances = [np.asarray(enc.apply(params, rows, (jnp.arange(6) < n).astype(jnp.float32))[1]) for n in range(7)]
    np.testing.assert_array_equal(variances[0], np.ones(3))  # no transition: the prior
    assert all(np.all(b < a) for a, b in itertools.pairwise(variances))


def test_rl2_trial_clock_counts_episodes_and_starts_a_trial_after_the_last():
    """Two episodes a trial: after episode 0 ends the next is episode 1 of the same trial;
    after episode 1 ends a new trial starts at episode 0; a step that ends nothing changes
    nothing."""
    episode = jnp.array([0, 0, 1, 1])
    done = jnp.array([0.0, 1.0, 0.0, 1.0])
    nxt, new_trial = rl2.trial_clock(episode, done, 2)
    assert nxt.tolist() == [0, 1, 1, 0] and new_trial.tolist() == [False, False, False, True]
    nxt, new_trial = rl2.trial_clock(jnp.array([0]), jnp.array([1.0]), 1)  # one episode a trial: every end starts one
    assert nxt.tolist() == [0] and new_trial.tolist() == [True]


def test_rl2_hidden_state_resets_exactly_at_trial_boundaries_and_carries_across_episodes():
    """A sequence of two trials of two 3-step episodes: the features after the trial boundary
    are exactly those of the second trial run alone from a fresh hidden state (and from any
    other hidden state), whatever the first trial's inputs were; within the first trial, the
    second episode's features depend on the first episode's inputs (the hidden state carries
    across the episode boundary)."""
    obs, act, hidden, T = 4, 2, 8, 12
    keys = jax.random.split(jax.random.PRNGKey(1), 5)
    done = jnp.zeros(T).at[jnp.array([2, 5, 8, 11])].set(1.0)
    trial_start = jnp.zeros(T, bool).at[jnp.array([0, 6])].set(True)
    episode, starts = jnp.zeros((), jnp.int32), [True]
    for t in range(T - 1):  # the clock gives the same boundaries
        episode, new = rl2.trial_clock(episode, done[t], 2)
        starts.append(bool(new))
    assert starts == trial_start.tolist()

    def inputs(o, a, r):
        prev = lambda x: jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]])  # noqa: E731
        return rl2.StepInput(o, prev(a), prev(r), prev(done), trial_start)

    o, a, r = jax.random.normal(keys[0], (T, obs)), jax.random.normal(keys[1], (T, act)), jax.random.normal(keys[2], (T,))
    core = rl2.RecurrentCore(hidden)
    params = core.init(keys[3], rl2.initial_hidden((), hidden), jax.tree_util.tree_map(lambda x: x[0], inputs(o, a, r)))
    h0 = rl2.initial_hidden((), hidden)
    _, y = rl2.unroll(core, params, h0, inputs(o, a, r))
    second = jax.tree_util.tree_map(lambda x: x[6:], inputs(o, a, r))
    for start in (h0, jax.random.normal(keys[4], (hidden,))):
        _, alone = rl2.unroll(core, params, start, second)
        np.testing.assert_array_equal(np.asarray(y[6:]), np.asarray(alone))
    # other inputs in the first trial (its episode 0 and 1 alike) leave the second trial exactly as it was
    o2, a2, r2 = o.at[:6].add(1.0), a.at[:6].add(1.0), r.at[:6].add(1.0)
    _, y2 = rl2.unroll(core, params, h0, inputs(o2, a2, r2))
    np.testing.assert_array_equal(np.asarray(y2[6:]), np.asarray(y[6:]))
    # but other inputs in its first episode change its second episode's features
    _, y3 = rl2.unroll(core, params, h0, inputs(o.at[:3].add(1.0), a, r))
    np.testing.assert_array_equal(np.asarray(y3[6:]), np.asarray(y[6:]))
    assert np.min(np.abs(np.asarray(y3[3:6]) - np.asarray(y[3:6]))) > 0.0


def _learned(learner, hp, batch, steps: int, key):
    """A context learner's state after ``steps`` updates on fresh batches ``batch(key)`` (one scan)."""

    @jax.jit
    def train(key):
        k_init, k_run = jax.random.split(key)

        def step(st, k):
            k_b, k_u = jax.random.split(k)
            return learner.update(st, batch(k_b), hp, k_u)[0], None

        return jax.lax.scan(step, learner.init(k_init, hp), jax.random.split(k_run, steps))[0]

    return train(key)


def _bandit_errors(learner, state, contexts, n: int):
    """For each task ``t`` of (-0.6, 0.6): the mean ``|a - t|`` of the deterministic action on
    the posterior means of 64 fresh contexts of ``n`` entries (``contexts(key, tasks)``), those
    means and the contexts."""
    errors, means, ctxs = [], [], []
    for i, t in enumerate((-0.6, 0.6)):
        ctx = contexts(jax.random.PRNGKey(10 + i), jnp.full((64,), t))
        mean, _ = learner.posterior(state, ctx, jnp.ones((64, n)))
        a = learner.act_deterministic(state, jnp.zeros((64, 1)), mean)
        errors.append(float(jnp.mean(jnp.abs(a[:, 0] - t))))
        means.append(np.asarray(mean))
        ctxs.append(ctx)
    return errors, means, ctxs


def test_pearl_learns_a_task_it_can_only_infer_from_its_context():
    """A one-step problem whose reward ``-|a - t|`` hides the task ``t`` (+-0.6): only the
    context (four random actions and their rewards in the same task) tells the two apart, so
    the encoder must learn, from the critic's loss alone, a latent that does.  After 1,500
    updates the deterministic action given a fresh context's posterior mean is within 0.1 of
    ``t`` for both tasks (0.02-0.04 for seeds 0 and 1; a policy blind to the context is 0.6 off
    on average), and the two tasks' posterior means lie apart."""
    from remap_jax.config import SACConfig
    from remap_jax.hparams import PearlHParams, PearlStageHParams, SACHParams

    learner = pearl.make_learner(1, 1, 2, SACConfig(hidden=(32, 32)), encoder_hidden=(32, 32))
    hp = PearlStageHParams(PearlHParams.default(lr_encoder=1e-3), SACHParams.default(lr_actor=1e-3, lr_critic=1e-3, init_alpha=0.05))
    B, N = 128, 4

    def contexts(key, t):  # (B,) tasks -> (B, N, 4) contexts of random actions
        a = jax.random.uniform(key, (*t.shape, N, 1), minval=-1.0, maxval=1.0)
        zero = jnp.zeros_like(a)
        return pearl.transition_rows(zero, a, -jnp.abs(a[..., 0] - t[:, None]), zero)

    def batch(key):
        k_t, k_c, k_a = jax.random.split(key, 3)
        t = jnp.where(jax.random.bernoulli(k_t, 0.5, (B,)), 0.6, -0.6)
        a = jax.random.uniform(k_a, (B, 1), minval=-1.0, maxval=1.0)
        zero, one = jnp.zeros((B, 1)), jnp.ones(B)
        return pearl.ContextBatch(contexts(k_c, t), jnp.ones((B, N)), zero, a, -jnp.abs(a[:, 0] - t), zero, one, 0.0 * one)

    state = _learned(learner, hp, batch, 1500, jax.random.PRNGKey(0))
    errors, means, _ = _bandit_errors(learner, state, contexts, N)
    assert max(errors) < 0.1, errors
    assert np.linalg.norm(means[0].mean(0) - means[1].mean(0)) > 3 * max(means[0].std(0).max(), means[1].std(0).max())


def test_cemrl_learns_a_task_it_can_only_infer_from_its_context_and_its_prior_splits_the_tasks():
    """A one-step problem: the action moves the agent to ``x' = 10 a`` and the reward
    ``-|x' - 10 t|`` hides the task ``t`` (+-0.6: goals at +-6, the simplified agent's scale);
    only the context (four random actions' entries ``(0, 0, r, x', 0)`` in the same task) tells
    the two apart.  The encoder learns from the reconstruction alone (the decoder must predict
    ``r`` from ``(z, a)``; no task labels: ``lambda_y = 0``), SAC on ``(s, z)`` with no gradient
    into it.  After 3,000 updates the deterministic action given a fresh context's posterior
    mean is within 0.1 of ``t`` for both tasks (0.04-0.08 for seeds 0 and 1; a policy blind to
    the context is 0.6 off on average), and the two-component mixture refitted on the latents
    of both tasks' contexts gives each task a component of its own."""
    from remap_jax import dpmm
    from remap_jax.baselines import latent
    from remap_jax.config import DPMMConfig, LatentConfig, SACConfig, env_config
    from remap_jax.hparams import DPMMHParams, MetaHParams, MetaStageHParams, SACHParams
    from remap_jax.meta import label_purity

    cfg = LatentConfig(env_config("simplified"), SACConfig(hidden=(32, 32)), context_len=4, latent_dim=2, gru_hidden=16, decoder_hidden=32,
                       latent_buffer_size=128, dpmm=DPMMConfig(prior="gmm", gmm_k=2, k_max=4, num_batches=2))  # fmt: skip
    learner = latent.make_learner(1, 1, cfg)
    hp = MetaStageHParams(MetaHParams.default(lr_vae=1e-3, lambda_y=0.0),
                          SACHParams.default(lr_actor=1e-3, lr_critic=1e-3, init_alpha=0.05, gamma=0.0), DPMMHParams.default())  # fmt: skip
    B, N = 128, 4

    def reward(a, t):
        return -10.0 * jnp.abs(a[..., 0] - t)

    def entries(a, t):  # actions (..., 1) and their tasks -> (..., 5) entries (0, 0, r, 10 a, 0)
        zero = jnp.zeros_like(a)
        return V.context_row(jnp.concatenate([zero, zero], -1), reward(a, t), jnp.concatenate([10.0 * a, zero], -1))

    def contexts(key, t):  # (B,) tasks -> (B, N, 5) contexts of random actions
        return entries(jax.random.uniform(key, (*t.shape, N, 1), minval=-1.0, maxval=1.0), t[:, None])

    def batch(key):
        k_t, k_c, k_a = jax.random.split(key, 3)
        t = jnp.where(jax.random.bernoulli(k_t, 0.5, (B,)), 0.6, -0.6)
        a = jax.random.uniform(k_a, (B, 1), minval=-1.0, maxval=1.0)
        zero = jnp.zeros((B, 1))
        return pearl.ContextBatch(contexts(k_c, t), jnp.ones((B, N)), zero, a, reward(a, t), zero, 0.0 * t, 0.0 * t,
                                  entries(a, t), (t > 0).astype(jnp.int32))  # fmt: skip

    state = _learned(learner, hp, batch, 3000, jax.random.PRNGKey(0))
    errors, _, ctxs = _bandit_errors(learner, state, contexts, N)
    assert max(errors) < 0.1, errors
    ctx, truth = jnp.concatenate(ctxs), jnp.repeat(jnp.arange(2), 64)
    for k in range(3):  # the prior's first fit and two passes more
        state, _ = learner.refit(state, ctx, jnp.ones((128, N)), hp, jax.random.PRNGKey(20 + k))
    labels = dpmm.predict(state.prior, learner.posterior(state, ctx, jnp.ones((128, N)))[0])
    assert bool(state.fitted) and float(label_purity(labels, truth, 4)) > 0.95 and len(set(np.asarray(labels).tolist())) == 2


def _context_program(method="pearl", num_envs=4, context_len=5, horizon=7, refit_every=5, **sac):
    """A context method (PEARL, or CEMRL with two components) on the simplified agent:
    ``(cfg, program, hparams, module)``."""
    import envs
    from remap_jax.baselines import latent
    from remap_jax.config import DPMMConfig, LatentConfig, PearlConfig, SACConfig, env_config
    from remap_jax.env_train import tracking_metrics
    from remap_jax.hparams import MetaStageHParams, PearlStageHParams

    env_cfg = env_config("simplified", horizon=horizon)
    sac_cfg = SACConfig(
        **{"hidden": (16, 16), "num_envs": num_envs, "batch_size": 8, "replay_size": 64 * num_envs, "prefill_steps": 20, **sac}
    )
    if method == "pearl":
        cfg, module, hp = (
            PearlConfig(env=env_cfg, sac=sac_cfg, latent_dim=2, context_len=context_len, encoder_hidden=(16,)),
            pearl,
            PearlStageHParams.default(),
        )
    else:
        dp = DPMMConfig(prior="gmm", k_max=4, gmm_k=2, num_batches=2, passes=1)
        cfg = LatentConfig(env_cfg, sac_cfg, context_len, latent_dim=2, gru_hidden=8, decoder_hidden=16, latent_buffer_size=32,
                           refit_every=refit_every, dpmm=dp)  # fmt: skip
        module, hp = latent, MetaStageHParams.default()
    env = envs.make_from_config(env_cfg)
    return cfg, module.make_train(lambda n, training: envs.wrap(env, n, auto_reset=training), cfg, tracking_metrics), hp, module


@pytest.mark.parametrize("method", ["pearl", "cemrl"])
def test_context_replay_gives_back_the_window_each_env_acted_on(method):
    """The context the update reads for a replay row (the rows of its env before it, in its
    episode) is exactly the window the env acted on, for PEARL's entries (the transition) and
    CEMRL's (the abstract state's ``(x, v, r, x', v')``): after 20 prefill steps and across
    episode ends (horizon 7, window 5) and the ring's wrap-around (capacity 8 steps), the newest
    step's rows give back the windows before that step, value for value and mask for mask."""
    from remap_jax import replay

    _, prog, hp, _ = _context_program(method, replay_size=4 * 8, refit_every=1)
    state = jax.jit(prog.init)(jax.random.PRNGKey(0), hp)
    assert int(state.buffer.size) == replay.capacity(state.buffer) == 32 and int(state.env_steps) == 80
    fill = []
    for _ in range(9):  # one step at a time: the windows before each step against the rows it wrote
        before_ctx, before_mask = state.ctx, state.mask
        fill.append(int(jnp.sum(before_mask)))
        state, _ = jax.jit(prog.run_chunk, static_argnums=2)(state, hp, 1)
        newest = (state.buffer.insert_pos - 4 + jnp.arange(4)) % 32
        ctx, mask = prog.context_of(state.buffer, newest)
        np.testing.assert_array_equal(np.asarray(mask), np.asarray(before_mask))
        np.testing.assert_array_equal(np.asarray(ctx), np.asarray(before_ctx))
    assert 0 in fill and before_mask.size in fill and any(0 < f < before_mask.size for f in fill)  # empty, partly filled, full
    assert int(state.episodes) > 4  # every env ended episodes along the way
    if method == "cemrl":  # the simplified agent's abstract state is its observation: an entry is (s, r, s') where the episode goes on
        r = replay.gather(state.buffer, jnp.arange(32))
        on = np.asarray(r["done"]) == 0
        assert 0 < on.sum() < 32
        np.testing.assert_allclose(
            np.asarray(r["entry"])[on], np.asarray(V.context_row(r["obs"], r["reward"], r["next_obs"]))[on], rtol=1e-6
        )


# the `fast` preset's learner options (config.presets.FAST_SAC) at this test's sizes
FAST_OPTIONS = dict(critic_hidden=(16, 16), critic_layer_norm=True, policy_delay=2, normalize_observations=True, obs_clip=10.0,
                    flat_optimizer=True, stacked_critics=True)  # fmt: skip


@pytest.mark.parametrize(("method", "recipe"), [("pearl", "plain"), ("cemrl", "plain"), ("pearl", "fast"), ("cemrl", "fast")])
def test_context_method_trains_on_a_task_env_and_evaluates(method, recipe):
    """Chunks of env steps and updates on the simplified agent: every metric finite, the env
    steps and updates counted, the encoder's parameters moved, and the evaluation's return and
    per-step tracking error finite, one value per step of the horizon; CEMRL's prior is fitted
    once per ``refit_every`` env steps (two MemoVB passes in a chunk of 10 steps, 5 apart).
    With the `fast` preset's learner options (LayerNorm critics, delayed actor updates,
    observation statistics, stacked critics) the same holds and the statistics count every
    env step's policy input."""
    fast = recipe == "fast"
    cfg, prog, hp, _ = _context_program(method, grad_updates_per_step=2, **(FAST_OPTIONS if fast else {}))
    state = jax.jit(prog.init)(jax.random.PRNGKey(1), hp)
    first = state.agent
    state, m = jax.jit(prog.run_chunk, static_argnums=2)(state, hp, 10)
    assert int(state.env_steps) == 4 * (20 + 10) and int(state.agent.agent.grad_steps) == 20
    if fast:
        assert int(state.agent.agent.obs_stats.count) == 4 * (20 + 10)
    encoder = {"pearl": lambda s: s.encoder, "cemrl": lambda s: s.vae}[method]
    losses = {"pearl": {"kl", "encoder_loss"}, "cemrl": {"kl", "inference_loss", "mse_reward", "components", "prior_elbo"}}[method]
    assert all(np.isfinite(float(v)) for v in m.values()) and {"critic_loss", "tracking_error", *losses} <= set(m)
    for a, b in zip(jax.tree_util.tree_leaves(encoder(first)), jax.tree_util.tree_leaves(encoder(state.agent)), strict=True):
        assert np.max(np.abs(np.asarray(a) - np.asarray(b))) > 0
    if method == "cemrl":
        assert bool(state.agent.fitted) and int(state.agent.prior.passes) == 2 and not bool(first.fitted)
        with pytest.raises(ValueError, match="refit_every"):
            prog.run_chunk(state, hp, 7)
    ev = jax.jit(prog.evaluate)(state, jax.random.PRNGKey(2))
    assert np.isfinite(float(ev["return"])) and ev["tracking_error_per_step"].shape == (cfg.env.horizon,)


def test_baseline_train_seeds_are_lanes_of_one_program_each_as_its_run_alone(tmp_path):
    """``--seed 1 --seeds 2`` (MELTS, its prior refitted inside the vmapped loop): the metrics
    are logged per seed (``seed1/...``, ``seed2/...``, the two seeds' numbers apart), each
    seed's protocol numbers go to its own ``eval.json`` and into the pooled one's
    ``per_train_seed`` (every seed scored on the draws of ``--seed``), and seed 1's lane trains
    and scores as ``--seed 1`` run alone does."""
    import json

    import baseline_train

    argv = ["--method", "melts", "--agent", "simplified", "--preset", "smoke", "--seed", "1"]
    both = baseline_train.main([*argv, "--seeds", "2", "--out", str(tmp_path / "both")])
    alone = baseline_train.main([*argv, "--out", str(tmp_path / "alone")])
    rows = [json.loads(line) for line in (tmp_path / "both" / "metrics.jsonl").read_text().splitlines()]
    assert {"seed1/critic_loss", "seed2/critic_loss", "seed2/inference_loss", "env_steps"} <= set(rows[-1]) and "critic_loss" not in rows[
        -1
    ]
    assert rows[-1]["env_steps"] == alone["env_steps"] == 4 * (8 + 20) and both["train_seeds"] == ["seed1", "seed2"]
    alone_rows = [json.loads(line) for line in (tmp_path / "alone" / "metrics.jsonl").read_text().splitlines()]
    for k in ("critic_loss", "inference_loss", "tracking_error"):
        np.testing.assert_allclose([r[f"seed1/{k}"] for r in rows], [r[k] for r in alone_rows], rtol=1e-3, atol=1e-5)
        assert all(r[f"seed1/{k}"] != r[f"seed2/{k}"] for r in rows)
    one = json.loads((tmp_path / "both" / "seed1" / "eval.json").read_text())
    headline = ("goal_mse_mean", "goal_mse_final", "vel_mse_mean", "vel_mse_first10", "vel_mse_final")
    np.testing.assert_allclose([one[k] for k in headline], [alone["eval"][k] for k in headline], rtol=1e-3)
    pooled = json.loads((tmp_path / "both" / "eval.json").read_text())
    two = json.loads((tmp_path / "both" / "seed2" / "eval.json").read_text())
    for k in headline:  # every (training, deployment) seed pair weighs the same: the pooled mean is the seeds' mean
        assert pooled[k] == pytest.approx((one[k] + two[k]) / 2) and pooled["per_train_seed"]["seed2"][k] == two[k]


@pytest.mark.parametrize("method", ["pearl", "rl2", "cemrl", "melts"])
def test_baseline_train_stopped_and_resumed_ends_as_the_run_uninterrupted(method, tmp_path):
    """``baseline_train.py --method M --preset smoke`` on the simplified agent: a run stopped
    after its first chunk (``--max-wall-s``) and resumed writes one metrics row per chunk and
    ends with the numbers of the run that was never stopped (its ``result.json`` and its
    protocol ``eval.json``), number for number; with ``--eval-every 2`` the context methods'
    deterministic evaluation is logged after the second chunk only; ``compare.py`` reads the
    ``eval.json``; bad input is refused before anything is written."""
    import json

    import baseline_train

    from remap_jax.config import ConfigError
    from remap_jax.runs import compare

    argv = ["--method", method, "--agent", "simplified", "--preset", "smoke", "--eval-every", "2"]
    whole = baseline_train.main([*argv, "--out", str(tmp_path / "whole")])
    baseline_train.main([*argv, "--out", str(tmp_path / "cut"), "--max-wall-s", "1e-6"])
    rows = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 1
    resumed = baseline_train.main([*argv, "--out", str(tmp_path / "cut"), "--resume"])
    assert (
        {k: v for k, v in resumed.items() if k != "eval"} == {k: v for k, v in whole.items() if k != "eval"}
        and resumed["steps"] == 20
        and resumed["env_steps"] == 4 * ((0 if method == "rl2" else 8) + 20)
    )
    rows = [json.loads(line) for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20]
    assert [("eval_return" in r) for r in rows] == ([False, False] if method == "rl2" else [False, True])
    assert json.loads((tmp_path / "cut" / "result.json").read_text()) == {k: v for k, v in whole.items() if k != "eval"}
    ev = json.loads((tmp_path / "cut" / "eval.json").read_text())  # the protocol's numbers of the finished run
    assert ev["train_wall_s"] > 0 and whole["eval"]["train_wall_s"] > 0  # its seconds of training (the runs' own)
    assert {k: v for k, v in ev.items() if k != "train_wall_s"} == {k: v for k, v in whole["eval"].items() if k != "train_wall_s"}
    assert (
        ev["method"] == method and ev["seeds"] == 2 and ev["horizon"] == 8 and len(ev["per_task"]["velocity_forward"]["mse_per_step"]) == 8
    )
    assert all(np.isfinite(ev[k]) for k in ("goal_mse_mean", "goal_mse_final", "vel_mse_mean", "vel_mse_first10", "vel_mse_final"))
    (tmp_path / "cmp").mkdir()
    compare.compare({f"{method} (smoke)": compare.read_eval(tmp_path / "cut")}, tmp_path / "cmp")
    assert f"| {method} (smoke) |" in (tmp_path / "cmp" / "compare.md").read_text()
    flag, value, named = {
        "pearl": ("--pearl.context-len", "0", "context_len"),
        "rl2": ("--rl2.minibatches", "3", "minibatches"),  # 3 does not divide 4 envs
        "cemrl": ("--cemrl.refit-every", "3", "chunk_steps"),  # a chunk of 10 steps is no whole number of refits
        "melts": ("--melts.latent-buffer-size", "63", "latent_buffer_size"),  # not a multiple of the prior's 2 batches
    }[method]
    with pytest.raises(ConfigError, match=named):
        baseline_train.main([*argv, "--out", str(tmp_path / "bad"), flag, value])
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("method", ["pearl", "cemrl"])
def test_context_protocol_records_are_the_squared_errors_of_a_plain_loop(method):
    """``make_eval``'s records against a plain Python loop over the same episodes (the simplified
    agent, a trained-for-a-chunk learner, 4 episodes with given tasks, 3 records of 2 env steps):
    each record is ``(target - Phi_u(s))^2`` after its env steps, acting on the posterior mean of
    the window so far (PEARL's entries the transitions, CEMRL's ``(x, v, r, x', v')``); nothing
    fell; ``summarize`` reads them without a decoder's accuracy."""
    import envs
    from envs import tasks as T
    from remap_jax.deploy import summarize

    cfg, prog, hp, module = _context_program(method)
    state = jax.jit(prog.run_chunk, static_argnums=2)(jax.jit(prog.init)(jax.random.PRNGKey(3), hp), hp, 5)[0]
    task = T.Task(jnp.arange(4, dtype=jnp.int32), jnp.array([2.0, -3.0, 1.5, -1.0]))
    rec = module.make_eval(cfg, 4, 3, 2)(state.agent, jax.random.PRNGKey(4), task)
    assert rec["sq_error"].shape == (4, 3) and rec["fall_step"].tolist() == [-1] * 4

    stack = envs.wrap(envs.make_from_config(dataclasses.replace(cfg.env, horizon=7)), 4, horizon=7, auto_reset=False)
    s = stack.reset_with_task(jax.random.PRNGKey(4), task)
    width = 2 * stack.observation_size + stack.action_size + 1 if method == "pearl" else V.CONTEXT_WIDTH
    ctx, mask, errors = jnp.zeros((4, cfg.context_len, width)), jnp.zeros((4, cfg.context_len)), []
    for t in range(6):
        z, _ = prog.learner.posterior(state.agent, ctx, mask)
        a = prog.learner.act_deterministic(state.agent, s.obs, z)
        ns = stack.step(s, a)
        if method == "pearl":
            entry = pearl.transition_rows(s.obs, a, ns.reward, ns.obs)
        else:
            entry = V.context_row(jnp.stack(stack.abstract_state(s), -1), ns.reward, jnp.stack(stack.abstract_state(ns), -1))
        ctx, mask = V.push(ctx, mask, entry)
        s = ns
        x, vx = stack.abstract_state(s)
        if t % 2 == 1:
            errors.append(np.asarray((task.target - jnp.where(jnp.arange(4) >= 2, vx, x)) ** 2))
    np.testing.assert_allclose(np.asarray(rec["sq_error"]), np.stack(errors, axis=1), rtol=1e-5, atol=1e-6)
    ev = summarize(jax.tree_util.tree_map(lambda v: np.asarray(v)[None], rec))
    assert "task_accuracy" not in ev and "accuracy" not in ev["per_task"]["goal_forward"]
    np.testing.assert_allclose(ev["goal_mse_final"], np.mean(errors[-1][:2]), rtol=1e-6)
    np.testing.assert_allclose(ev["vel_mse_mean"], np.mean([e[2:] for e in errors]), rtol=1e-6)


def test_rl2_advantages_run_across_episode_ends_and_stop_at_trial_ends_by_hand():
    """Three steps, gamma 0.5, lambda 0.5, values (1, 2, 3) and 4 after: with no trial end,
    delta = (1 + 1 - 1, 0 + 1.5 - 2, 2 + 2 - 3) = (1, -0.5, 1) and A = (1 - 0.125 + 0.0625,
    -0.5 + 0.25, 1) = (0.9375, -0.25, 1); with the trial ending at step 1, delta_1 = 0 - 2 and
    A = (1 - 0.5, -2, 1) = (0.5, -2, 1).  Returns are A + V."""
    r, v, last = jnp.array([1.0, 0.0, 2.0]), jnp.array([1.0, 2.0, 3.0]), jnp.array(4.0)
    adv, ret = rl2.trial_advantages(r, v, last, jnp.array([0, 0, 0]), 0.5, 0.5)
    np.testing.assert_allclose(np.asarray(adv), [0.9375, -0.25, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), [1.9375, 1.75, 4.0], rtol=1e-6)
    adv, _ = rl2.trial_advantages(r, v, last, jnp.array([0, 1, 0]), 0.5, 0.5)
    np.testing.assert_allclose(np.asarray(adv), [0.5, -2.0, 1.0], rtol=1e-6)


def test_ppo_loss_clips_the_ratio_by_hand():
    """Ratios e^0.5 = 1.65 (advantage +1: clipped to 1.2) and e^-0.5 = 0.61 (advantage -2: the
    clip at 0.8 gives -1.6, below -1.21, so -1.6 is kept): policy loss -(1.2 - 1.6) / 2 = 0.2;
    value loss ((1 - 0)^2 + (2 - 4)^2) / 2 = 2.5; entropy 0.3: loss 0.2 + 0.5 * 2.5 - 0.1 * 0.3."""
    loss, info = rl2.ppo_loss(jnp.array([0.5, -0.5]), jnp.zeros(2), jnp.array([1.0, -2.0]), jnp.array([1.0, 2.0]), jnp.array([0.0, 4.0]),
                              jnp.array([0.3, 0.3]), 0.2, 0.5, 0.1)  # fmt: skip
    np.testing.assert_allclose(float(info["policy_loss"]), 0.2, rtol=1e-6)
    np.testing.assert_allclose(float(info["value_loss"]), 2.5, rtol=1e-6)
    np.testing.assert_allclose(float(loss), 0.2 + 1.25 - 0.03, rtol=1e-6)
    assert float(info["clip_fraction"]) == 1.0


def _rl2_program(env_tasks=None, **kw):
    import envs
    from remap_jax.config import RL2Config, env_config
    from remap_jax.env_train import tracking_metrics

    if env_tasks is None:
        env_cfg = env_config("simplified", horizon=5)
        base = {"num_envs": 4, "hidden": 8, "head_hidden": (8,), "rollout_len": 24, "epochs": 2, "minibatches": 2}
    else:  # the learning test's size
        env_cfg = env_config("simplified", horizon=50, tasks=env_tasks)
        base = {
            "num_envs": 16,
            "hidden": 32,
            "head_hidden": (32,),
            "rollout_len": 50,
            "epochs": 4,
            "minibatches": 2,
            "lr": 1e-3,
            "episodes_per_trial": 1,
        }
    cfg = RL2Config(**{"env": env_cfg, **base, **kw})
    env = envs.make_from_config(env_cfg)
    return cfg, rl2.make_train(lambda n: envs.wrap(env, n, auto_reset=False), cfg, tracking_metrics)


def test_rl2_rollout_keeps_a_task_for_a_trial_and_replays_to_its_own_values():
    """24 steps of 4 envs, episodes of 5 steps, trials of 2 episodes: a trial ends at every
    second episode end (steps 9 and 19), the task changes only right after one and holds
    across the episode end inside a trial, and the env runs the trial's task; the rollout's
    values and log-probabilities are those of the network unrolled again from the rollout's
    first hidden state over the stored inputs (what the PPO loss recomputes)."""
    _, prog = _rl2_program()
    st = jax.jit(prog.init)(jax.random.PRNGKey(0))
    h0 = st.h
    st, traj = jax.jit(prog.rollout)(st)
    ends = np.asarray(traj["trial_end"])
    assert [t for t in range(24) if ends[t].all()] == [9, 19] and not ends[[t for t in range(24) if t not in (9, 19)]].any()
    target = np.asarray(traj["target"])
    changed = [t for t in range(1, 24) if (target[t] != target[t - 1]).any()]
    assert changed and set(changed) <= {10, 20} and (target[4] == target[5]).all() and (target[14] == target[15]).all()
    np.testing.assert_array_equal(np.asarray(st.env_state.info["target"]), np.asarray(st.task.target))
    _, (mean, log_std, value) = jax.lax.scan(lambda h, inp: prog.net.apply(st.params, h, inp), h0, traj["inp"])
    np.testing.assert_allclose(np.asarray(value), np.asarray(traj["value"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rl2.gaussian_logp(traj["action"], mean, log_std)), np.asarray(traj["logp"]), rtol=1e-5, atol=1e-5)
    assert np.asarray(traj["inp"].trial_start)[[0, 10, 20]].all()


def test_rl2_update_steps_ppo_and_counts():
    """Two updates: every metric finite, every parameter moved (the core, both heads, the
    log-std), env steps and updates counted (2 x 24 x 4)."""
    _, prog = _rl2_program()
    st = jax.jit(prog.init)(jax.random.PRNGKey(1))
    first = st.params
    update = jax.jit(prog.update)
    for _ in range(2):
        st, m = update(st)
    assert int(st.env_steps) == 2 * 24 * 4 and int(st.updates) == 2
    assert all(np.isfinite(float(v)) for v in m.values()) and {"policy_loss", "value_loss", "tracking_error", "reward"} <= set(m)
    assert 0.0 <= float(m["clip_fraction"]) <= 1.0
    moved = [
        np.max(np.abs(np.asarray(a) - np.asarray(b)))
        for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(st.params), strict=True)
    ]
    assert min(moved) > 0


def test_rl2_learns_a_direction_it_can_only_infer_from_its_rewards():
    """The simplified agent on velocity targets of +2 or -2 (+-0.1) m/s, the task not observed:
    a policy without memory cannot beat a tracking error of 2 (standing still), while RL2's core
    can read the direction off the rewards of the first steps.  Three seeds (vmapped), 800 PPO
    updates each (16 envs, 50 steps an episode): at least two end with a training tracking error
    below 0.6, from about 3.5-4 at the start (measured with this suite's XLA flags: 0.15 and 0.30
    for seeds 2 and 1; seed 0 stalls near 1.1-1.9)."""
    from remap_jax.config import TaskConfig

    tasks = TaskConfig(velocity_forward=(1.9, 2.1), velocity_backward=(-2.1, -1.9), enabled=("velocity_forward", "velocity_backward"))
    _, prog = _rl2_program(env_tasks=tasks)

    @jax.jit
    @jax.vmap
    def run(key):
        return jax.lax.scan(lambda s, _: prog.update(s), prog.init(key), None, length=800)[1]["tracking_error"]

    te = np.asarray(run(jax.vmap(jax.random.PRNGKey)(jnp.arange(3))))
    start, end = te[:, :5].mean(axis=1), te[:, -10:].mean(axis=1)
    assert np.all(start > 3.0) and np.sum(end < 0.6) >= 2, (start, end)


def test_rl2_protocol_records_the_trials_last_episode_as_a_plain_loop_does():
    """``rl2.make_eval`` against a plain loop: per env a trial of two 6-step episodes of its task
    (the mean action, the hidden state and the previous step carried into the second episode,
    whose first input says the previous episode ended), records every 3 steps of the second
    episode only."""
    import envs
    from envs import tasks as T

    cfg, prog = _rl2_program()
    params = jax.jit(prog.init)(jax.random.PRNGKey(5)).params
    task = T.Task(jnp.arange(4, dtype=jnp.int32), jnp.array([2.0, -3.0, 1.5, -1.0]))
    key = jax.random.PRNGKey(6)
    rec = rl2.make_eval(cfg, 4, 2, 3)(params, key, task)
    assert rec["sq_error"].shape == (4, 2) and rec["fall_step"].tolist() == [-1] * 4

    stack = envs.wrap(envs.make_from_config(dataclasses.replace(cfg.env, horizon=7)), 4, horizon=7, auto_reset=False)
    h, pa, pr, pd = rl2.initial_hidden((4,), cfg.hidden), jnp.zeros((4, stack.action_size)), jnp.zeros(4), jnp.zeros(4)
    errors = []
    for e, k in enumerate(jax.random.split(key, cfg.episodes_per_trial)):
        s = stack.reset_with_task(k, task)
        for t in range(6):
            start = jnp.full((4,), e == 0 and t == 0)
            h, (mean, _, _) = prog.net.apply(params, h, rl2.StepInput(s.obs, pa, pr, pd, start))
            s = stack.step(s, jnp.clip(mean, -1.0, 1.0))
            pa, pr, pd = mean, s.reward, jnp.ones(4) if t == 5 else s.done
            x, vx = stack.abstract_state(s)
            if e == cfg.episodes_per_trial - 1 and t % 3 == 2:
                errors.append(np.asarray((task.target - jnp.where(jnp.arange(4) >= 2, vx, x)) ** 2))
    np.testing.assert_allclose(np.asarray(rec["sq_error"]), np.stack(errors, axis=1), rtol=1e-5, atol=1e-6)
