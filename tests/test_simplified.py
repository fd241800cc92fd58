import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.tasks import make_task
from remap_jax.config import SimplifiedConfig


def _hand_mass_damper(actions, m=1.0, c=10.0, f=50.0, g=0.0, dt=0.1, vmax=5.0):
    x = v = 0.0
    xs, vs = [], []
    for a in actions:
        a = min(max(a, -1.0), 1.0)
        v = v + dt * ((f * a - c * v) / m - g)
        v = min(max(v, -vmax), vmax)
        x = x + dt * v
        xs.append(x)
        vs.append(v)
    return np.array(xs), np.array(vs)


def _rollout(env, actions, task):
    state = env.reset_with_task(jax.random.PRNGKey(0), task)

    def body(s, a):
        s = env.step(s, jnp.array([a]))
        return s, (s.obs, s.reward)

    _, (obs, rew) = jax.lax.scan(body, state, jnp.asarray(actions, jnp.float32))
    return np.asarray(obs), np.asarray(rew)


def test_mass_damper_matches_hand_integration():
    env = envs.make("simplified")
    actions = [0.3, 1.0, 2.0, -0.5, -1.0, 0.0, 0.7, -3.0]  # out-of-range actions are clipped
    obs, rew = _rollout(env, actions, make_task(2, 2.0))
    xs, vs = _hand_mass_damper(actions)
    np.testing.assert_allclose(obs[:, 0], xs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs[:, 1], vs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rew, -np.abs(2.0 - vs), rtol=1e-5, atol=1e-6)


def test_gravity_and_velocity_clip():
    cfg = dataclasses.replace(SimplifiedConfig(), gravity=9.81, damping=0.0, force_scale=100.0)
    env = envs.make("simplified", simplified=cfg)
    actions = [1.0] * 10
    obs, rew = _rollout(env, actions, make_task(0, 3.0))
    xs, vs = _hand_mass_damper(actions, c=0.0, f=100.0, g=9.81)
    assert vs.max() == 5.0  # the clip is reached
    np.testing.assert_allclose(obs[:, 1], vs, rtol=1e-5)
    np.testing.assert_allclose(rew, -np.abs(3.0 - xs), rtol=1e-5, atol=1e-5)


def test_speed_scale_multiplies_the_force_per_episode():
    """Dynamics randomization: each reset draws a factor log-uniformly from ``speed_scale``; the
    episode then follows the hand integration with ``force_scale * factor``."""
    cfg = dataclasses.replace(SimplifiedConfig(), speed_scale=(0.1, 1.0))
    env = envs.make("simplified", simplified=cfg)
    actions = [0.3, 1.0, -0.5, 0.7]
    state = env.reset_with_task(jax.random.PRNGKey(0), make_task(2, 2.0))  # _rollout's key
    factor = float(state.pipeline_state.scale)
    assert 0.1 <= factor <= 1.0
    obs, _ = _rollout(env, actions, make_task(2, 2.0))
    xs, vs = _hand_mass_damper(actions, f=50.0 * factor)
    np.testing.assert_allclose(obs[:, 0], xs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs[:, 1], vs, rtol=1e-5, atol=1e-6)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    factors = np.asarray(jax.vmap(lambda k: env.reset(k).pipeline_state.scale)(keys))
    assert factors.min() >= 0.1 and factors.max() <= 1.0
    # log-uniform: half of the draws below the geometric midpoint sqrt(0.1) = 0.316
    assert abs(np.mean(factors < np.sqrt(0.1)) - 0.5) < 0.03
    np.testing.assert_array_equal(np.asarray(envs.make("simplified").reset(keys[0]).pipeline_state.scale), 1.0)


def test_kinematic_dynamics():
    env = envs.make("simplified", simplified=SimplifiedConfig(dynamics="kinematic", a_max=0.5))
    obs, _ = _rollout(env, [1.0, 0.5, -2.0], make_task(1, -1.0))
    np.testing.assert_allclose(obs[:, 0], [0.5, 0.75, 0.25], rtol=1e-6)
    np.testing.assert_allclose(obs[:, 1], [5.0, 2.5, -5.0], rtol=1e-5)


def test_observation_never_holds_the_task():
    env = envs.make("simplified")
    a = env.reset_with_task(jax.random.PRNGKey(0), make_task(0, 1.0))
    b = env.reset_with_task(jax.random.PRNGKey(0), make_task(3, -2.5))
    np.testing.assert_array_equal(a.obs, b.obs)
    assert a.obs.shape == (env.observation_size,)


def test_set_task_switches_reward_mid_episode():
    env = envs.make("simplified")
    s = env.reset_with_task(jax.random.PRNGKey(0), make_task(2, 2.0))
    s = env.step(s, jnp.array([1.0]))
    s = env.set_task(s, make_task(0, 4.0))
    s2 = env.step(s, jnp.array([0.0]))
    x = float(s2.obs[0])
    assert float(s2.reward) == pytest.approx(-abs(4.0 - x), rel=1e-6)
