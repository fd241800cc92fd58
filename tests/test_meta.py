"""Task inference: loss terms by hand, the encoder mask, no SAC gradient into the encoder."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax import dpmm
from remap_jax import vae as V
from remap_jax.config import ConfigError, DeployConfig, DPMMConfig, SACConfig, low_level_preset, meta_preset, validate
from remap_jax.deploy import make_deploy
from remap_jax.hparams import MetaHParams, MetaStageHParams, SACHParams
from remap_jax.meta import (
    component_task_counts,
    label_purity,
    make_meta,
    oracle_input,
    policy_latent,
    policy_state,
    target_r2,
    target_unit,
)
from remap_jax.sac import losses as L
from remap_jax.sac.agent import make_agent

HP = MetaHParams.default(lambda_s=0.5, lambda_r=0.25, lambda_y=0.1, beta_kl=0.01)


def test_reconstruction_loss_by_hand():
    s_hat, s_next = jnp.array([[1.0, 0.0]]), jnp.array([[0.0, 3.0]])
    r_hat, r = jnp.array([2.0]), jnp.array([-3.0])
    logits, y = jnp.array([[0.0, 0.0, jnp.log(2.0), 0.0]]), jnp.array([2])
    loss, info = V.reconstruction_loss((s_hat, r_hat, logits), s_next, r, y, HP)
    mse_s = ((1.0 / 10) ** 2 + (3.0 / 3) ** 2) / 2  # scaled by CONTEXT_SCALE (10 for x, 3 for v)
    mse_r = (5.0 / 10) ** 2
    ce = -np.log(2.0 / 5.0)
    np.testing.assert_allclose([info["mse_state"], info["mse_reward"], info["ce_task"]], [mse_s, mse_r, ce], rtol=1e-6)
    np.testing.assert_allclose(loss, 0.5 * mse_s + 0.25 * mse_r + 0.1 * ce, rtol=1e-6)
    assert float(info["task_accuracy"]) == 1.0


def test_target_head_reads_z_alone_and_its_loss_by_hand():
    """``target_head``: ``L_rec`` gains ``lambda_m MSE(m_hat, target / max|range|)`` (by hand), the
    head sees ``z`` only (``a`` and ``s`` leave it unchanged), its loss reaches the encoder, and a
    decoder without the head keeps the paper's three outputs and parameters."""
    ranges = ((0.0, 10.0), (-10.0, 0.0), (0.5, 3.0), (-3.0, -0.5))
    np.testing.assert_allclose(target_unit(jnp.array([0, 1, 3]), jnp.array([4.0, -2.5, -1.5]), ranges), [0.4, -0.25, -0.5], rtol=1e-6)
    three = (jnp.array([[1.0, 0.0]]), jnp.array([2.0]), jnp.array([[0.0, 0.0, jnp.log(2.0), 0.0]]))
    args = (jnp.array([[0.0, 3.0]]), jnp.array([-3.0]), jnp.array([2]))
    base, _ = V.reconstruction_loss(three, *args, HP)
    loss, info = V.reconstruction_loss((*three, jnp.array([0.2])), *args, HP, target=jnp.array([0.5]))
    np.testing.assert_allclose(info["mse_target"], 0.3**2, rtol=1e-5)
    np.testing.assert_allclose(loss, base + 1.0 * 0.3**2, rtol=1e-6)  # lambda_m = 1 by default
    with pytest.raises(ValueError, match="target"):
        V.reconstruction_loss((*three, jnp.array([0.2])), *args, HP)

    cfg = dataclasses.replace(meta_preset("smoke"), target_head=True)
    vae, plain = V.make_vae(cfg), V.make_vae(meta_preset("smoke"))
    ctx, mask = jax.random.normal(jax.random.PRNGKey(0), (4, cfg.context_len, 5)), jnp.ones((4, cfg.context_len))
    a, s = jnp.zeros((4, 1)), jax.random.normal(jax.random.PRNGKey(1), (4, 2))
    params = vae.init(jax.random.PRNGKey(2), ctx, mask, a, s, jax.random.PRNGKey(3))
    p_plain = plain.init(jax.random.PRNGKey(2), ctx, mask, a, s, jax.random.PRNGKey(3))
    assert set(params["params"]["decoder"]) - set(p_plain["params"]["decoder"]) == {"target_0", "target_1", "target_out"}
    z = jax.random.normal(jax.random.PRNGKey(4), (4, cfg.latent_dim))
    out = vae.apply(params, z, a, s, method=V.VAE.decode)
    assert len(out) == 4 and len(plain.apply(p_plain, z, a, s, method=V.VAE.decode)) == 3
    np.testing.assert_array_equal(out[3], vae.apply(params, z, a + 1.0, s * 5.0, method=V.VAE.decode)[3])
    assert not np.allclose(out[3], vae.apply(params, z + 1.0, a, s, method=V.VAE.decode)[3])
    batch = {"ctx": ctx, "mask": mask, "action": a, "obs": s, "next_obs": s, "reward": jnp.zeros(4), "task_id": jnp.zeros(4, jnp.int32),
             "target_unit": jnp.full((4,), 0.7)}  # fmt: skip
    prior = dpmm.init(jax.random.PRNGKey(5), cfg.dpmm, jax.random.normal(jax.random.PRNGKey(5), (64, cfg.latent_dim)))
    hp_m = MetaHParams.default(lambda_s=0.0, lambda_r=0.0, lambda_y=0.0, beta_kl=0.0)  # the head's term alone
    g = jax.grad(lambda p: V.inference_loss(p, vae, batch, prior, jnp.array(False), hp_m, jax.random.PRNGKey(6))[0])(params)
    assert float(jnp.max(jnp.abs(g["params"]["encoder"]["Dense_0"]["kernel"]))) > 0

    # policy_input = "latent_head": the policy reads (z, m_hat(z)); it needs the head; it deploys
    lh = dataclasses.replace(cfg, policy_input="latent_head")
    np.testing.assert_allclose(policy_latent(vae, params, z, lh), jnp.concatenate([z, out[3][:, None]], -1), rtol=1e-6)
    np.testing.assert_array_equal(policy_latent(vae, params, z, cfg), z)
    actor = make_meta(lh).agent.init(jax.random.PRNGKey(7), SACHParams.default()).actor_params
    assert actor["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == 2 + cfg.latent_dim + 1  # (x, v, z, m_hat)
    with pytest.raises(ConfigError, match=r"meta\.policy_input"):
        make_meta(dataclasses.replace(lh, target_head=False))
    make_deploy(lh, low_level_preset("smoke", "halfcheetah"), DeployConfig())  # no refusal


def test_kl_terms_by_hand_and_prior_switch():
    mean, logvar = jnp.array([[1.0, -2.0]]), jnp.log(jnp.array([[0.5, 2.0]]))
    by_hand = 0.5 * ((0.5 + 1 - 1 - np.log(0.5)) + (2.0 + 4 - 1 - np.log(2.0)))
    np.testing.assert_allclose(V.kl_standard_normal(mean, logvar), [by_hand], rtol=1e-6)
    z = jnp.concatenate(
        [jax.random.normal(jax.random.PRNGKey(0), (200, 2)) * 0.1 + 3, jax.random.normal(jax.random.PRNGKey(1), (200, 2)) * 0.1 - 3]
    )
    state, _ = dpmm.fit(jax.random.PRNGKey(2), z, DPMMConfig(k_max=6))
    np.testing.assert_allclose(V.prior_kl(mean, logvar, state, jnp.array(False)), [by_hand], rtol=1e-6)
    np.testing.assert_allclose(V.prior_kl(mean, logvar, state, jnp.array(True)), dpmm.mixture_kl(mean, logvar, state), rtol=1e-6)


def test_dpmm_is_fitted_on_posterior_samples_so_an_unused_dimension_keeps_the_kl_bounded():
    """The latent buffer holds samples z ~ q(z|c): for copies of one context their mean and std
    are the encoder's; and why samples: on a dimension with a constant mean and unit posterior
    variance (an unused one), a mixture fitted on the means has a vanishing variance there and
    the KL from the posteriors to it explodes, while one fitted on samples keeps it small."""
    vae = V.VAE(hidden=8, latent_dim=3, decoder_hidden=8)
    ctx = jnp.broadcast_to(jax.random.normal(jax.random.PRNGKey(0), (1, 6, 5)), (8000, 6, 5))
    mask = jnp.ones((8000, 6))
    params = vae.init(jax.random.PRNGKey(1), ctx[:1], mask[:1], jnp.zeros((1, 1)), jnp.zeros((1, 2)), jax.random.PRNGKey(2))
    z = V.latent_samples(vae, params, ctx, mask, jax.random.PRNGKey(3))
    mean, logvar = vae.apply(params, ctx[:1], mask[:1], method=V.VAE.encode)
    np.testing.assert_allclose(z.std(0), np.exp(0.5 * np.asarray(logvar[0])), rtol=0.03)
    np.testing.assert_allclose(z.mean(0), mean[0], atol=0.03 * float(np.exp(0.5 * np.asarray(logvar).max())))

    # posteriors: dim 0 in two tight clusters at +-2, dim 1 unused (mean 0.5, variance 1)
    n, k = 2000, jax.random.split(jax.random.PRNGKey(4), 3)
    mu = jnp.stack([jnp.where(jnp.arange(n) % 2 == 0, 2.0, -2.0) + 0.05 * jax.random.normal(k[0], (n,)), jnp.full((n,), 0.5)], -1)
    lv = jnp.log(jnp.array([0.01, 1.0])) * jnp.ones((n, 2))
    cfg = DPMMConfig(k_max=6)
    on_means, _ = dpmm.fit(k[1], mu, cfg)
    on_samples, _ = dpmm.fit(k[1], V.sample_latent(mu, lv, k[2]), cfg)
    kl_means, kl_samples = float(dpmm.mixture_kl(mu, lv, on_means).mean()), float(dpmm.mixture_kl(mu, lv, on_samples).mean())
    assert kl_samples < 2.0, kl_samples
    assert kl_means > 100.0, kl_means


def test_encoder_mask_ignores_padded_steps_and_push_shifts():
    enc = V.Encoder(hidden=8, latent_dim=3)
    ctx = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 5))
    mask = jnp.array([[0, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1]], jnp.float32)
    params = enc.init(jax.random.PRNGKey(1), ctx, mask)
    junk = ctx.at[0, :3].set(1e3)  # padded entries of env 0 changed
    a, b = enc.apply(params, ctx, mask), enc.apply(params, junk, mask)
    np.testing.assert_array_equal(a[0][0], b[0][0])
    np.testing.assert_array_equal(a[1][0], b[1][0])
    assert not np.allclose(a[0][1], enc.apply(params, ctx.at[1, :3].set(1e3), mask)[0][1])  # unmasked steps matter
    # all-padded context = the GRU's initial state: every env gets the same latent
    empty = enc.apply(params, ctx, jnp.zeros_like(mask))[0]
    np.testing.assert_array_equal(empty[0], empty[1])
    c2, m2 = V.push(ctx, mask, jnp.ones((2, 5)))
    np.testing.assert_array_equal(c2[:, :-1], ctx[:, 1:])
    np.testing.assert_array_equal(c2[:, -1], 1.0)
    np.testing.assert_array_equal(m2, [[0, 0, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1]])


