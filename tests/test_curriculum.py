"""Curriculum schedules against hand-computed values; SMAI commands inside a jitted rollout."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import tasks as T
from remap_jax import curriculum as C
from remap_jax.config import ConfigError, CurriculumConfig, LowLevelConfig, env_config, validate
from remap_jax.low_level import SMAIWrapper, command_span, goal_progress, near_bonus, smai, tracking_reward

# Walker2d's schedule from the authors' code (SPEC section 7)
WALKER = CurriculumConfig(horizons=(300, 500, 700), horizon_epochs=(350, 700), vel_half_until=200, switches=(0, 2, 4),
                          switch_epochs=(250, 400), wide_reset_from=1200)  # fmt: skip


def test_horizon_switches_interval_scale_and_reset_by_hand():
    e = jnp.array([0, 199, 200, 249, 250, 349, 350, 399, 400, 699, 700, 1199, 1200, 5000])
    np.testing.assert_array_equal(C.horizon(WALKER, e), [300, 300, 300, 300, 300, 300, 500, 500, 500, 500, 700, 700, 700, 700])
    np.testing.assert_array_equal(C.switches(WALKER, e), [0, 0, 0, 0, 2, 2, 2, 2, 4, 4, 4, 4, 4, 4])
    # Delta = floor(H / C); C = 0: the episode length (a command at the start only)
    np.testing.assert_array_equal(C.switch_interval(WALKER, e), [300, 300, 300, 300, 150, 150, 250, 250, 125, 125, 175, 175, 175, 175])
    np.testing.assert_array_equal(C.velocity_scale(WALKER, e), [0.5, 0.5, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(C.wide_reset(WALKER, e), [False] * 12 + [True, True])
    assert not bool(C.wide_reset(dataclasses.replace(WALKER, wide_reset_from=-1), jnp.int32(10**6)))
    tau = jnp.arange(0, 700)
    hits = np.nonzero(np.asarray(C.is_switch_step(WALKER, jnp.int32(700), tau)))[0]
    np.testing.assert_array_equal(hits, [0, 175, 350, 525])
    # jittable with a traced epoch (no recompilation per stage)
    assert int(jax.jit(lambda x: C.horizon(WALKER, x))(jnp.int32(360))) == 500


def test_smai_signal_and_reward_by_hand():
    np.testing.assert_array_equal(smai(jnp.array([1, 2]), jnp.array([-4.0, 2.5])), [[0, -4.0, 0, 0], [0, 0, 2.5, 0]])
    cfg = LowLevelConfig(action_cost=0.1, healthy_bonus=1.0)
    a = jnp.array([[0.5, -1.0]])
    # squared: -(q - m)^2 - 0.1 * (0.25 + 1) (+ 1 alive for a body that can fall)
    r = tracking_reward(cfg, jnp.array([1.5]), jnp.array([3.0]), a, jnp.array([0.0]), can_fall=True)
    np.testing.assert_allclose(r, [-(1.5**2) - 0.125 + 1.0], rtol=1e-6)
    r = tracking_reward(dataclasses.replace(cfg, reward="absolute"), jnp.array([1.5]), jnp.array([3.0]), a, jnp.array([1.0]), can_fall=True)
    np.testing.assert_allclose(r, [-1.5 - 0.125], rtol=1e-6)  # terminated: no bonus
    r = tracking_reward(cfg, jnp.array([1.5]), jnp.array([3.0]), a, jnp.array([0.0]), can_fall=False)
    np.testing.assert_allclose(r, [-(1.5**2) - 0.125], rtol=1e-6)
    # relative (the authors'): -|q - m| / span, span 2 -> -0.75
    r = tracking_reward(dataclasses.replace(cfg, reward="relative"), jnp.array([1.5]), jnp.array([3.0]), a, jnp.array([0.0]), True, 2.0)
    np.testing.assert_allclose(r, [-0.75 - 0.125 + 1.0], rtol=1e-6)
    # near-target tiers by channel: goal ((1, 0.5), (0.4, 0.7)), velocity ((0.4, 0.35), (0.22, 0.45))
    near = dataclasses.replace(cfg, reward="absolute", action_cost=0.0, goal_near_bonus=((1.0, 0.5), (0.4, 0.7)),
                               velocity_near_bonus=((0.4, 0.35), (0.22, 0.45)))  # fmt: skip
    q, m = jnp.array([2.7, 2.7, 2.3, 2.3, 1.5, 1.5]), jnp.full(6, 3.0)  # |err| 0.3, 0.3, 0.7, 0.7, 1.5, 1.5
    vel = jnp.array([False, True, False, True, False, True])
    r = tracking_reward(near, q, m, jnp.zeros((6, 2)), jnp.zeros(6), True, 1.0, vel)
    np.testing.assert_allclose(r, [-0.3 + 1.2 + 1, -0.3 + 0.35 + 1, -0.7 + 0.5 + 1, -0.7 + 1, -1.5 + 1, -1.5 + 1], rtol=1e-6)
    np.testing.assert_array_equal(near_bonus((), jnp.array([0.0, 5.0])), [0.0, 0.0])
    with pytest.raises(ConfigError, match="goal_near_bonus"):
        validate(dataclasses.replace(cfg, goal_near_bonus=((0.0, 1.0),)))
    with pytest.raises(ConfigError, match="velocity_near_bonus"):
        validate(dataclasses.replace(cfg, velocity_near_bonus=((0.3, -1.0),)))
    # span: |m| on velocity channels, the distance still to go on goal channels, at least 0.5
    task = T.Task(jnp.array([2, 3, 3, 0, 1, 0]), jnp.array([2.0, -2.5, -0.2, 5.0, -3.0, 1.0]))
    span = command_span(cfg, jnp.array([9.0, 9.0, 9.0, 1.0, 0.5, 0.9]), task)
    np.testing.assert_allclose(span, [2.0, 2.5, 0.5, 4.0, 3.5, 0.5], rtol=1e-6)


def test_relative_reward_span_is_taken_where_each_command_is_given():
    """On the simplified agent with a command switch every 10 steps: every step pays
    ``-|q - m| / span`` of the command in force, plus the near-target bonus of its channel, and a
    command's span is fixed at the step it is given, from the state the body is in then (a
    goal's distance to go, a velocity's size)."""
    cur = CurriculumConfig(horizons=(40,), horizon_epochs=(), vel_half_until=0, switches=(4,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, num_envs=8, rollouts_per_epoch=1000, reward="relative", action_cost=0.0, goal_near_bonus=((3.0, 0.5),),
                        velocity_near_bonus=((1.0, 0.25),))  # fmt: skip

    def body(s, k):
        ns = stack.step(s, jax.random.uniform(k, (stack.num_envs, 1), minval=-1, maxval=1))
        x, vx = stack.abstract_state(s)
        return ns, (s.info["task_id"], s.info["target"], s.info["command_span"], T.task_quantity(x, vx, s.info["task_id"]),
                    ns.metrics["task_quantity"], ns.reward)  # fmt: skip

    s0 = stack.reset(jax.random.PRNGKey(3))
    _, (tid, tgt, span, q_given, q_after, reward) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(4), 60)))(
        s0
    )
    tid, tgt, span, q_given, q_after, reward = map(np.asarray, (tid, tgt, span, q_given, q_after, reward))
    vel, err = np.asarray(T.IS_VELOCITY)[tid], np.abs(q_after - tgt)
    bonus = np.where(vel, 0.25 * (err < 1.0), 0.5 * (err < 3.0))
    assert 0 < np.sum(bonus[vel] > 0) < vel.sum() and 0 < np.sum(bonus[~vel] > 0) < (~vel).sum()  # each tier paid on some steps
    np.testing.assert_allclose(reward, -err / span + bonus, rtol=1e-5, atol=1e-6)
    new = np.concatenate([np.ones((1, 8), bool), (tid[1:] != tid[:-1]) | (tgt[1:] != tgt[:-1])])  # a command given at this step
    assert new.sum() >= 8 * 6  # the first command and a switch every 10 steps
    want = np.maximum(np.where(vel, np.abs(tgt), np.abs(tgt - q_given)), 0.5)
    np.testing.assert_allclose(span[new], want[new], rtol=1e-5)
    kept = ~new
    np.testing.assert_array_equal(span[1:][kept[1:]], span[:-1][kept[1:]])  # unchanged while the command holds


def test_goal_progress_pays_the_speed_toward_the_goal_in_force_across_switches_and_restarts():
    """``goal_progress`` adds ``w * clip((|x - m| - |x' - m|) / dt, +-cap)`` on goal channels only,
    ``m`` the command in force during the step and ``x'`` where the step ended, also on the step
    that ends an episode (whose next state is already the next episode's start)."""
    np.testing.assert_allclose(goal_progress(jnp.array([0.0, 0.0, 4.0, 2.9]), jnp.array([0.1, -0.1, 4.2, 3.1]), jnp.array([3.0, 3.0, 3.0, 3.0]),
                                             0.1, 1.5), [1.0, -1.0, -1.5, 0.0], rtol=1e-5, atol=1e-6)  # fmt: skip
    cfg = LowLevelConfig()
    with pytest.raises(ConfigError, match="goal_progress_cap"):
        validate(dataclasses.replace(cfg, goal_progress_cap=0.0))
    with pytest.raises(ConfigError, match="goal_progress"):
        validate(dataclasses.replace(cfg, goal_progress=-1.0))
    cur = CurriculumConfig(horizons=(25,), horizon_epochs=(), vel_half_until=0, switches=(2,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, num_envs=8, horizon=25, rollouts_per_epoch=1000, reward="absolute", action_cost=0.0, goal_progress=0.5,
                        goal_progress_cap=0.3)  # fmt: skip
    dt = stack.dt

    def body(s, k):
        ns = stack.step(s, jax.random.uniform(k, (stack.num_envs, 1), minval=-1, maxval=1))
        return ns, (s.info["task_id"], s.info["target"], stack.abstract_state(s)[0], ns.metrics["task_quantity"], ns.done, ns.reward)

    s0 = stack.reset(jax.random.PRNGKey(5))
    _, (tid, tgt, x0, q_after, done, reward) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(6), 60)))(s0)
    tid, tgt, x0, q_after, done, reward = map(np.asarray, (tid, tgt, x0, q_after, done, reward))
    vel = np.asarray(T.IS_VELOCITY)[tid]
    speed = (np.abs(x0 - tgt) - np.abs(q_after - tgt)) / dt
    want = -np.abs(q_after - tgt) + np.where(vel, 0.0, 0.5 * np.clip(speed, -0.3, 0.3))
    np.testing.assert_allclose(reward, want, rtol=1e-5, atol=1e-5)
    goal = ~vel
    assert np.any(goal & (np.abs(speed) > 0.3)) and np.any(goal & (np.abs(speed) < 0.3))  # the cap binds on some steps only
    assert np.any(goal & (done > 0)) and np.any(vel)  # restarts and velocity channels covered


def _smai_stack(cur: CurriculumConfig, num_envs: int = 3, horizon: int = 40, **kw):
    """The SMAI wrapper around the simplified agent's training stack (cheap to compile; the
    wrapper only needs a task env)."""
    env = envs.make("simplified", horizon=horizon)
    cfg = dataclasses.replace(LowLevelConfig(), env=env_config("simplified", horizon=horizon), curriculum=cur, **kw)
    return SMAIWrapper(envs.wrap(env, num_envs), cfg, training=True)


def _rollout(stack, steps: int, seed: int = 0):
    def body(s, k):
        ns = stack.step(s, jax.random.uniform(k, (stack.num_envs, 1), minval=-1, maxval=1))
        return ns, (s.obs, ns.info["last_obs"], ns.obs, ns.info["steps"], ns.done, ns.info["epoch"], ns.info["horizon"])

    s0 = stack.reset(jax.random.PRNGKey(seed))
    return s0, jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(seed + 1), steps)))(s0)[1]


