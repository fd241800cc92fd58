import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks as T
from remap_jax.config import TaskConfig


def test_sampled_targets_respect_ranges_and_open_ends():
    cfg = TaskConfig()
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    tasks = jax.vmap(lambda k: T.sample_task(k, cfg))(keys)
    ids, tg = np.asarray(tasks.task_id), np.asarray(tasks.target)
    assert set(np.unique(ids)) == {0, 1, 2, 3}
    # each task drawn about a quarter of the time
    assert np.all(np.abs(np.bincount(ids) / ids.size - 0.25) < 0.02)
    gf, gb, vf, vb = (tg[ids == i] for i in range(4))
    assert gf.min() > 0.0 and gf.max() <= 10.0
    assert gb.min() >= -10.0 and gb.max() < 0.0
    assert vf.min() >= 1.0 and vf.max() <= 3.0
    assert vb.min() >= -3.0 and vb.max() <= -1.0
    # uniform: mean near the middle of each range
    np.testing.assert_allclose([gf.mean(), gb.mean(), vf.mean(), vb.mean()], [5, -5, 2, -2], atol=0.15)


def test_open_end_is_never_hit():
    # u = 0 maps to the closed end: goal forward gives hi, goal backward gives lo
    cfg = TaskConfig()
    key = jax.random.PRNGKey(3)
    u = jax.random.uniform(key, (), jnp.float32)
    gf = T.sample_target(key, jnp.int32(0), cfg)
    gb = T.sample_target(key, jnp.int32(1), cfg)
    np.testing.assert_allclose(gf, 10.0 - 10.0 * u, rtol=1e-6)
    np.testing.assert_allclose(gb, -10.0 + 10.0 * u, rtol=1e-6)


def test_enabled_subset():
    cfg = TaskConfig(enabled=("velocity_backward",))
    tasks = jax.vmap(lambda k: T.sample_task(k, cfg))(jax.random.split(jax.random.PRNGKey(1), 100))
    assert np.all(np.asarray(tasks.task_id) == 3)


@pytest.mark.parametrize(
    "task_id,target,x,vx,expected",
    [(0, 4.0, 1.5, -2.0, -2.5), (1, -3.0, 1.0, 0.5, -4.0), (2, 2.0, 7.0, 2.5, -0.5), (3, -1.5, -9.0, 1.0, -2.5)],
)
def test_reward_by_hand(task_id, target, x, vx, expected):
    r = T.task_reward(T.make_task(task_id, target), jnp.float32(x), jnp.float32(vx))
    assert float(r) == pytest.approx(expected)
    assert T.task_quantity(jnp.float32(x), jnp.float32(vx), jnp.int32(task_id)) == (vx if task_id >= 2 else x)


@pytest.mark.parametrize(
    "task_id,target,x,vx,expected",
    # over |target| (the authors' toy1d_multi._step), |target| floored at 1: a 0.5 m goal divides by 1
    [(0, 4.0, 1.5, -2.0, -2.5 / 4), (1, -2.0, 1.0, 0.5, -3.0 / 2), (3, -1.5, -9.0, 1.0, -2.5 / 1.5), (0, 0.5, 2.0, 0.0, -1.5)],
)
def test_relative_reward_by_hand(task_id, target, x, vx, expected):
    """``env.reward = "relative"``: ``-|target - quantity| / max(|target|, relative_floor)``, the
    same from :func:`task_reward` and from the simplified agent's step."""
    import dataclasses

    import envs
    from remap_jax.config import env_config

    task = T.make_task(task_id, target)
    assert float(T.task_reward(task, jnp.float32(x), jnp.float32(vx), 1.0)) == pytest.approx(expected)
    cfg = env_config("simplified", reward="relative")
    tid = jnp.int32(task_id)
    assert float(T.reward_floor(cfg, tid)) == 1.0 and float(T.reward_floor(dataclasses.replace(cfg, reward="task"), tid)) == 0.0
    env = envs.make_from_config(cfg)
    s = env.step(env.reset_with_task(jax.random.PRNGKey(0), task), jnp.array([0.7]))
    x1, v1 = (float(v) for v in s.obs)
    q = v1 if task_id >= 2 else x1
    assert float(s.reward) == pytest.approx(-abs(target - q) / max(abs(target), 1.0), rel=1e-6)


def test_relative_velocity_reward_is_plain_on_goals_and_relative_on_velocities_by_hand():
    """``env.reward = "relative_velocity"``: the floor is 0 on the goal tasks and
    ``relative_floor`` on the velocity ones, so a goal pays ``-|target - x|`` (4 m goal from
    1.5 m: -2.5; -2 m from 1 m: -3) and a velocity ``-|target - vx| / max(|target|, 1)``
    (2 m/s at 0.5: -0.75; -0.5 m/s at rest: -0.5, the floor); the simplified agent's step pays
    the same."""
    import envs
    from remap_jax.config import env_config

    cfg = env_config("simplified", reward="relative_velocity")
    ids = jnp.arange(4, dtype=jnp.int32)
    np.testing.assert_array_equal(np.asarray(T.reward_floor(cfg, ids)), [0.0, 0.0, 1.0, 1.0])
    cases = [(0, 4.0, 1.5, 0.0, -2.5), (1, -2.0, 1.0, 0.0, -3.0), (2, 2.0, 0.0, 0.5, -0.75), (3, -0.5, 0.0, 0.0, -0.5)]
    for task_id, target, x, vx, expected in cases:
        task = T.make_task(task_id, target)
        got = T.task_reward(task, jnp.float32(x), jnp.float32(vx), T.reward_floor(cfg, task.task_id))
        assert float(got) == pytest.approx(expected)
    env = envs.make_from_config(cfg)
    for task_id, target in ((0, 4.0), (2, 2.0)):
        s = env.step(env.reset_with_task(jax.random.PRNGKey(0), T.make_task(task_id, target)), jnp.array([0.7]))
        x1, v1 = (float(v) for v in s.obs)
        expected = -abs(target - v1) / max(abs(target), 1.0) if task_id >= 2 else -abs(target - x1)
        assert float(s.reward) == pytest.approx(expected, rel=1e-6)
