"""Training wrappers: episode limit (truncation kept apart from termination), vmap, auto-reset.

Stack, inside out: ``TaskEnv -> EpisodeWrapper -> VmapWrapper -> AutoResetWrapper``
(:func:`wrap`).  The horizon is a traced value, ``state.info["horizon"]``, so a curriculum can
change it with :func:`set_horizon` without recompiling.

Flags after a step: ``done`` is 1 when the episode ended for either reason;
``info["truncation"]`` is 1 only when it ended because the horizon was reached while the body
had not terminated, so SAC bootstraps through truncation and not through termination.

Auto-reset starts a new episode with a freshly sampled task for every env that is done.  Its
initial physics state depends on ``reset_mode``:

* ``"cached"`` (default, brax's own choice): each env restarts from the initial physics state
  of its first reset; no physics is computed at a reset, so the wrapper costs next to nothing
  over the raw env even when bodies fall every few steps.
* ``"fresh"``: a full reset (new reset noise, ``mjx.forward``) of the done envs.  On an H100
  with 4096 falling bodies this costs about 20% (docs/benchmarks.md).

``restart_branch`` says when the restart is computed: ``"cond"`` (default) only on steps where
some env is done (a ``lax.cond`` over the batch), ``"always"`` on every step, selected per env
as brax's own auto-reset does.  Both give the same states; on a GPU a ``cond`` reads its
predicate on the host once per step, which ``"always"`` avoids at the price of the restart's
work on every step (``experiments/bench_envs.py`` times both).
``info["last_obs"]`` holds the observation before the reset, which a replay buffer stores as
the next observation of the last transition.
"""

from __future__ import annotations

import envs._quiet  # noqa: F401  (before brax: its and mujoco.mjx's import-time noise)

# isort: split

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

from envs.base import TaskEnv
from envs.tasks import Task, sample_task

# info entries that carry over an auto-reset instead of being taken from the fresh episode
_CARRY_OVER = ("truncation", "horizon", "autoreset_key", "last_obs")


def set_horizon(state: State, horizon: int | jax.Array) -> State:
    """A state whose episodes end after ``horizon`` steps (traced: no recompilation)."""
    h = jnp.broadcast_to(jnp.asarray(horizon, jnp.int32), state.info["horizon"].shape)
    return state.replace(info={**state.info, "horizon": h})


class EpisodeWrapper(Wrapper):
    """Counts steps and ends the episode at ``info["horizon"]`` with a truncation flag."""

    def __init__(self, env: TaskEnv, horizon: int):
        super().__init__(env)
        if horizon <= 0:
            raise ValueError(f"horizon must be > 0, got {horizon}")
        self.horizon = int(horizon)

    def _init(self, state: State) -> State:
        info = {
            **state.info,
            "steps": jnp.zeros((), jnp.int32),
            "horizon": jnp.asarray(self.horizon, jnp.int32),
            "truncation": jnp.zeros((), jnp.float32),
        }
        return state.replace(info=info)

    def reset(self, rng: jax.Array) -> State:
        return self._init(self.env.reset(rng))

    def reset_with_task(self, rng: jax.Array, task: Task) -> State:
        return self._init(self.env.reset_with_task(rng, task))

    def step(self, state: State, action: jax.Array) -> State:
        nstate = self.env.step(state, action)
        steps = state.info["steps"] + 1
        at_limit = steps >= state.info["horizon"]
        terminated = nstate.done > 0
        done = jnp.where(at_limit | terminated, 1.0, 0.0).astype(jnp.float32)
        truncation = jnp.where(at_limit & ~terminated, 1.0, 0.0).astype(jnp.float32)
        return nstate.replace(done=done, info={**nstate.info, "steps": steps, "truncation": truncation})


class VmapWrapper(Wrapper):
    """``num_envs`` copies of the env; ``reset`` splits one key, ``reset_batch`` takes a key each."""

    def __init__(self, env: Env, num_envs: int):
        super().__init__(env)
        if num_envs <= 0:
            raise ValueError(f"num_envs must be > 0, got {num_envs}")
        self.num_envs = int(num_envs)

    def reset(self, rng: jax.Array) -> State:
        return self.reset_batch(jax.random.split(rng, self.num_envs))

    def reset_batch(self, keys: jax.Array) -> State:
        return jax.vmap(self.env.reset)(keys)

    def reset_with_task(self, rng: jax.Array, task: Task) -> State:
        """Reset with one task per env (``task`` fields of shape ``(num_envs,)``)."""
        return jax.vmap(self.env.reset_with_task)(jax.random.split(rng, self.num_envs), task)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)

    def set_task(self, state: State, task: Task) -> State:
        return jax.vmap(self.env.set_task)(state, task)

    def abstract_state(self, state: State) -> tuple[jax.Array, jax.Array]:
        return jax.vmap(self.env.abstract_state)(state)

    def task_quantity(self, state: State, channel: jax.Array) -> jax.Array:
        return jax.vmap(self.env.task_quantity)(state, channel)


def select(mask: jax.Array, new, old):
    """Per env (leading axes of ``mask``), ``new`` where ``mask`` else ``old``, leaf by leaf."""

    def sel(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (o.ndim - mask.ndim)), n, o)

    return jax.tree_util.tree_map(sel, new, old)