def test_command_switches_exactly_at_scheduled_steps():
    """Horizon 40, C = 4: Delta = 10, so g changes after steps 10, 20, 30 of each episode and at
    each restart, never in between; the replay's next observation keeps the old command."""
    cur = CurriculumConfig(horizons=(40,), horizon_epochs=(), vel_half_until=0, switches=(4,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, rollouts_per_epoch=1000)
    s0, (obs, last, nobs, steps, done, _, _) = _rollout(stack, 80)
    g, g_last, g_next = obs[..., 2:], last[..., 2:], nobs[..., 2:]
    changed = np.any(np.asarray(g_next) != np.asarray(g), axis=-1)  # (T, envs)
    due = np.asarray(steps) % 10 == 0  # steps after the step: 10, 20, 30 and 0 at a restart
    # a redraw may by chance keep the same channel but never the same float target
    np.testing.assert_array_equal(changed, due)
    np.testing.assert_array_equal(np.asarray(g_last), np.asarray(g))  # the next obs of a transition: old command
    assert np.asarray(done)[39].all() and not np.asarray(done)[:39].any()
    np.testing.assert_array_equal(np.asarray(s0.obs[:, 2:]), smai(s0.info["task_id"], s0.info["target"]))


def test_velocity_halving_horizon_stages_and_performance_switch():
    """Epochs count finished episodes (2 per epoch over 3 envs): velocity commands are halved
    before E_vel and restarted episodes take the staged horizon; a performance switch with
    probability 1 and a huge threshold redraws the command at every step."""
    cur = CurriculumConfig(horizons=(5, 10), horizon_epochs=(2,), vel_half_until=3, switches=(0,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, horizon=10, rollouts_per_epoch=2)
    _, (obs, _, nobs, _steps, done, epoch, horizon) = _rollout(stack, 30)
    g = np.asarray(obs[..., 2:])
    mag = g.sum(-1)
    epoch, horizon, done = np.asarray(epoch), np.asarray(horizon), np.asarray(done)
    vel = np.abs(g[..., 2:]).sum(-1) > 0
    ep_before = np.concatenate([np.zeros((1, 3), int), epoch[:-1]])
    early = vel & (ep_before < 3)
    assert early.any() and np.all(np.abs(mag[early]) <= 1.5 + 1e-6) and np.all(np.abs(mag[early]) >= 0.5 - 1e-6)
    assert (vel & (ep_before >= 4)).sum() == 0 or np.all(np.abs(mag[vel & (ep_before >= 4)]) >= 1.0 - 1e-6)
    # episodes restarted at epoch >= 2 run 10 steps, before: 5
    np.testing.assert_array_equal(horizon[done > 0], np.where(epoch[done > 0] >= 2, 10, 5))
    eager = _smai_stack(dataclasses.replace(cur, perf_switch_prob=1.0, perf_switch_threshold=1e9), horizon=10, rollouts_per_epoch=2)
    _, (obs, _, nobs, *_rest) = _rollout(eager, 6)
    assert np.all(np.any(np.asarray(nobs[..., 2:]) != np.asarray(obs[..., 2:]), axis=-1))


@pytest.mark.parametrize("bad", [dict(horizons=(300, 200), horizon_epochs=(5,)), dict(switches=(0, 2), switch_epochs=())])
def test_curriculum_config_errors(bad):
    with pytest.raises(ConfigError, match="curriculum"):
        validate(LowLevelConfig(curriculum=dataclasses.replace(WALKER, **bad)))


def test_task_targets_unchanged_by_goal_scaling():
    cur = dataclasses.replace(WALKER, vel_half_until=10**6)
    stack = _smai_stack(cur, horizon=300)
    task = stack._draw(jax.random.split(jax.random.PRNGKey(0), 200), jnp.zeros(200, jnp.int32))
    goal = np.asarray(~T.IS_VELOCITY[task.task_id])
    tgt = np.abs(np.asarray(task.target))
    assert tgt[goal].max() > 5.0 and tgt[~goal].max() <= 1.5 + 1e-6


def test_staggered_starts_spread_the_first_episodes():
    """``stagger_starts``: first horizons drawn per env in [1, H]; an env that finishes goes on
    with the curriculum's horizon, and the first episodes end at those drawn steps."""
    cur = CurriculumConfig(horizons=(40,), horizon_epochs=(), vel_half_until=0, switches=(0,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, num_envs=16, stagger_starts=True)
    s0, (_, _, _, _steps, done, _, horizon) = _rollout(stack, 45)
    first = np.asarray(s0.info["horizon"])
    assert first.min() >= 1 and first.max() <= 40 and len(set(first.tolist())) > 4
    first_done = np.argmax(np.asarray(done) > 0, axis=0) + 1  # step at which each env's first episode ended
    np.testing.assert_array_equal(first_done, first)
    np.testing.assert_array_equal(np.asarray(horizon)[-1], 40)  # later episodes: the curriculum's H
    plain = _smai_stack(cur, num_envs=16).reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(plain.info["horizon"], 40)


def test_controller_obs_x_modes_by_hand():
    """x (entry 0) as is, hidden on velocity channels, or relative to the goal; then ``g``."""
    from remap_jax.low_level import controller_obs

    body, ids, m = jnp.array([[5.0, 1.0], [5.0, 1.0]]), jnp.array([0, 2]), jnp.array([7.0, 2.0])
    g = [[7.0, 0, 0, 0], [0, 0, 2.0, 0]]
    expect = {"absolute": [[5.0, 1.0], [5.0, 1.0]], "hidden_on_velocity": [[5.0, 1.0], [0.0, 1.0]], "relative": [[-2.0, 1.0], [0.0, 1.0]]}
    for mode, head in expect.items():
        np.testing.assert_array_equal(controller_obs(mode, body, ids, m), np.concatenate([head, g], -1), err_msg=mode)


def test_relative_x_reaches_the_policy_and_the_replay_alike():
    """With ``x_observation="relative"`` the training stack's observation shows ``x - m`` on goal
    channels and 0 on velocity channels; the replay's next observation (``last_obs``, under the
    old command) equals the next observation wherever the command and the episode go on."""
    cur = CurriculumConfig(horizons=(40,), horizon_epochs=(), vel_half_until=0, switches=(4,), switch_epochs=(), perf_switch_prob=0.0)
    stack = _smai_stack(cur, num_envs=8, rollouts_per_epoch=1000, x_observation="relative")

    def body(s, k):
        ns = stack.step(s, jax.random.uniform(k, (stack.num_envs, 1), minval=-1, maxval=1))
        return ns, (ns.obs, ns.info["last_obs"], ns.info["body_obs"], ns.info["task_id"], ns.info["target"], ns.info["steps"])

    s0 = stack.reset(jax.random.PRNGKey(0))
    obs, last, body_obs, ids, m, steps = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 60)))(s0)[1]
    vel = np.asarray(T.IS_VELOCITY[ids])
    np.testing.assert_allclose(np.asarray(obs[..., 0]), np.where(vel, 0.0, np.asarray(body_obs[..., 0] - m)), atol=1e-6)
    assert vel.any() and (~vel).any()
    goes_on = np.asarray(steps) % 10 != 0  # the step neither switched the command nor restarted
    assert goes_on.any() and (~goes_on).any()
    np.testing.assert_array_equal(np.asarray(last)[goes_on], np.asarray(obs)[goes_on])
