"""Several bodies' SMAI controllers trained side by side as one jitted program.

On a GPU one update of a controller (4x300 networks, batch 256) is bound by kernel latency, not
arithmetic (``docs/benchmarks.md``), and four bodies trained as four processes share the GPU
no better than one after another
(``docs/results/gpu-paper-preset-four-controllers-side-by-side-on-one-h100.md``).  Here the
bodies' updates are one ``jax.vmap``: each layer of every body's networks is one batched
matmul, so ``B`` bodies take about the kernel launches of one.

To be stacked, every body's learner is padded to the widest observation and action of the
group: observations get zeros at the end (normalised, still zeros), and the policy acts in
``act_max`` dimensions under its body's ``action_mask`` (:func:`remap_jax.sac.agent.make_agent`),
so the padded dimensions are 0 in every action, absent from the log-probabilities and from the
target entropy: the same SAC as the body's own.  Each body keeps its own env stack, reward,
curriculum (:class:`remap_jax.low_level.SMAIWrapper`), replay rows (padded) and counters; a body
whose training is done (its epochs or its env-step budget, kept as data so that any budgets
share one program, :func:`remap_jax.low_level.training_done`, checked after every step) stops stepping
(``lax.cond``) and its learner is frozen while the others go on.  :func:`unpad` gives a body's
controller at its own sizes, the same functions (``tests/test_low_level_group.py``), which
:func:`remap_jax.low_level.save_controller` saves as any other.

With ``LowLevelGroupConfig.seeds = S`` every body has ``S`` independent learners (members
``b * S + k``): the body's env stack steps its seeds as one ``vmap``, and the members' updates
are the same one ``vmap`` over all bodies x seeds.  The SAC hyperparameters may differ per
member (:func:`member_hparams`): a sweep across the seeds in the same program.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from remap_jax import replay
from remap_jax.config import ConfigError, LowLevelConfig, LowLevelGroupConfig, validate
from remap_jax.env_train import tracking_metrics
from remap_jax.hparams import SACHParams
from remap_jax.low_level import make_low_level, training_done
from remap_jax.sac import losses as L
from remap_jax.sac.agent import AgentState, make_agent
from remap_jax.sac.train import SACProgram, chunk_scan, prefill_scan, transition, update_scan


class GroupState(NamedTuple):
    agent: AgentState  # every leaf with a leading member axis (bodies x seeds), padded sizes
    env_state: tuple  # one env state per body, every leaf with a leading seed axis
    buffer: replay.ReplayState  # leading member axis, padded rows
    key: jax.Array
    env_steps: jax.Array  # (M,) int32, transitions simulated per member (prefill included)
    episodes: jax.Array  # (M,) int32
    budget: jax.Array  # (M,) int32, each member's env-step budget (0: none); data, not a constant


class GroupProgram(NamedTuple):
    init: Callable[[jax.Array, SACHParams, jax.Array], GroupState]  # (key, hp, budget)
    run_chunk: Callable[[GroupState, SACHParams, int], tuple[GroupState, dict]]
    epochs: Callable[[GroupState], jax.Array]  # (M,) each member's curriculum epoch
    done: Callable[[GroupState], jax.Array]  # (M,) bool, each member's training is over
    bodies: tuple[SACProgram, ...]  # each body's own program (its stacks, its unpadded agent)
    obs_sizes: tuple[int, ...]  # per body
    act_sizes: tuple[int, ...]
    obs_size: int  # the padded sizes
    act_size: int
    budget: np.ndarray  # (M,) int32, the members' ``max_env_steps``: ``init``'s usual ``budget``
    seeds: int  # members per body; member ``m`` is seed ``m % seeds`` of body ``m // seeds``


def action_masks(act_sizes: Sequence[int]) -> jax.Array:
    """``(B, act_max)``: 1 on each body's own action dimensions, 0 on the padding."""
    act_max = max(act_sizes)
    return jnp.asarray([[1.0] * a + [0.0] * (act_max - a) for a in act_sizes], jnp.float32)