def test_no_gradient_from_sac_losses_reaches_the_encoder():
    """The high-level SAC sees ``(s, sg(z))``: the gradient of its critic and actor losses with
    respect to the encoder parameters is exactly zero."""
    vae = V.VAE(hidden=8, latent_dim=3, decoder_hidden=8)
    ctx, mask = jax.random.normal(jax.random.PRNGKey(0), (4, 6, 5)), jnp.ones((4, 6))
    s, a = jax.random.normal(jax.random.PRNGKey(1), (4, 2)), jnp.zeros((4, 1))
    params = vae.init(jax.random.PRNGKey(2), ctx, mask, a, s, jax.random.PRNGKey(3))
    agent = make_agent(2 + 3, 1, SACConfig(hidden=(8,)))
    ag = agent.init(jax.random.PRNGKey(4), SACHParams.default())

    def sac_losses(p):
        z = jax.lax.stop_gradient(vae.apply(p, ctx, mask, method=V.VAE.encode)[0])
        obs = jnp.concatenate([s, z], -1)
        t = L.Transition(obs, a, jnp.ones(4), obs, jnp.zeros(4), jnp.zeros(4))
        c, _ = L.critic_loss(
            ag.critic_params, ag.target_params, ag.actor_params, ag.log_alpha, t, jax.random.PRNGKey(5), 0.99, agent.actor, agent.critic
        )
        act, _ = L.actor_loss(ag.actor_params, ag.critic_params, ag.log_alpha, t, jax.random.PRNGKey(6), agent.actor, agent.critic)
        return c + act

    g = jax.grad(sac_losses)(params)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(g))
    # and without the stop-gradient it would not be zero: the check can fail
    g_enc = jax.grad(lambda p: jnp.sum(vae.apply(p, ctx, mask, method=V.VAE.encode)[0]))(params)
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree_util.tree_leaves(g_enc))


