import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.tasks import make_task
from remap_jax.config import SimplifiedConfig


@pytest.mark.parametrize("reset_mode", ["cached", "fresh"])
def test_truncation_vs_termination_flags_and_auto_reset(reset_mode):
    env = envs.make("simplified", horizon=3, simplified=SimplifiedConfig(reset_noise_scale=0.1))
    stack = envs.wrap(env, 4, reset_mode=reset_mode)
    step = jax.jit(stack.step)
    s = stack.reset(jax.random.PRNGKey(0))
    # per-env horizons: envs 0,1 end after 2 steps, envs 2,3 after 3 (traced: same program)
    s = envs.set_horizon(s, jnp.array([2, 2, 3, 3]))
    a = jnp.ones((4, 1))
    s1 = step(s, a)
    assert np.all(np.asarray(s1.done) == 0) and np.all(np.asarray(s1.info["steps"]) == 1)
    s2 = step(s1, a)
    np.testing.assert_array_equal(s2.done, [1, 1, 0, 0])
    np.testing.assert_array_equal(s2.info["truncation"], [1, 1, 0, 0])
    # done envs restarted: step counter 0, fresh physics state, the pre-reset obs kept
    np.testing.assert_array_equal(s2.info["steps"], [0, 0, 2, 2])
    assert np.all(np.abs(np.asarray(s2.obs[:2])) <= 0.1)  # a reset state: within the reset noise
    assert np.all(np.asarray(s2.info["last_obs"][:2, 0]) > 0.1)  # the pre-reset obs, moved by the push
    if reset_mode == "cached":
        np.testing.assert_array_equal(s2.obs[:2], s.obs[:2])  # back to each env's first state
    else:
        assert not np.allclose(s2.obs[:2], s.obs[:2])  # new reset noise
    np.testing.assert_array_equal(s2.obs[2:], s2.info["last_obs"][2:])
    # the reward of the last step is the old task's, the horizon is kept
    np.testing.assert_array_equal(s2.info["horizon"], [2, 2, 3, 3])
    s3 = step(s2, a)
    np.testing.assert_array_equal(s3.done, [0, 0, 1, 1])
    np.testing.assert_array_equal(s3.info["steps"], [1, 1, 0, 0])


@pytest.mark.parametrize("reset_mode", ["cached", "fresh"])
def test_auto_reset_draws_fresh_tasks(reset_mode):
    env = envs.make("simplified", horizon=1)
    stack = envs.wrap(env, 64, reset_mode=reset_mode)
    step = jax.jit(stack.step)
    s = stack.reset(jax.random.PRNGKey(0))
    ids = [np.asarray(s.info["task_id"])]
    for _ in range(3):
        s = step(s, jnp.zeros((64, 1)))
        ids.append(np.asarray(s.info["task_id"]))
    changed = np.mean([np.mean(a != b) for a, b in itertools.pairwise(ids)])
    assert 0.6 < changed < 0.9  # a fresh uniform draw over 4 tasks differs 3/4 of the time