def _body(tree, m: int):
    """Member ``m``'s slice of a tree stacked along a leading member axis."""
    return jax.tree_util.tree_map(lambda x: x[m], tree)


def member_names(agents: Sequence[str], seeds: int) -> tuple[str, ...]:
    """The members' names, body-major: the body's own name with one seed, ``<agent>_s<k>`` with several."""
    return tuple(a if seeds == 1 else f"{a}_s{k}" for a in agents for k in range(seeds))


def member_hparams(n_bodies: int, seeds: int, shared: Mapping[str, float] | None = None,
                   per_seed: Mapping[str, Sequence[float]] | None = None) -> SACHParams:  # fmt: skip
    """The SAC hyperparameters of a group's ``n_bodies x seeds`` members, one value per member
    (leaves ``(M,)``, members body-major as :func:`member_names`): the defaults, ``shared``'s
    values for every member, and ``per_seed[name][k]`` for each body's seed ``k`` (a sweep
    across the seeds, one compiled program: ``low_level_group.py --seed-hp gamma=0.99,0.995``)."""
    base = SACHParams.default(**(shared or {}))
    out = {f.name: np.full(n_bodies * seeds, float(getattr(base, f.name)), np.float32) for f in dataclasses.fields(base)}
    for name, values in (per_seed or {}).items():
        if len(values) != seeds or name in (shared or {}):
            raise ConfigError(
                "seed_hp", f"{name}={','.join(f'{v:g}' for v in values)}", f"one value per seed ({seeds}), a name not also shared"
            )
        out[name] = np.tile(np.asarray(values, np.float32), n_bodies)
    return SACHParams(**{k: jnp.asarray(v) for k, v in out.items()})