def test_component_task_counts_and_purity_by_hand():
    labels = jnp.array([0, 0, 0, 2, 2, 5])  # component of each point
    truth = jnp.array([1, 1, 3, 0, 0, 2])  # its task
    counts = np.asarray(component_task_counts(labels, truth, 6))
    expected = np.zeros((6, 4))
    expected[0, 1], expected[0, 3], expected[2, 0], expected[5, 2] = 2, 1, 2, 1
    np.testing.assert_array_equal(counts, expected)
    # majority tasks hold 2 + 2 + 1 of the 6 points
    np.testing.assert_allclose(label_purity(labels, truth, 6), 5 / 6, rtol=1e-6)


def test_target_r2_by_hand():
    z = jnp.array([[0.0], [1.0], [2.0], [3.0]])
    # centred sums: S_zt = 4, S_zz = S_tt = 5, so R^2 = S_zt^2 / (S_zz S_tt) = 16 / 25
    np.testing.assert_allclose(target_r2(z, jnp.array([0.0, 2.0, 1.0, 3.0])), 0.64, rtol=1e-5)
    # an exact affine read-out of two latent dimensions
    z2 = jax.random.normal(jax.random.PRNGKey(0), (64, 2))
    np.testing.assert_allclose(target_r2(z2, 3.0 * z2[:, 0] - z2[:, 1] + 2.0), 1.0, atol=1e-5)