def step_or_hold(move: jax.Array, s: State, ns: State, alive: jax.Array, fall_step: jax.Array, t: jax.Array):
    """An evaluation's step ``s -> ns`` (the ``t``-th of its episodes, without auto-reset),
    taken per env where ``move``: ``(s', alive', fall_step')``, a body that fell (terminated,
    not truncated) marked not alive, with the step it fell at, and held where it fell from then
    on (its ``move`` is then false)."""
    fell = move & (ns.done > 0) & (ns.info["truncation"] == 0)
    return select(move, ns, s), jnp.where(fell, 0.0, alive), jnp.where(fell, t + 1, fall_step)


class AutoResetWrapper(Wrapper):
    """Restarts every done env of a batch with a new task (see the module docstring for modes)."""

    def __init__(self, env: VmapWrapper, reset_mode: str = "cached", restart_branch: str = "cond"):
        super().__init__(env)
        if reset_mode not in ("cached", "fresh"):
            raise ValueError(f"reset_mode must be 'cached' or 'fresh', got {reset_mode!r}")
        if restart_branch not in ("cond", "always"):
            raise ValueError(f"restart_branch must be 'cond' or 'always', got {restart_branch!r}")
        self.num_envs = env.num_envs
        self.reset_mode = reset_mode
        self.restart_branch = restart_branch

    def _init(self, state: State, rng: jax.Array) -> State:
        info = {**state.info, "autoreset_key": jax.random.split(rng, self.num_envs), "last_obs": state.obs}
        if self.reset_mode == "cached":
            info["first_pipeline_state"], info["first_obs"] = state.pipeline_state, state.obs
        return state.replace(info=info)

    def reset(self, rng: jax.Array) -> State:
        k_env, k_auto = jax.random.split(rng)
        return self._init(self.env.reset(k_env), k_auto)

    def reset_with_task(self, rng: jax.Array, task: Task) -> State:
        k_env, k_auto = jax.random.split(rng)
        return self._init(self.env.reset_with_task(k_env, task), k_auto)

    def step(self, state: State, action: jax.Array) -> State:
        nstate = self.env.step(state, action)
        nstate = nstate.replace(info={**nstate.info, "last_obs": nstate.obs})
        done = nstate.done > 0
        restart = self._restart_cached if self.reset_mode == "cached" else self._restart_fresh
        if self.restart_branch == "always":
            return restart(nstate, done)  # per-env selects only: envs that are not done keep their state
        # batch-level cond: steps on which no env is done skip the restart entirely
        return jax.lax.cond(jnp.any(done), lambda s: restart(s, done), lambda s: s, nstate)

    def _split_keys(self, s: State, done: jax.Array) -> tuple[jax.Array, jax.Array]:
        keys = jax.vmap(jax.random.split)(s.info["autoreset_key"])
        return jnp.where(done[:, None], keys[:, 0], s.info["autoreset_key"]), keys[:, 1]

    def _restart_fresh(self, s: State, done: jax.Array) -> State:
        carry_key, reset_key = self._split_keys(s, done)
        fresh = self.env.reset_batch(reset_key)
        info = {k: (v if k in _CARRY_OVER else select(done, fresh.info[k], v)) for k, v in s.info.items()}
        info["autoreset_key"] = carry_key
        return s.replace(
            pipeline_state=select(done, fresh.pipeline_state, s.pipeline_state),
            obs=select(done, fresh.obs, s.obs),
            info=info,
        )

    def _restart_cached(self, s: State, done: jax.Array) -> State:
        carry_key, task_key = self._split_keys(s, done)
        base = self.unwrapped
        task = jax.vmap(lambda k: sample_task(k, base.cfg.tasks))(task_key)
        old = Task(s.info["task_id"], s.info["target"])
        restarted = s.replace(
            pipeline_state=select(done, s.info["first_pipeline_state"], s.pipeline_state),
            obs=select(done, s.info["first_obs"], s.obs),
            info={**s.info, "steps": jnp.where(done, 0, s.info["steps"]), "autoreset_key": carry_key},
        )
        # metrics keep the finished step's values; only the task and the physics restart
        switched = self.env.set_task(restarted, select(done, task, old))
        return switched.replace(metrics=s.metrics)


def random_action_scan(step, state, key: jax.Array, action_shape: tuple[int, ...], steps: int, record=None):
    """``steps`` calls of ``step(state, action)`` with uniform random actions in ``[-1, 1]``, as
    one ``lax.scan``; ``record(old, new)`` picks what to stack per step.  Returns
    ``(final_state, records)``."""

    def body(carry, _):
        s, k = carry
        k, k_act = jax.random.split(k)
        ns = step(s, jax.random.uniform(k_act, action_shape, minval=-1.0, maxval=1.0))
        return (ns, k), (() if record is None else record(s, ns))

    (state, _), out = jax.lax.scan(body, (state, key), None, length=steps)
    return state, out


def wrap(
    env: TaskEnv, num_envs: int, horizon: int | None = None, auto_reset: bool = True, reset_mode: str = "cached",
    restart_branch: str = "cond",
) -> Wrapper:  # fmt: skip
    """The batched training stack around ``env``; ``horizon`` defaults to ``env.cfg.horizon``."""
    wrapped: Wrapper = VmapWrapper(EpisodeWrapper(env, env.cfg.horizon if horizon is None else horizon), num_envs)
    return AutoResetWrapper(wrapped, reset_mode, restart_branch) if auto_reset else wrapped