@functools.lru_cache(maxsize=8)
def make_low_level_group(group: LowLevelGroupConfig) -> GroupProgram:
    """The program for ``group.bodies`` x ``group.seeds`` (see the module docstring); every
    body's config as for :func:`remap_jax.low_level.make_low_level`, the SAC settings shared.
    A body's seeds step their envs as one ``vmap`` of its stack, every member's learner is a
    slice of one ``vmap``.  One program per config in a process, as for
    :func:`remap_jax.low_level.make_low_level`."""
    validate(group)
    cfgs: tuple[LowLevelConfig, ...] = group.bodies
    sac, n_seeds = cfgs[0].sac, group.seeds
    progs = tuple(make_low_level(c) for c in cfgs)
    obs_sizes = tuple(int(p.stack.observation_size) for p in progs)
    act_sizes = tuple(int(p.stack.unwrapped.action_size) for p in progs)
    obs_max, act_max, n = max(obs_sizes), max(act_sizes), len(cfgs) * n_seeds
    masks = jnp.repeat(action_masks(act_sizes), n_seeds, axis=0)  # (M, act_max)
    member_cfgs = tuple(c for c in cfgs for _ in range(n_seeds))

    def agent_for(mask: jax.Array | None):
        return make_agent(obs_max, act_max, sac, mask, parallel=cfgs[0].parallel)

    def pad_obs(x: jax.Array, b: int) -> jax.Array:
        return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, obs_max - obs_sizes[b])])

    def padded_row(b: int, s, a: jax.Array, ns) -> L.Transition:
        """Body ``b``'s replay row (:func:`remap_jax.sac.train.transition`) at the padded sizes;
        ``a`` is already padded."""
        t = transition(s, a, ns)
        return t._replace(obs=pad_obs(t.obs, b), next_obs=pad_obs(t.next_obs, b))

    def per_seed(fn, *trees):
        """``fn`` over each seed's slice of ``trees`` (leading seed axis): a ``vmap``, or with one
        seed ``fn`` on the slice itself (its ``lax.cond``s stay branches, the program as it
        was before seeds)."""
        if n_seeds > 1:
            return jax.vmap(fn)(*trees)
        out = fn(*(jax.tree_util.tree_map(lambda x: x[0], t) for t in trees))
        return jax.tree_util.tree_map(lambda x: x[None], out)

    def seeds_of(tree, b: int):
        """Body ``b``'s members' slice (leading seed axis) of a member-stacked tree."""
        return jax.tree_util.tree_map(lambda x: x[b * n_seeds : (b + 1) * n_seeds], tree)

    def epochs(state: GroupState) -> jax.Array:
        return jnp.concatenate([s.info["epoch"][:, 0] for s in state.env_state])

    def done(state: GroupState) -> jax.Array:
        ep = epochs(state)
        return jnp.stack([training_done(c, ep[m], state.env_steps[m], state.budget[m]) for m, c in enumerate(member_cfgs)])

    def stacked(trees: Sequence):
        return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *trees)

    def freeze(active: jax.Array, new, old):
        return jax.tree_util.tree_map(lambda a, o: jnp.where(active.reshape((-1,) + (1,) * (a.ndim - 1)), a, o), new, old)

    def env_step(state: GroupState, key: jax.Array, prefill: bool) -> tuple[GroupState, dict]:
        active = ~done(state)
        keys = jax.random.split(key, n).reshape(len(cfgs), n_seeds, -1)
        env_states, rows, stats, metrics = [], [], [], []
        for b, prog in enumerate(progs):
            s, ag, agent_b = state.env_state[b], seeds_of(state.agent, b), agent_for(masks[b * n_seeds])
            on = active[b * n_seeds : (b + 1) * n_seeds]
            obs = pad_obs(s.obs, b)
            a = per_seed(agent_b.act_prefill if prefill else agent_b.act, ag, obs, keys[b])

            def step(s, a, on, prog=prog, b=b):
                return jax.lax.cond(on, lambda: prog.stack.step(s, a[:, : act_sizes[b]]), lambda: s)

            ns = per_seed(step, s, a, on)
            env_states.append(ns)
            rows.append(per_seed(lambda s, a, ns, b=b: padded_row(b, s, a, ns), s, a, ns))
            stats.append(per_seed(agent_b.observe, ag, obs).obs_stats)
            logged = jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=-1), tracking_metrics(ns))  # (seeds, envs) -> (seeds,)
            metrics.append(
                {"reward": jnp.mean(ns.reward, axis=-1), **logged, "episodes_done": jnp.sum(ns.done, axis=-1).astype(jnp.int32) * on}
            )
        m = stacked(metrics)
        agent = state.agent._replace(obs_stats=freeze(active, stacked(stats), state.agent.obs_stats))
        buffer = jax.vmap(replay.add)(state.buffer, stacked(rows))
        state = state._replace(agent=agent, env_state=tuple(env_states), buffer=buffer,
                               env_steps=state.env_steps + sac.num_envs * active.astype(jnp.int32),
                               episodes=state.episodes + m["episodes_done"])  # fmt: skip
        return state, m

    def per_member(hp: SACHParams) -> SACHParams:
        """``hp`` with a leading member axis: scalars are every member's, ``(M,)`` leaves one
        value per member (:func:`member_hparams`)."""
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)), hp)

    def init(key: jax.Array, hp: SACHParams, budget: jax.Array) -> GroupState:
        """The group's state after the prefill; ``budget``: ``(M,)`` env-step budgets, an
        argument (usually ``GroupProgram.budget``), so that runs of any budgets share one
        compiled program; ``hp``: every member's, or one per member (:func:`member_hparams`)."""
        k_agent, k_env, k_pre, key = jax.random.split(key, 4)
        agents = jax.vmap(lambda k, h: agent_for(None).init(k, h))(jax.random.split(k_agent, n), per_member(hp))
        # brax keeps `std_eps` a Python float; stacked it is a weakly typed array, which a
        # checkpoint gives back strongly typed (another program to compile on --resume)
        agents = agents._replace(obs_stats=agents.obs_stats.replace(std_eps=jnp.asarray(agents.obs_stats.std_eps, jnp.float32)))
        env_keys = jax.random.split(k_env, n).reshape(len(cfgs), n_seeds, -1)
        env_states = tuple(per_seed(p.stack.reset, k) for p, k in zip(progs, env_keys, strict=True))
        first = _body(env_states[0], 0)
        example = _body(padded_row(0, first, jnp.zeros((sac.num_envs, act_max)), first), 0)
        buffer = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), replay.init(example, sac.replay_size))
        zeros = jnp.zeros(n, jnp.int32)
        state = GroupState(agents, env_states, buffer, key, zeros, zeros, jnp.asarray(budget, jnp.int32).reshape(n))
        return prefill_scan(env_step, state, k_pre, sac.prefill_steps)

    def update(state: GroupState, hp: SACHParams, key: jax.Array) -> tuple[AgentState, dict]:
        def one(ag, buf, mask, k, h):
            return update_scan(agent_for(mask), sac, ag, buf, h, k)

        new, m = jax.vmap(one)(state.agent, state.buffer, masks, jax.random.split(key, n), per_member(hp))
        return freeze(~done(state), new, state.agent), m

    def run_chunk(state: GroupState, hp: SACHParams, n_steps: int) -> tuple[GroupState, dict]:
        """``n_steps`` vectorized steps of every member, each followed by the members' updates;
        the metrics are per member (leading axis), means over the chunk."""

        state, metrics = chunk_scan(env_step, lambda st, k: update(st, hp, k), state, n_steps)
        return state, jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), metrics)

    budgets = np.asarray([c.max_env_steps for c in member_cfgs], np.int32)
    budgets.setflags(write=False)  # the program is shared by every caller with this config
    return GroupProgram(init, run_chunk, epochs, done, progs, obs_sizes, act_sizes, obs_max, act_max, budgets, n_seeds)