def test_normalised_observations_keep_the_statistics_of_what_the_policy_saw():
    """With ``sac.normalize_observations`` the high-level agent's running statistics count every
    ``(s, z)`` it acted on in the prefill and in collection (not in evaluation), and their ``s``
    part is the mean of the replay's rows."""
    cfg = meta_preset("smoke")
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, normalize_observations=True))
    prog, hp = make_meta(cfg), MetaStageHParams.default()
    st = prog.init(jax.random.PRNGKey(0), hp)
    n = int(st.env_steps)  # the prefill's whole episodes
    rows = np.asarray(st.buffer.data["obs"][:n])
    assert int(st.buffer.size) == n and int(st.agent.obs_stats.count.to_numpy()) == n
    np.testing.assert_allclose(np.asarray(st.agent.obs_stats.mean[: rows.shape[1]]), rows.mean(0), rtol=1e-4, atol=1e-5)
    st2, _ = prog.run_epochs(st, hp, 1)
    assert int(st2.agent.obs_stats.count.to_numpy()) == int(st2.env_steps)


def test_oracle_policy_input_and_clipped_x_by_hand_and_an_oracle_module_is_not_deployed():
    """``policy_input = "oracle"``: the policy acts on ``(s, one-hot task, target / max|range|)``
    (by hand, and as the running statistics of the prefill count it), and deployment refuses
    such a module by name; ``policy_x_clip`` clips the x it sees, by hand."""
    ranges = ((0.0, 10.0), (-10.0, 0.0), (0.5, 3.0), (-3.0, -0.5))
    got = oracle_input(jnp.array([1, 2]), jnp.array([-5.0, 1.5]), ranges)
    np.testing.assert_allclose(got, [[0, 1, 0, 0, -0.5], [0, 0, 1, 0, 0.5]], rtol=1e-6)
    s = jnp.array([[-30.0, -2.0], [4.0, 1.0], [15.0, 3.0]])  # (x, v)
    clipped = policy_state(s, dataclasses.replace(meta_preset("smoke"), policy_x_clip=12.0))
    np.testing.assert_array_equal(clipped, [[-12.0, -2.0], [4.0, 1.0], [12.0, 3.0]])
    np.testing.assert_array_equal(policy_state(s, meta_preset("smoke")), s)  # 0: x as it is

    cfg = meta_preset("smoke")
    cfg = dataclasses.replace(cfg, policy_input="oracle", sac=dataclasses.replace(cfg.sac, normalize_observations=True))
    prog = make_meta(cfg)
    st = prog.init(jax.random.PRNGKey(0), MetaStageHParams.default())
    n = int(st.env_steps)
    d = st.buffer.data
    seen = jnp.concatenate([d["obs"][:n], oracle_input(d["task_id"][:n], d["target"][:n], cfg.env.tasks.ranges())], -1)
    assert st.agent.obs_stats.mean.shape == (2 + V.NUM_TASKS + 1,)
    np.testing.assert_allclose(np.asarray(st.agent.obs_stats.mean), np.asarray(seen).mean(0), rtol=1e-4, atol=1e-5)
    assert np.ptp(np.asarray(d["task_id"][:n])) > 0  # several tasks, so the one-hot part is not constant

    with pytest.raises(ConfigError, match=r"meta\.policy_input"):
        make_deploy(cfg, low_level_preset("smoke", "halfcheetah"), DeployConfig())


