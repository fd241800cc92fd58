"""SAC training loop: learning a fixed goal on the simplified agent, sweeps under vmap, resume."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from remap_jax.checkpoint import Checkpointer
from remap_jax.config import SACConfig, TaskConfig, env_config
from remap_jax.env_train import make_env_train as make_train
from remap_jax.hparams import SACHParams

ENV = env_config("simplified", horizon=50, tasks=TaskConfig(enabled=("goal_forward",), goal_forward=(2.9, 3.0)))
CFG = SACConfig(hidden=(64, 64), num_envs=16, batch_size=256, replay_size=32000, prefill_steps=50, grad_updates_per_step=1)
HP = SACHParams.default(lr_actor=1e-3, lr_critic=1e-3, lr_alpha=1e-3)


@pytest.fixture(scope="module")
def sac():
    prog = make_train(ENV, CFG)
    return jax.jit(prog.init), jax.jit(prog.run_chunk, static_argnums=2), prog.train, jax.jit(prog.evaluate)


def test_learns_fixed_goal_on_simplified_agent(sac):
    """Goal x* in [2.9, 3.0] from rest at 0: after 32k env steps the deterministic policy holds
    the target to within 0.15 over the last 10 of 50 steps (a random policy: about 3)."""
    init, run_chunk, _, evaluate = sac
    st = init(jax.random.PRNGKey(0), HP)
    before = evaluate(st, jax.random.PRNGKey(9))
    st, _ = run_chunk(st, HP, 2000)
    after = evaluate(st, jax.random.PRNGKey(9))
    final_err = float(jnp.mean(after["tracking_error_per_step"][-10:]))
    assert final_err < 0.15, final_err
    assert final_err < 0.1 * float(jnp.mean(before["tracking_error_per_step"][-10:]))
    assert int(st.env_steps) == 16 * (50 + 2000) and int(st.agent.grad_steps) == 2000


def test_vmapped_sweep_equals_members_alone(sac):
    _, _, train, _ = sac
    hps = jax.tree_util.tree_map(lambda *v: jnp.stack(v), SACHParams.default(lr_critic=1e-3), SACHParams.default(lr_critic=3e-4, tau=0.01))

    def run(h):
        return train(jax.random.PRNGKey(1), h, 2, 10)

    swept, _ = jax.jit(jax.vmap(run))(hps)
    for i in range(2):
        alone, _ = jax.jit(run)(jax.tree_util.tree_map(lambda v, i=i: v[i], hps))
        for a, b in zip(
            jax.tree_util.tree_leaves(alone.agent.critic_params), jax.tree_util.tree_leaves(swept.agent.critic_params), strict=True
        ):
            np.testing.assert_allclose(a, b[i], rtol=2e-4, atol=2e-6)


def test_resume_from_checkpoint_equals_uninterrupted_run(sac, tmp_path):
    init, run_chunk, _, _ = sac
    st0 = init(jax.random.PRNGKey(2), HP)
    straight, _ = run_chunk(run_chunk(st0, HP, 15)[0], HP, 15)
    half, _ = run_chunk(st0, HP, 15)
    ck = Checkpointer(tmp_path / "ck")
    ck.save(15, half, config={"test": True})
    restored, meta = ck.restore(st0)
    assert meta["step"] == 15
    resumed, _ = run_chunk(restored, HP, 15)
    for a, b in zip(jax.tree_util.tree_leaves(straight), jax.tree_util.tree_leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_observation_normalisation_tracks_running_moments():
    """With ``normalize_observations`` the agent's statistics are the running mean / std of every
    observation it acted on (prefill included), and the networks see standardised inputs."""
    cfg = SACConfig(hidden=(8,), num_envs=4, batch_size=8, replay_size=256, prefill_steps=5, normalize_observations=True)
    prog = make_train(env_config("simplified", horizon=7), cfg)
    st = jax.jit(prog.init)(jax.random.PRNGKey(3), HP)
    st2, _ = jax.jit(prog.run_chunk, static_argnums=2)(st, HP, 6)
    # replay rows hold every observation acted on, in order (the buffer has not wrapped)
    obs = np.asarray(st2.buffer.data.obs[: int(st2.buffer.size)])
    np.testing.assert_allclose(np.asarray(st2.agent.obs_stats.mean), obs.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(st2.agent.obs_stats.std), obs.std(0), rtol=1e-4, atol=1e-6)
    z = np.asarray(prog.agent.normalize(st2.agent, jnp.asarray(obs)))
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    assert int(st2.env_steps) == 4 * 11


def test_prefill_policy_fills_the_buffer_with_the_initial_policy():
    """``prefill_policy="initial"``: each prefill row's action is the untrained policy's sample at
    the row's observation, so its pre-tanh residual from the policy mean is N(0, std) with the
    initial std (0.22); uniform actions are not.  Both prefill the same number of rows."""
    resid = {}
    for policy in ("uniform", "initial"):
        cfg = SACConfig(hidden=(16,), num_envs=8, batch_size=32, replay_size=800, prefill_steps=50, prefill_policy=policy)
        prog = make_train(ENV, cfg)
        st = jax.jit(prog.init)(jax.random.PRNGKey(0), HP)
        assert int(st.buffer.size) == int(st.env_steps) == 400
        rows = jax.tree_util.tree_map(lambda x: np.asarray(x)[:400], st.buffer.data)
        mean, log_std = (np.asarray(v, np.float64) for v in prog.agent.actor.apply(st.agent.actor_params, rows.obs))
        a = np.clip(rows.action.astype(np.float64), -1 + 1e-6, 1 - 1e-6)
        keep = (np.abs(mean) < 0.5) & (log_std < np.log(0.5))  # rows whose samples stay clear of tanh's saturation
        resid[policy] = float(np.std(((np.arctanh(a) - mean) / np.exp(log_std))[keep]))
    assert abs(resid["initial"] - 1.0) < 0.1 and resid["uniform"] > 2.0, resid