# --------------------------------------------------------------------------- padding


def _mlp_slices(mlp: dict, rows: np.ndarray | None, cols: np.ndarray | None) -> dict:
    """An MLP's parameters with its first layer's input ``rows`` and its last layer's output
    ``cols`` kept (kernels ``(..., in, out)``, biases ``(..., out)``; leading ensemble axes kept)."""
    names = sorted(mlp, key=lambda name: int(name.rsplit("_", 1)[1]))
    out = dict(mlp)
    if rows is not None:
        out[names[0]] = {**out[names[0]], "kernel": jnp.take(out[names[0]]["kernel"], rows, axis=-2)}
    if cols is not None:
        last = out[names[-1]]
        out[names[-1]] = {"kernel": jnp.take(last["kernel"], cols, axis=-1), "bias": jnp.take(last["bias"], cols, axis=-1)}
    return out


def param_slicers(group: GroupProgram, b: int) -> tuple[Callable[[dict], dict], Callable[[dict], dict]]:
    """Functions from padded actor / critic parameters (or trees shaped like them: gradients,
    Adam moments) to body ``b``'s own: the actor's first layer keeps the body's observation
    rows and its last layer the body's ``(mean, log_std)`` columns (of each distribution's
    atoms too, for C51 critics the output is untouched); the critics' first layer keeps the
    body's ``(obs, action)`` rows."""
    obs, act, obs_max, act_max = group.obs_sizes[b], group.act_sizes[b], group.obs_size, group.act_size
    keep_obs = np.arange(obs)
    keep_sa = np.r_[0:obs, obs_max : obs_max + act]
    keep_out = np.r_[0:act, act_max : act_max + act]

    def actor(p: dict) -> dict:
        return {"params": {k: _mlp_slices(v, keep_obs, keep_out) for k, v in p["params"].items()}}

    def critic(p: dict) -> dict:
        return {"params": {k: _mlp_slices(v, keep_sa, None) for k, v in p["params"].items()}}

    return actor, critic


def _sliced_moments(opt, params, fn: Callable[[dict], dict]):
    """An optimiser state with Adam's ``mu``/``nu`` sliced by ``fn`` like ``params`` (raveled
    moments, under ``SACConfig.flat_optimizer``, are unraveled, sliced and raveled again)."""
    _, unravel = jax.flatten_util.ravel_pytree(params)

    def cut(m):
        return jax.flatten_util.ravel_pytree(fn(unravel(m)))[0] if isinstance(m, jax.Array) else fn(m)

    def fix(x):
        return x._replace(mu=cut(x.mu), nu=cut(x.nu)) if isinstance(x, optax.ScaleByAdamState) else x

    return jax.tree_util.tree_map(fix, opt, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))