def test_posterior_z_is_the_mean_or_a_reparameterised_sample_of_the_posterior():
    """``policy_z = "mean"``: the policy reads the encoder mean (bit for bit, whatever the key);
    ``"sample"``: ``mean + exp(logvar / 2) * eps`` with ``eps = normal(key)``, by hand, whose mean
    and std over many keys are the posterior's; the mean returned beside it is the encoder's."""
    import dataclasses

    from remap_jax.meta import posterior_z

    vae = V.VAE(hidden=8, latent_dim=3, decoder_hidden=8)
    ctx = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 5))
    mask = jnp.ones((2, 6))
    params = vae.init(jax.random.PRNGKey(1), ctx, mask, jnp.zeros((2, 1)), jnp.zeros((2, 2)), jax.random.PRNGKey(2))
    mean, logvar = vae.apply(params, ctx, mask, method=V.VAE.encode)
    cfg = meta_preset("smoke")
    assert cfg.policy_z == "mean"
    for key in (jax.random.PRNGKey(5), jax.random.PRNGKey(6)):
        m, z = posterior_z(vae, params, ctx, mask, cfg, key)
        np.testing.assert_array_equal(np.asarray(z), np.asarray(mean))
        np.testing.assert_array_equal(np.asarray(m), np.asarray(mean))
    sampled = dataclasses.replace(cfg, policy_z="sample")
    key = jax.random.PRNGKey(7)
    m, z = posterior_z(vae, params, ctx, mask, sampled, key)
    eps = np.asarray(jax.random.normal(key, mean.shape))
    np.testing.assert_allclose(np.asarray(z), np.asarray(mean) + np.exp(0.5 * np.asarray(logvar)) * eps, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m), np.asarray(mean))
    many = jax.vmap(lambda k: posterior_z(vae, params, ctx, mask, sampled, k)[1])(jax.random.split(key, 20000))
    np.testing.assert_allclose(many.mean(0), mean, atol=0.05 * float(np.exp(0.5 * np.asarray(logvar)).max()))
    np.testing.assert_allclose(many.std(0), np.exp(0.5 * np.asarray(logvar)), rtol=0.03)
    with pytest.raises(ConfigError, match="policy_z"):
        validate(dataclasses.replace(cfg, policy_z="median"))


