"""Replay buffer, SAC networks and losses against hand computation, and a critic probe."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from remap_jax import replay
from remap_jax.sac import losses as L
from remap_jax.sac.networks import Actor, TwinCritic, mean_action, sample_action


def test_replay_wraps_around_and_samples_filled_rows():
    buf = replay.init({"x": jnp.zeros(()), "y": jnp.zeros(2, jnp.int32)}, capacity=5)
    buf = replay.add(buf, {"x": jnp.arange(3.0), "y": jnp.ones((3, 2), jnp.int32)})
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    s = replay.sample(buf, jax.random.PRNGKey(0), 2000)
    assert set(np.unique(np.asarray(s["x"]))) == {0.0, 1.0, 2.0}
    buf = replay.add(buf, {"x": jnp.arange(3.0, 7.0), "y": 2 * jnp.ones((4, 2), jnp.int32)})
    np.testing.assert_array_equal(buf.data["x"], [5.0, 6.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(buf.data["y"][:, 0], [2, 2, 1, 2, 2])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 2
    counts = np.bincount(np.asarray(replay.sample(buf, jax.random.PRNGKey(1), 50000)["x"]).astype(int) - 2, minlength=5)
    np.testing.assert_allclose(counts / counts.sum(), 0.2, atol=0.01)
    with pytest.raises(ValueError, match="does not fit"):
        replay.add(buf, {"x": jnp.zeros(6), "y": jnp.zeros((6, 2), jnp.int32)})


def test_squashed_gaussian_log_prob_by_hand():
    actor = Actor(hidden=(), action_size=2, std_head="tanh_log_std")
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros(3))
    obs = jnp.array([0.3, -0.7, 1.1])
    a, logp = sample_action(actor, params, obs, jax.random.PRNGKey(5))
    mean, log_std = (np.asarray(v, np.float64) for v in actor.apply(params, obs))
    u = np.arctanh(np.asarray(a, np.float64))
    std = np.exp(log_std)
    hand = np.sum(-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2))
    assert float(logp) == pytest.approx(hand, rel=1e-4, abs=1e-4)
    np.testing.assert_allclose(mean_action(actor, params, obs), np.tanh(mean), rtol=1e-6)


@pytest.mark.parametrize("head", ["tanh_log_std", "softplus"])
def test_actor_std_heads_by_hand(head):
    """Each std head maps the raw output ``x`` as its docstring says (std 0.22 / 0.69 at x = 0)."""
    actor = Actor(hidden=(), action_size=2, std_head=head)
    kernel = jnp.array([[0.4, -0.2, 0.0, 1.5]])  # mean outputs, then the two raw scale outputs
    params = {"params": {"MLP_0": {"Dense_0": {"kernel": kernel, "bias": jnp.zeros(4)}}}}
    mean, log_std = actor.apply(params, jnp.ones(1))
    raw = np.array([0.0, 1.5])
    std = np.log1p(np.exp(raw)) + 1e-3 if head == "softplus" else np.exp(-5.0 + 3.5 * (np.tanh(raw) + 1.0))
    np.testing.assert_allclose(mean, [0.4, -0.2], rtol=1e-6)
    np.testing.assert_allclose(np.exp(log_std), std, rtol=1e-5)
    with pytest.raises(ValueError, match="unknown std_head 'exp'"):
        Actor(hidden=(), action_size=2, std_head="exp").init(jax.random.PRNGKey(0), jnp.zeros(1))


def _linear_critic(w0, w1, b):
    """Twin critic params with no hidden layer: Q_i(s, a) = w_i . [s, a] + b_i."""
    return {
        "params": {f"q{i}": {"Dense_0": {"kernel": jnp.asarray(w)[:, None], "bias": jnp.array([b[i]])}} for i, w in enumerate((w0, w1))}
    }


def test_critic_actor_alpha_losses_by_hand():
    actor, critic = Actor(hidden=(), action_size=1, std_head="tanh_log_std"), TwinCritic(hidden=())
    actor_params = actor.init(jax.random.PRNGKey(1), jnp.zeros(2))
    cp = _linear_critic([1.0, -1.0, 0.5], [0.5, 2.0, -1.0], [0.1, -0.2])
    tp = _linear_critic([0.8, -0.5, 0.2], [1.0, 1.0, 1.0], [0.0, 0.3])
    t = L.Transition(
        obs=jnp.array([[0.5, 1.0], [-1.0, 0.2], [0.3, 0.3]]),
        action=jnp.array([[0.2], [-0.4], [0.9]]),
        reward=jnp.array([1.0, -0.5, 2.0]),
        next_obs=jnp.array([[0.1, 0.0], [2.0, -1.0], [0.0, 0.5]]),
        done=jnp.array([0.0, 1.0, 1.0]),
        truncation=jnp.array([0.0, 0.0, 1.0]),  # row 1 terminated, row 2 was cut by the horizon
    )
    log_alpha, gamma, key = jnp.log(0.2), jnp.float32(0.9), jax.random.PRNGKey(3)
    loss, info = L.critic_loss(cp, tp, actor_params, log_alpha, t, key, gamma, actor, critic)
    na, nlogp = (np.asarray(v, np.float64) for v in sample_action(actor, actor_params, t.next_obs, key))

    def weights(p):
        dense = [p["params"][f"q{i}"]["Dense_0"] for i in range(2)]
        return np.stack([np.asarray(d["kernel"])[:, 0] for d in dense]), np.array([float(d["bias"][0]) for d in dense])

    (wt, bt), (wc, bc) = weights(tp), weights(cp)
    x_next = np.concatenate([np.asarray(t.next_obs), na], axis=1)
    q_next = np.min(x_next @ wt.T + bt, axis=1)
    disc = 0.9 * np.array([1.0, 0.0, 1.0])
    y = np.asarray(t.reward) + disc * (q_next - 0.2 * nlogp)
    q = np.concatenate([np.asarray(t.obs), np.asarray(t.action)], axis=1) @ wc.T + bc
    hand = 0.5 * np.mean(np.sum((q - y[:, None]) ** 2, axis=1))
    assert float(loss) == pytest.approx(hand, rel=1e-5)
    assert float(info["target_mean"]) == pytest.approx(y.mean(), rel=1e-5)

    a_loss, (_, a_logp) = L.actor_loss(actor_params, cp, log_alpha, t, key, actor, critic)
    a, logp = (np.asarray(v, np.float64) for v in sample_action(actor, actor_params, t.obs, key))
    qa = np.min(np.concatenate([np.asarray(t.obs), a], axis=1) @ wc.T + bc, axis=1)
    assert float(a_loss) == pytest.approx(np.mean(0.2 * logp - qa), rel=1e-5)
    np.testing.assert_allclose(np.asarray(a_logp), logp, rtol=1e-5)  # the sample the temperature is fitted on

    # temperature: entropy below a high target -> the gradient raises log alpha
    al, _ = L.alpha_loss(log_alpha, jnp.asarray(logp, jnp.float32), jnp.float32(5.0))
    assert float(al) == pytest.approx(np.mean(0.2 * (-logp - 5.0)), rel=1e-5)
    g = jax.grad(lambda la: L.alpha_loss(la, jnp.asarray(logp, jnp.float32), jnp.float32(5.0))[0])(log_alpha)
    assert float(g) < 0


def test_polyak():
    out = L.polyak({"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, 6.0])}, jnp.float32(0.25))
    np.testing.assert_allclose(out["w"], [1.5, 3.0])


def test_critic_probe_converges_to_discounted_constant_reward():
    """Constant reward r = 1, never terminating, gamma = 0.9: Q -> r / (1 - gamma) = 10 (within 5%);
    the same data marked as terminating every step must give Q -> r = 1."""
    actor, critic = Actor(hidden=(16,), action_size=1, std_head="tanh_log_std"), TwinCritic(hidden=(32, 32))
    k = jax.random.PRNGKey(0)
    actor_params = actor.init(k, jnp.zeros(2))
    obs = jax.random.normal(k, (256, 2))
    opt = optax.adam(3e-3)

    def run(done):
        t = L.Transition(obs, jnp.zeros((256, 1)), jnp.ones(256), jax.random.normal(jax.random.PRNGKey(1), (256, 2)), done, jnp.zeros(256))
        cp = critic.init(k, jnp.zeros(2), jnp.zeros(1))

        def step(carry, key):
            cp, tp, os = carry
            g, _ = jax.grad(L.critic_loss, has_aux=True)(cp, tp, actor_params, jnp.float32(-20.0), t, key, jnp.float32(0.9), actor, critic)
            upd, os = opt.update(g, os)
            cp = optax.apply_updates(cp, upd)
            return (cp, L.polyak(tp, cp, jnp.float32(0.05)), os), ()

        (cp, _, _), _ = jax.lax.scan(step, (cp, cp, opt.init(cp)), jax.random.split(k, 3000))
        return critic.apply(cp, obs, jnp.zeros((256, 1)))

    q = jax.jit(run)(jnp.zeros(256))
    assert float(jnp.mean(q)) == pytest.approx(10.0, rel=0.05)
    q_term = jax.jit(run)(jnp.ones(256))
    assert float(jnp.mean(q_term)) == pytest.approx(1.0, rel=0.05)


def test_replay_add_masked_packs_valid_rows_and_wraps():
    buf = replay.init({"x": jnp.zeros(())}, 4)
    buf = replay.add_masked(buf, {"x": jnp.array([1.0, 2.0, 3.0])}, jnp.array([True, False, True]))
    np.testing.assert_array_equal(buf.data["x"], [1, 3, 0, 0])
    assert int(buf.size) == 2 and int(buf.insert_pos) == 2
    buf = replay.add_masked(buf, {"x": jnp.array([4.0, 5.0, 6.0])}, jnp.array([True, True, True]))
    np.testing.assert_array_equal(buf.data["x"], [6, 3, 4, 5])
    assert int(buf.size) == 4 and int(buf.insert_pos) == 1
    same = replay.add_masked(buf, {"x": jnp.array([7.0, 8.0, 9.0])}, jnp.zeros(3, bool))
    np.testing.assert_array_equal(same.data["x"], buf.data["x"])


def test_flat_optimizer_unroll_and_stacked_critics_change_speed_not_numbers():
    """``flat_optimizer`` (Adam over raveled parameters), ``update_unroll`` and
    ``stacked_critics`` (started from the default run's critics, stacked) give the updates of
    the default layout: Adam is elementwise, unrolling only reorders the loop's code, and the
    stacked ensemble computes the same two networks."""
    import dataclasses

    from jax.flatten_util import ravel_pytree

    from remap_jax.config import SACConfig
    from remap_jax.hparams import SACHParams
    from remap_jax.sac.agent import make_agent, optimizers
    from remap_jax.sac.networks import stack_critics
    from remap_jax.sac.train import update_scan

    def unstack(p):
        return {"params": {f"q{i}": jax.tree_util.tree_map(lambda x, i=i: x[i], p["params"]["qs"]) for i in range(2)}}

    k = jax.random.split(jax.random.PRNGKey(0), 6)
    n, hp = 256, SACHParams.default()
    data = L.Transition(jax.random.normal(k[0], (n, 3)), jax.random.uniform(k[1], (n, 2), minval=-1, maxval=1), jax.random.normal(k[2], (n,)),
                      jax.random.normal(k[3], (n, 3)), jnp.zeros(n), jnp.zeros(n))  # fmt: skip
    buf = replay.add(replay.init(jax.tree_util.tree_map(lambda x: x[0], data), n), data)
    base = SACConfig(hidden=(8, 8), batch_size=32, grad_updates_per_step=4)
    params = {}
    init = make_agent(3, 2, base).init(k[4], hp)
    stacked = stack_critics(init.critic_params)
    for name, cfg in {"default": base, "flat": dataclasses.replace(base, flat_optimizer=True),
                      "unrolled": dataclasses.replace(base, update_unroll=4),
                      "stacked": dataclasses.replace(base, stacked_critics=True, flat_optimizer=True)}.items():  # fmt: skip
        agent = make_agent(3, 2, cfg)
        start = agent.init(k[4], hp)
        if cfg.stacked_critics:
            start = start._replace(critic_params=stacked, target_params=stacked, critic_opt=optimizers(hp, True)[1].init(stacked))
        state, _ = jax.jit(lambda s, key, a=agent, c=cfg: update_scan(a, c, s, buf, hp, key))(start, k[5])
        critic, target = state.critic_params, state.target_params
        if cfg.stacked_critics:
            critic, target = unstack(critic), unstack(target)
        params[name] = ravel_pytree((state.actor_params, critic, target, state.log_alpha))[0]
    moved = params["default"] - ravel_pytree((init.actor_params, init.critic_params, init.target_params, init.log_alpha))[0]
    assert float(jnp.max(jnp.abs(moved))) > 1e-4  # the four updates did change the parameters
    np.testing.assert_allclose(params["flat"], params["default"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(params["unrolled"], params["default"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(params["stacked"], params["default"], rtol=1e-5, atol=1e-6)


def test_update_scan_is_its_updates_one_at_a_time():
    """``update_scan`` draws all its batches in one sample and normalises them once; replaying
    that sample's batches through ``update`` one by one (same keys, same statistics) must give
    the same parameters and the mean of the per-update metrics."""
    from jax.flatten_util import ravel_pytree

    from remap_jax.config import SACConfig
    from remap_jax.hparams import SACHParams
    from remap_jax.sac.agent import make_agent
    from remap_jax.sac.train import update_scan

    k = jax.random.split(jax.random.PRNGKey(2), 6)
    n, hp = 128, SACHParams.default()
    data = L.Transition(3.0 + 2.0 * jax.random.normal(k[0], (n, 3)), jax.random.uniform(k[1], (n, 2), minval=-1, maxval=1),
                        jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, 3)), jnp.zeros(n), jnp.zeros(n))  # fmt: skip
    buf = replay.add(replay.init(jax.tree_util.tree_map(lambda x: x[0], data), n), data)
    cfg = SACConfig(hidden=(8,), batch_size=16, grad_updates_per_step=3, normalize_observations=True)
    agent = make_agent(3, 2, cfg)
    start = agent.observe(agent.init(k[4], hp), data.obs)  # statistics far from (0, 1): normalising matters
    scanned, m = jax.jit(lambda s: update_scan(agent, cfg, s, buf, hp, k[5]))(start)

    k_s, k_up = jax.random.split(k[5])
    rows = replay.sample(buf, k_s, 3 * 16)
    state, infos = start, []
    for i, key in enumerate(jax.random.split(k_up, 3)):
        state, info = agent.update(state, jax.tree_util.tree_map(lambda x, i=i: x[16 * i : 16 * (i + 1)], rows), hp, key)
        infos.append(info)
    flat = ravel_pytree((state.actor_params, state.critic_params, state.target_params, state.log_alpha))[0]
    np.testing.assert_allclose(ravel_pytree((scanned.actor_params, scanned.critic_params, scanned.target_params, scanned.log_alpha))[0],
                               flat, rtol=1e-5, atol=1e-6)  # fmt: skip
    assert int(scanned.grad_steps) == 3
    for name in ("critic_loss", "actor_loss", "alpha_loss", "entropy"):
        assert float(m[name]) == pytest.approx(np.mean([float(i[name]) for i in infos]), rel=1e-4, abs=1e-6)


def test_obs_clip_bounds_a_dimension_that_was_constant_until_now():
    """``obs_clip``: the normalised observation ``(obs - mean) / std`` clipped to ``+-obs_clip``.
    A dimension that was 0 in every observation so far (a command channel no episode has used)
    has brax's floor std 1e-6, so a first value of -2 normalises to -2e6 unclipped (the input
    that sent a small learner's critic target to NaN) and to -10 at ``obs_clip=10``; the other
    dimensions, by hand from the data's mean and (population) std, are the same either way."""
    from remap_jax.config import ConfigError, SACConfig, validate
    from remap_jax.hparams import SACHParams
    from remap_jax.sac.agent import make_agent

    seen = jnp.asarray([[1.0, 0.0], [3.0, 0.0], [5.0, 0.0], [7.0, 0.0]])  # column 0: mean 4, std sqrt(5)
    obs = jnp.asarray([[4.0 + 2.0 * np.sqrt(5.0), -2.0], [4.0 - 30.0 * np.sqrt(5.0), 0.0]])
    out = {}
    for clip in (0.0, 10.0):
        agent = make_agent(2, 1, SACConfig(hidden=(4,), normalize_observations=True, obs_clip=clip))
        state = agent.observe(agent.init(jax.random.PRNGKey(0), SACHParams.default()), seen)
        out[clip] = np.asarray(agent.normalize(state, obs))
    np.testing.assert_allclose(out[0.0], [[2.0, -2e6], [-30.0, 0.0]], rtol=1e-5)
    np.testing.assert_allclose(out[10.0], [[2.0, -10.0], [-10.0, 0.0]], rtol=1e-5)
    with pytest.raises(ConfigError, match="obs_clip"):
        validate(SACConfig(obs_clip=-1.0))


@pytest.mark.parametrize("mask", [None, (1.0, 0.0, 1.0)])
def test_prefill_actions_are_uniform_or_the_initial_policy(mask):
    """``act_prefill``: uniform on [-1, 1] with masked dimensions 0 (``prefill_policy="uniform"``),
    or exactly ``act`` of the state's policy (``"initial"``, brax's prefill)."""
    from remap_jax.config import SACConfig
    from remap_jax.hparams import SACHParams
    from remap_jax.sac.agent import make_agent

    mask = None if mask is None else jnp.asarray(mask)
    obs, key = jax.random.normal(jax.random.PRNGKey(0), (4096, 5)), jax.random.PRNGKey(1)
    uniform = make_agent(5, 3, SACConfig(hidden=(8,)), mask)
    state = uniform.init(jax.random.PRNGKey(2), SACHParams.default())
    a = np.asarray(uniform.act_prefill(state, obs, key))
    expect = np.asarray(jax.random.uniform(key, (4096, 3), minval=-1.0, maxval=1.0)) * (1.0 if mask is None else np.asarray(mask))
    np.testing.assert_array_equal(a, expect)
    kept = [0, 1, 2] if mask is None else [0, 2]
    np.testing.assert_allclose(a[:, kept].std(0), 1 / np.sqrt(3), atol=0.02)
    initial = make_agent(5, 3, SACConfig(hidden=(8,), prefill_policy="initial"), mask)
    np.testing.assert_array_equal(initial.act_prefill(state, obs, key), initial.act(state, obs, key))