def _unpadded(group: GroupProgram, m: int, padded: AgentState) -> AgentState:
    """Member ``m``'s padded learner (one member's slice of the group's) at its body's own sizes."""
    b = m // group.seeds
    actor, critic = param_slicers(group, b)
    obs = group.obs_sizes[b]
    stats = padded.obs_stats
    stats = stats.replace(**{f: getattr(stats, f)[..., :obs] for f in ("mean", "std", "summed_variance")})
    return padded._replace(
        actor_params=actor(padded.actor_params),
        critic_params=critic(padded.critic_params),
        target_params=critic(padded.target_params),
        actor_opt=_sliced_moments(padded.actor_opt, padded.actor_params, actor),
        critic_opt=_sliced_moments(padded.critic_opt, padded.critic_params, critic),
        obs_stats=stats,
    )


def _check_layout(group: GroupProgram, m: int, agent: AgentState) -> None:
    b = m // group.seeds
    template = jax.eval_shape(lambda: group.bodies[b].agent.init(jax.random.PRNGKey(0), SACHParams.default()))
    want, got = jax.tree_util.tree_map(jnp.shape, template), jax.tree_util.tree_map(jnp.shape, agent)
    if jax.tree_util.tree_structure(template) != jax.tree_util.tree_structure(agent) or want != got:
        raise ValueError(
            f"member {m} ({group.bodies[b].stack.unwrapped.__class__.__name__}): a learner of another layout than its own: {got} vs {want}"
        )


def unpad(group: GroupProgram, state: GroupState, m: int) -> AgentState:
    """Member ``m``'s learner at its body's own observation and action sizes: the same actor,
    critics, targets, temperature, observation statistics and Adam moments without the
    padding, so it acts, is evaluated, saved and continued as a controller trained alone."""
    out = _unpadded(group, m, _body(state.agent, m))
    _check_layout(group, m, out)
    return out


def _is_float(x) -> bool:
    return bool(jnp.issubdtype(jnp.result_type(x), jnp.floating))


def pad(group: GroupProgram, state: GroupState, b: int, own: AgentState) -> GroupState:
    """``state`` with member ``b``'s learner replaced by ``own`` (a learner at its body's own
    sizes, e.g. a saved controller), the inverse of :func:`unpad`: ``own``'s values go where
    :func:`unpad` reads them, and the padding keeps ``state``'s values (weights on inputs that
    are always zero, outputs that are masked, statistics of zeros).  The placement is the
    transpose of :func:`unpad`'s slicing (a gather), so the two cannot disagree."""
    _check_layout(group, b, own)
    padded = _body(state.agent, b)
    leaves, treedef = jax.tree_util.tree_flatten(padded)
    real = [_is_float(x) for x in leaves]

    def sliced(floats: list) -> list:
        it = iter(floats)
        full = treedef.unflatten([next(it) if r else x for x, r in zip(leaves, real, strict=True)])
        return [x for x in jax.tree_util.tree_leaves(_unpadded(group, b, full)) if _is_float(x)]

    floats = [x for x, r in zip(leaves, real, strict=True) if r]
    own_leaves = jax.tree_util.tree_leaves(own)
    own_floats = [x for x in own_leaves if _is_float(x)]
    current, transpose = jax.vjp(sliced, floats)
    (placed,) = transpose([jnp.asarray(x, y.dtype) for x, y in zip(own_floats, current, strict=True)])
    (kept,) = transpose([jnp.ones_like(x) for x in current])
    placed_it = iter(jnp.where(k > 0, v, x) for v, k, x in zip(placed, kept, floats, strict=True))
    own_ints = iter(x for x in own_leaves if not _is_float(x))
    new = treedef.unflatten([next(placed_it) if r else jnp.asarray(next(own_ints), x.dtype) for x, r in zip(leaves, real, strict=True)])
    agent = jax.tree_util.tree_map(lambda full, x: full.at[b].set(x), state.agent, new)
    return state._replace(agent=agent)