def test_episode_rows_are_the_rows_own_episode_or_weighted_out():
    """``reconstruction = "episode"``: collection writes 3 envs x 4 steps per episode into a ring
    of 20 rows (not a multiple of 12, so episodes wrap and get overwritten part-way).  For every
    filled row and every drawn step, a row of weight 1 is that row's own episode and env at the
    drawn step; weight 0 falls exactly where a pure-Python model of the ring says the row was
    overwritten by a later episode."""
    from remap_jax import replay
    from remap_jax.meta import episode_rows

    n_env, horizon, cap = 3, 4, 20
    ex = {"obs": jnp.zeros(2), "action": jnp.zeros(1), "reward": jnp.zeros(()), "next_obs": jnp.zeros(2), "t": jnp.zeros((), jnp.int32)}
    buf = replay.init(ex, cap)
    written = {}  # row -> (episode, step, env), as the ring holds it
    pos = 0
    for ep in range(3):  # 36 rows into 20: episode 0 is overwritten, episode 1 in part
        for t in range(horizon):
            tag = jnp.stack([jnp.full(n_env, ep), jnp.full(n_env, t), jnp.arange(n_env)], -1).astype(jnp.float32)
            buf = replay.add(buf, {"obs": tag[:, :2], "action": tag[:, 2:], "reward": jnp.full(n_env, float(ep)), "next_obs": tag[:, :2],
                                   "t": jnp.full(n_env, t, jnp.int32)})  # fmt: skip
            for e in range(n_env):
                written[pos % cap] = (ep, t, e)
                pos += 1
    idx = jnp.arange(cap)
    rows = replay.gather(buf, idx)
    out = episode_rows(buf, idx, rows["t"], jax.random.PRNGKey(0), n_env, horizon, 64)
    steps = np.asarray(jax.random.randint(jax.random.PRNGKey(0), (cap, 64), 0, horizon))
    w = np.asarray(out["weight"])
    for i in range(cap):
        ep, t, e = written[i]
        for j in range(64):
            want = [ep, steps[i, j], e]  # the row of its episode and env at the drawn step
            held = any(v == (ep, steps[i, j], e) for v in written.values())
            assert w[i, j] == float(held)
            if held:
                np.testing.assert_array_equal([*np.asarray(out["obs"][i, j]), float(out["action"][i, j, 0])], want)
                assert float(out["reward"][i, j]) == ep
    assert 0 < w.mean() < 1  # both cases occur