@pytest.mark.parametrize("reset_mode", ["cached", "fresh"])
def test_restart_without_a_cond_gives_the_same_states(reset_mode):
    """``restart_branch="always"`` (the restart computed on every step, selected per env, as
    brax's auto-reset does) and the default ``lax.cond`` give the same rollout, leaf for leaf,
    on steps where no env, some envs and every env are done."""
    env = envs.make("simplified", horizon=3, simplified=SimplifiedConfig(reset_noise_scale=0.1))
    states = {}
    for branch in ("cond", "always"):
        stack = envs.wrap(env, 4, reset_mode=reset_mode, restart_branch=branch)
        step = jax.jit(stack.step)
        s = envs.set_horizon(stack.reset(jax.random.PRNGKey(0)), jnp.array([2, 2, 3, 3]))
        done = []
        for t in range(7):
            s = step(s, jnp.sin(jnp.arange(4.0) + t)[:, None])
            done.append(np.asarray(s.done))
        states[branch] = s
    assert {int(d.sum()) for d in done} == {0, 2, 4}  # steps with none, some and every env done
    for x, y in zip(jax.tree_util.tree_leaves(states["cond"]), jax.tree_util.tree_leaves(states["always"]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="restart_branch"):
        envs.wrap(env, 4, restart_branch="sometimes")


def test_truncation_flag_and_done_does_not_carry_over():
    env = envs.make("simplified", horizon=5)
    inner = envs.EpisodeWrapper(env, 5)
    s = inner.reset_with_task(jax.random.PRNGKey(0), make_task(0, 1.0))
    # a done flag left on the incoming state (the last step's) must not leak into this one
    mid = inner.step(s.replace(done=jnp.float32(1.0)), jnp.zeros(1))
    assert float(mid.done) == 0.0 and float(mid.info["truncation"]) == 0.0
    at_limit = inner.step(s.replace(info={**s.info, "steps": jnp.int32(4)}), jnp.zeros(1))
    assert float(at_limit.done) == 1.0 and float(at_limit.info["truncation"]) == 1.0


def test_reset_with_explicit_targets_batched():
    env = envs.make("simplified")
    stack = envs.wrap(env, 3, auto_reset=False)
    task = make_task(jnp.array([0, 2, 3]), jnp.array([5.0, 1.5, -2.0]))
    s = stack.reset_with_task(jax.random.PRNGKey(0), task)
    np.testing.assert_array_equal(s.info["task_id"], [0, 2, 3])
    np.testing.assert_allclose(s.info["target"], [5.0, 1.5, -2.0])
    s = stack.step(s, jnp.ones((3, 1)))
    x, v = stack.abstract_state(s)
    np.testing.assert_allclose(s.reward, -np.abs(np.array([5.0 - x[0], 1.5 - v[1], -2.0 - v[2]])), rtol=1e-6)


def test_step_or_hold_marks_a_fall_once_and_holds_the_body_where_it_fell():
    """Four envs: one that terminates (a fall, at step t + 1), one truncated (no fall), one
    still up, one that fell before (held, its fall step kept); on the next step the fallen body
    stays where it fell while the others move on."""
    from brax.envs.base import State

    from envs.wrappers import step_or_hold

    def state(x, done, trunc):
        return State(None, jnp.asarray(x, jnp.float32)[:, None], jnp.zeros(4), jnp.asarray(done, jnp.float32), {},
                     {"truncation": jnp.asarray(trunc, jnp.float32)})  # fmt: skip

    s, ns = state([0, 1, 2, 3], [0, 0, 0, 1], [0, 0, 0, 0]), state([10, 11, 12, 13], [1, 1, 0, 1], [0, 1, 0, 0])
    alive, fall = jnp.asarray([1.0, 1.0, 1.0, 0.0]), jnp.asarray([-1, -1, -1, 4])
    s1, alive1, fall1 = step_or_hold(alive > 0, s, ns, alive, fall, jnp.int32(7))
    np.testing.assert_array_equal(np.asarray(s1.obs[:, 0]), [10, 11, 12, 3])
    np.testing.assert_array_equal(np.asarray(alive1), [0, 1, 1, 0])
    np.testing.assert_array_equal(np.asarray(fall1), [8, -1, -1, 4])
    s2, alive2, fall2 = step_or_hold(alive1 > 0, s1, state([20, 21, 22, 23], [0, 0, 0, 0], [0, 0, 0, 0]), alive1, fall1, jnp.int32(8))
    np.testing.assert_array_equal(np.asarray(s2.obs[:, 0]), [10, 21, 22, 3])
    np.testing.assert_array_equal(np.asarray(alive2), [0, 1, 1, 0])
    np.testing.assert_array_equal(np.asarray(fall2), [8, -1, -1, 4])