def test_episode_reconstruction_decodes_each_drawn_step_from_the_windows_z():
    """``inference_loss`` with ``batch["episode"]``: the window's ``z`` (the same reparameterised
    sample as the plain loss draws) decodes each of the ``k`` transitions; the loss equals the
    weighted mean of per-transition ``reconstruction_loss`` terms computed one at a time, and a
    weight of 0 leaves a transition out."""
    vae = V.VAE(hidden=8, latent_dim=3, decoder_hidden=8)
    B, k, H = 2, 3, 5
    ks = jax.random.split(jax.random.PRNGKey(0), 8)
    ctx, mask = jax.random.normal(ks[0], (B, H, 5)), jnp.ones((B, H))
    params = vae.init(ks[1], ctx, mask, jnp.zeros((B, 1)), jnp.zeros((B, 2)), ks[2])
    ep = {"obs": jax.random.normal(ks[3], (B, k, 2)), "action": jax.random.uniform(ks[4], (B, k, 1), minval=-1),
          "reward": jax.random.normal(ks[5], (B, k)), "next_obs": jax.random.normal(ks[6], (B, k, 2)),
          "weight": jnp.array([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])}  # fmt: skip
    batch = {"ctx": ctx, "mask": mask, "action": jnp.zeros((B, 1)), "obs": jnp.zeros((B, 2)), "next_obs": jnp.zeros((B, 2)),
             "reward": jnp.zeros(B), "task_id": jnp.array([1, 3]), "episode": ep}  # fmt: skip
    prior = dpmm.init(ks[7], DPMMConfig(), jax.random.normal(ks[7], (64, 3)))
    key = jax.random.PRNGKey(9)
    loss, info = V.inference_loss(params, vae, batch, prior, jnp.array(False), HP, key)
    mean, logvar = vae.apply(params, ctx, mask, method=V.VAE.encode)
    z = V.sample_latent(mean, logvar, key)
    terms, kept = [], []
    for b in range(B):
        for j in range(k):
            pred = vae.apply(params, z[b : b + 1], ep["action"][b, j][None], ep["obs"][b, j][None], method=V.VAE.decode)
            _, one = V.reconstruction_loss(pred, ep["next_obs"][b, j][None], ep["reward"][b, j][None], batch["task_id"][b : b + 1], HP)
            terms.append([float(one[n]) for n in ("mse_state", "mse_reward", "ce_task")])
            kept.append(float(ep["weight"][b, j]))
    by_hand = np.average(np.asarray(terms), axis=0, weights=kept)
    np.testing.assert_allclose([info["mse_state"], info["mse_reward"], info["ce_task"]], by_hand, rtol=1e-5)
    kl = float(jnp.mean(V.kl_standard_normal(mean, logvar)))
    np.testing.assert_allclose(loss, 0.5 * by_hand[0] + 0.25 * by_hand[1] + 0.1 * by_hand[2] + 0.01 * kl, rtol=1e-5)


def test_episode_reconstruction_trains_and_validates():
    """A `smoke` meta run with ``reconstruction = "episode"`` trains two epochs to finite losses;
    its replay rows record their step, episode after episode (4 envs x 32 steps), and since the
    ring (512 rows) holds whole episodes every drawn transition has weight 1; bad values are
    named."""
    from remap_jax.meta import episode_rows

    cfg = dataclasses.replace(meta_preset("smoke"), reconstruction="episode", reconstruction_steps=4)
    prog = make_meta(cfg)
    hp = MetaStageHParams.default()
    state = jax.jit(prog.init)(jax.random.PRNGKey(0), hp)
    state, m = jax.jit(prog.run_epochs, static_argnums=2)(state, hp, 2)
    assert all(np.isfinite(float(m[n])) for n in ("rec_loss", "inference_loss", "critic_loss"))
    buf, n_env, horizon = state.buffer, cfg.sac.num_envs, cfg.env.horizon
    rows = np.arange(int(buf.size))
    np.testing.assert_array_equal(np.asarray(buf.data["t"])[rows], (rows // n_env) % horizon)  # whole episodes, step by step
    idx = jnp.asarray(rows)
    drawn = episode_rows(buf, idx, buf.data["t"][idx], jax.random.PRNGKey(1), n_env, horizon, 8)
    np.testing.assert_array_equal(drawn["weight"], 1.0)
    for bad in ({"reconstruction": "window"}, {"reconstruction_steps": 0}):
        with pytest.raises(ConfigError, match="reconstruction"):
            validate(dataclasses.replace(meta_preset("smoke"), **bad))
