"""Meta-knowledge acquisition on the simplified agent (paper section `meta_knowledge_acquisition`,
SPEC sections 4 and 7): ``make_meta(cfg) -> MetaProgram(init, run_epochs, evaluate)``.

One epoch, all inside one jit:

1. **collect + high-level SAC**: ``trajectories_per_epoch`` episodes on sampled tasks (one task
   per episode), ``sac.num_envs`` at a time.  At every step the policy sees
   ``(s, stop_gradient(z))`` with ``z`` the encoder mean of the last ``context_len``
   transitions, never the task; each step is followed by ``grad_updates_per_step`` SAC updates.
   Replay rows keep the context, so the latent of every sampled row (and of its next state)
   is recomputed with the *current* encoder: SAC never learns from stale latents.
2. **task inference**: ``rec_steps_per_epoch`` Adam steps on ``L_I = L_rec + beta_KL KL`` with
   the DPMM frozen (:func:`remap_jax.vae.inference_loss`).
3. **DPMM**: one :func:`remap_jax.dpmm.update` (MemoVB passes, birth, merge) on a buffer of
   ``latent_buffer_size`` fresh posterior samples (:func:`remap_jax.vae.latent_samples`) with
   the encoder frozen; the first epoch initialises the mixture from that buffer, until then
   the KL is to ``N(0, I)``.

``run_epochs(state, hp, n)`` runs ``n`` epochs as a ``lax.scan``; ``hp = MetaStageHParams(meta, sac)``
is a pytree, so seeds and sweeps are ``jax.vmap``.  The reward is the task reward
``-|target - Phi_u(s)|`` per step; ``episode_return`` sums it over the ``env.horizon`` steps.

``target_head`` (an extension) adds the decoder's target regression to ``L_rec``; the replay
rows then keep each episode's target, which the head is fitted to in units of
:func:`target_unit`; ``policy_input = "latent_head"`` gives the policy that read-out beside ``z``
(:func:`policy_latent`, in deployment too).

``policy_input = "oracle"`` (a diagnostic, not the method) gives the policy the true task and
target (:func:`oracle_input`) in place of ``z``; the encoder, decoder and DPMM train as usual on
the trajectories that policy collects, so such a run shows what the high-level policy can track
with a perfect latent.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

import envs
from remap_jax import dpmm, parallel, replay
from remap_jax import vae as V
from remap_jax.checkpoint import FrozenSpec, find_record, restore_frozen, save_frozen
from remap_jax.config import ConfigError, MetaConfig, validate
from remap_jax.hparams import MetaHParams, MetaStageHParams, SACHParams
from remap_jax.sac import losses as L
from remap_jax.sac.agent import Agent, AgentState, make_agent
from remap_jax.sac.train import update_scan


class MetaState(NamedTuple):
    vae_params: dict
    vae_opt: optax.OptState
    agent: AgentState
    prior: dpmm.DPMMState
    fitted: jax.Array  # bool: the DPMM has been fitted at least once
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array  # int32
    epoch: jax.Array  # int32


class MetaProgram(NamedTuple):
    init: Callable[[jax.Array, MetaStageHParams], MetaState]
    run_epochs: Callable[[MetaState, MetaStageHParams, int], tuple[MetaState, dict]]
    rollout: Callable[..., Any]  # rollout(vae_params, agent_state, key, deterministic, task=None, ...) -> (records, ...)
    vae: V.VAE
    agent: Agent


@functools.lru_cache(maxsize=16)
def make_meta(cfg: MetaConfig) -> MetaProgram:
    """The acquisition program for ``cfg``; one per config in a process, as for
    :func:`remap_jax.low_level.make_low_level`."""
    validate(cfg)
    env = envs.make_from_config(cfg.env)
    n_env, horizon, H = cfg.sac.num_envs, cfg.env.horizon, cfg.context_len
    if cfg.trajectories_per_epoch % n_env:
        raise ConfigError("meta.trajectories_per_epoch", cfg.trajectories_per_epoch, f"a multiple of meta.sac.num_envs={n_env}")
    rounds = cfg.trajectories_per_epoch // n_env
    # data shards (remap_jax.parallel, MetaConfig.parallel: what each shard runs, what is averaged
    # and gathered; validate_meta checks that the sizes split evenly)
    shards = parallel.sharded(cfg.parallel)
    d = cfg.parallel.data_shards
    local = parallel.per_shard(cfg.sac, cfg.parallel) if shards else cfg.sac
    stack = envs.wrap(env, n_env, auto_reset=False)
    shard_stack = envs.wrap(env, local.num_envs, auto_reset=False) if shards else stack
    obs_dim, act_dim = env.observation_size, env.action_size
    vae = V.make_vae(cfg)
    oracle = cfg.policy_input == "oracle"
    keep_target = oracle or cfg.target_head  # replay rows carry the episode's target
    keep_step = cfg.reconstruction == "episode"  # replay rows carry their step in the episode (episode_rows)
    ranges = cfg.env.tasks.ranges()
    agent = make_agent(obs_dim + policy_latent_size(cfg), act_dim, cfg.sac, parallel=cfg.parallel)

    def vae_opt(hp: MetaHParams):
        return optax.adam(hp.lr_vae)

    def latent(params, ctx, mask, key):
        """``(mean, z)`` of the posterior, with no gradient to the encoder (:func:`posterior_z`;
        the policy reads :func:`policy_latent` of ``z``)."""
        return posterior_z(vae, params, ctx, mask, cfg, key)

    def policy_obs(params, obs, z, task_id, target):
        """``(s, policy_latent)``, or ``(s, oracle_input)`` under ``policy_input = "oracle"`` (where
        jit drops the unused ``z``); ``s`` as :func:`policy_state` gives it."""
        rest = oracle_input(task_id, target, ranges) if oracle else jax.lax.stop_gradient(policy_latent(vae, params, z, cfg))
        return jnp.concatenate([policy_state(obs, cfg), rest], -1)

    def example_row():
        z = jnp.zeros
        return {"ctx": z((H, V.CONTEXT_WIDTH)), "mask": z((H,)), "obs": z((obs_dim,)), "action": z((act_dim,)), "reward": z(()),
                "next_obs": z((obs_dim,)), "done": z(()), "truncation": z(()), "task_id": jnp.zeros((), jnp.int32),
                **({"target": z(())} if keep_target else {}), **({"t": jnp.zeros((), jnp.int32)} if keep_step else {})}  # fmt: skip

    def sac_batch(params, rows, key) -> L.Transition:
        """Replay rows -> SAC transitions with latents from the current encoder (``key``: their
        samples under ``policy_z = "sample"``)."""
        nctx, nmask = V.push(rows["ctx"], rows["mask"], V.context_row(rows["obs"], rows["reward"], rows["next_obs"]))
        task = rows["task_id"], rows.get("target")  # one task per episode: the next step's too
        k_obs, k_next = jax.random.split(key)
        obs = policy_obs(params, rows["obs"], latent(params, rows["ctx"], rows["mask"], k_obs)[1], *task)
        nobs = policy_obs(params, rows["next_obs"], latent(params, nctx, nmask, k_next)[1], *task)
        return L.Transition(obs, rows["action"], rows["reward"], nobs, rows["done"], rows["truncation"])

    def rollout(params, agent_state, key, deterministic: bool, task=None, on_step=None, extra=None, stack=stack, prefill=False):
        """One episode of ``n_env`` envs (of ``stack``'s), with the prefill's actions if
        ``prefill``.  ``on_step(agent_state, extra, row, key) -> (agent_state, extra, metrics)``
        runs after every env step (the replay write and the SAC updates of collection); the next
        step acts with the agent it returns.  Returns ``((agent_state, extra), (row, z, info,
        metrics))`` with per-step leaves."""
        k_reset, k_scan = jax.random.split(key)
        s0 = stack.reset(k_reset) if task is None else stack.reset_with_task(k_reset, task)
        ctx0, mask0 = jnp.zeros((stack.num_envs, H, V.CONTEXT_WIDTH)), jnp.zeros((stack.num_envs, H))

        def body(carry, xs):
            k, t = xs
            s, ctx, mask, ag, extra = carry
            k_act, k_upd = jax.random.split(k)
            z, z_policy = latent(params, ctx, mask, jax.random.fold_in(k, 1))  # records keep the mean
            o = policy_obs(params, s.obs, z_policy, s.info["task_id"], s.info["target"])
            a = agent.act_deterministic(ag, o) if deterministic else (agent.act_prefill if prefill else agent.act)(ag, o, k_act)
            if not deterministic:  # the running statistics of (s, z), as sac.train keeps them (no-op unless normalised)
                ag = agent.observe(ag, o)
            ns = stack.step(s, a)
            row = {"ctx": ctx, "mask": mask, "obs": s.obs, "action": a, "reward": ns.reward, "next_obs": ns.obs, "done": ns.done,
                   "truncation": ns.info["truncation"], "task_id": s.info["task_id"],
                   **({"target": s.info["target"]} if keep_target else {}),
                   **({"t": jnp.full((stack.num_envs,), t, jnp.int32)} if keep_step else {})}  # fmt: skip
            ctx2, mask2 = V.push(ctx, mask, V.context_row(s.obs, ns.reward, ns.obs))
            metrics = {}
            if on_step is not None:
                ag, extra, metrics = on_step(ag, extra, row, k_upd)
            out = (row, z, {"target": s.info["target"], "x": ns.obs[:, 0], "v": ns.obs[:, 1]}, metrics)
            return (ns, ctx2, mask2, ag, extra), out

        xs = (jax.random.split(k_scan, horizon), jnp.arange(horizon, dtype=jnp.int32))
        (_, _, _, ag, extra), out = jax.lax.scan(body, (s0, ctx0, mask0, agent_state, extra), xs)
        return (ag, extra), out

    def init_shard(key: jax.Array, hp: MetaStageHParams) -> MetaState:
        k_vae, k_agent, k_prior, k_pre, key = jax.random.split(key, 5)
        k_pre = parallel.shard_key(k_pre, cfg.parallel)
        ex = example_row()
        params = vae.init(k_vae, ex["ctx"][None], ex["mask"][None], ex["action"][None], ex["obs"][None], k_vae)
        template = jax.random.normal(k_prior, (cfg.latent_buffer_size, cfg.latent_dim))
        prior = dpmm.init(k_prior, cfg.dpmm, template, hp.dpmm)
        ag = agent.init(k_agent, hp.sac)
        buf = replay.init(ex, local.replay_size)

        n_pre = max(1, -(-cfg.sac.prefill_steps // horizon))  # whole episodes
        ag, buf = _prefill(params, ag, buf, k_pre, n_pre)
        return MetaState(params, vae_opt(hp.meta).init(params), ag, prior, jnp.array(False), buf, key,
                         jnp.int32(n_pre * horizon * n_env), jnp.int32(0))  # fmt: skip

    def _prefill(params, ag, buf, key, n_rounds):
        """Whole episodes with the initial policy into the replay; the agent comes back with the
        running statistics of what it saw (unchanged unless observations are normalised)."""

        def one(carry, k):
            (ag, buf), _ = rollout(
                params,
                carry[0],
                k,
                False,
                on_step=lambda ag, buf, row, _k: (ag, replay.add(buf, row), {}),
                extra=carry[1],
                stack=shard_stack,
                prefill=True,
            )
            return (ag, buf), None

        return jax.lax.scan(one, (ag, buf), jax.random.split(key, n_rounds))[0]

    def epoch(state: MetaState, hp: MetaStageHParams) -> tuple[MetaState, dict]:
        key, k_col, k_rec, k_lat, k_prior = jax.random.split(state.key, 5)
        k_col, k_rec, k_lat = (parallel.shard_key(k, cfg.parallel) for k in (k_col, k_rec, k_lat))

        # 1. collect with SAC updates after every env step
        def on_step(ag, buf, row, k):
            buf = replay.add(buf, row)
            # the encoder is frozen during collection: one pass gives every batch its latents
            k_z = jax.random.fold_in(k, 1)  # the rows' latent samples (policy_z = "sample")
            ag, info = update_scan(agent, local, ag, buf, hp.sac, k, prepare=lambda rows: sac_batch(state.vae_params, rows, k_z))
            return ag, buf, info

        def collect(carry, k):
            ag, buf = carry
            (ag, buf), (row, _, _, m) = rollout(state.vae_params, ag, k, False, on_step=on_step, extra=buf, stack=shard_stack)
            ret = jnp.mean(jnp.sum(row["reward"], axis=0))
            return (ag, buf), {**jax.tree_util.tree_map(jnp.mean, m), "episode_return": ret, "reward": jnp.mean(row["reward"])}

        (ag, buf), col = jax.lax.scan(collect, (state.agent, state.buffer), jax.random.split(k_col, rounds))
        col = jax.tree_util.tree_map(jnp.mean, col)

        # 2. task inference with the DPMM frozen
        opt = vae_opt(hp.meta)

        def rec_step(carry, k):
            params, opt_state = carry
            k_s, k_z = jax.random.split(k)
            k_ep = jax.random.fold_in(k, 2)  # (a key of its own: "next" keeps the draws it had)
            idx = replay.sample_index(buf, k_s, cfg.rec_batch_size // d)
            rows = replay.gather(buf, idx)
            if keep_step:  # each window's z decodes transitions of its whole episode
                rows = {**rows, "episode": episode_rows(buf, idx, rows["t"], k_ep, local.num_envs, horizon, cfg.reconstruction_steps)}
            if cfg.target_head:
                rows = {**rows, "target_unit": target_unit(rows["task_id"], rows["target"], ranges)}
            (_, info), g = jax.value_and_grad(V.inference_loss, has_aux=True)(params, vae, rows, state.prior, state.fitted, hp.meta, k_z)
            upd, opt_state = opt.update(parallel.mean(g, cfg.parallel), opt_state)
            return (optax.apply_updates(params, upd), opt_state), info

        (params, vae_opt_state), rec = jax.lax.scan(
            rec_step, (state.vae_params, state.vae_opt), jax.random.split(k_rec, cfg.rec_steps_per_epoch)
        )
        rec = jax.tree_util.tree_map(jnp.mean, rec)

        # 3. the DPMM on fresh latent samples with the encoder frozen
        k_lat, k_eps = jax.random.split(k_lat)
        rows = replay.sample(buf, k_lat, cfg.latent_buffer_size // d)
        z, task_id = V.latent_samples(vae, params, rows["ctx"], rows["mask"], k_eps), rows["task_id"]
        if shards:  # every shard fits the DPMM on the whole latent buffer
            z, task_id = jax.lax.all_gather((z, task_id), parallel.AXIS, tiled=True)
        # the first epoch initialises the mixture from these latents; later ones warm-start it
        start = jax.lax.cond(state.fitted, lambda: state.prior, lambda: dpmm.init(k_prior, cfg.dpmm, z, hp.dpmm))
        prior, p_info = dpmm.update(start, z)
        labels = dpmm.predict(prior, z)
        acc_prior = label_purity(labels, task_id, cfg.dpmm.k_max)
        steps = rounds * horizon * n_env
        state = MetaState(params, vae_opt_state, ag, prior, jnp.array(True), buf, key, state.env_steps + steps, state.epoch + 1)
        col, rec = parallel.mean((col, rec), cfg.parallel)
        metrics = {**col, **rec, "components": p_info["n_effective"], "elbo": p_info["elbo"], "births": p_info["births_accepted"],
                   "merges": p_info["merges_accepted"], "prior_purity": acc_prior, "env_steps": state.env_steps, "epoch": state.epoch}  # fmt: skip
        return state, metrics

    layout = MetaState(vae_params=False, vae_opt=False, agent=False, prior=False, fitted=False,
                       buffer=replay.ReplayState(True, False, False), key=False, env_steps=False, epoch=False)  # fmt: skip
    init = parallel.map_shards(init_shard, cfg.parallel, (False, False), layout)

    def run_epochs(state: MetaState, hp: MetaStageHParams, n: int) -> tuple[MetaState, dict]:
        def run(state, hp):
            state, m = jax.lax.scan(lambda s, _: epoch(s, hp), state, None, length=n)
            return state, jax.tree_util.tree_map(lambda v: v[-1], m)

        return parallel.map_shards(run, cfg.parallel, (layout, False), (layout, False))(state, hp)

    return MetaProgram(init, run_epochs, rollout, vae, agent)


def episode_rows(
    buf: replay.ReplayState, idx: jax.Array, t: jax.Array, key: jax.Array, num_envs: int, horizon: int, k: int
) -> dict[str, jax.Array]:
    """``k`` transitions of the episode that each sampled row ``idx`` (at step ``t`` of it) belongs
    to, their steps drawn uniformly from ``0 .. horizon - 1`` (``MetaConfig.reconstruction =
    "episode"``): ``obs, action, reward, next_obs`` of shape ``(B, k, ...)`` and ``weight``.
    Collection writes an episode's ``num_envs`` envs step after step, so step ``t'`` of a row's
    episode is ``(t' - t) num_envs`` rows away (around the ring).  A row of it that has since
    been overwritten (or not written yet) gets weight 0: its age (:func:`remap_jax.replay.age`)
    must lie in ``[0, size)``."""
    steps = jax.random.randint(key, (idx.shape[0], k), 0, horizon)
    shift = (steps - t[:, None]) * num_envs
    rows = replay.gather(buf, (idx[:, None] + shift) % replay.capacity(buf))
    age = replay.age(buf, idx)[:, None] - shift
    weight = ((age >= 0) & (age < buf.size)).astype(jnp.float32)
    return {"obs": rows["obs"], "action": rows["action"], "reward": rows["reward"], "next_obs": rows["next_obs"], "weight": weight}


def policy_state(s: jax.Array, cfg: MetaConfig) -> jax.Array:
    """The simplified agent's state ``(x, v)`` as the high-level policy sees it: x clipped to
    ``+-cfg.policy_x_clip`` when that is set (the same in training and deployment)."""
    if cfg.policy_x_clip <= 0:
        return s
    return s.at[..., 0].set(jnp.clip(s[..., 0], -cfg.policy_x_clip, cfg.policy_x_clip))


def target_scale(task_id: jax.Array, ranges: tuple[tuple[float, float], ...]) -> jax.Array:
    """The largest magnitude of each task's target range (10 for goals in [-10, 0))."""
    return jnp.max(jnp.abs(jnp.asarray(ranges, jnp.float32)), axis=1)[task_id]


def target_unit(task_id: jax.Array, target: jax.Array, ranges: tuple[tuple[float, float], ...]) -> jax.Array:
    """A target over :func:`target_scale` (a goal of -5 in [-10, 0) gives -0.5): the units of the
    oracle's input and of the decoder's target head."""
    return target / target_scale(task_id, ranges)


def policy_latent_size(cfg: MetaConfig) -> int:
    """How many inputs the high-level policy has beside ``s`` (``cfg.policy_input``)."""
    return {"latent": cfg.latent_dim, "latent_head": cfg.latent_dim + 1, "oracle": V.NUM_TASKS + 1}[cfg.policy_input]


def posterior_z(vae: V.VAE, params: dict, ctx: jax.Array, mask: jax.Array, cfg: MetaConfig, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean, z)`` of each context's posterior ``N(mean, exp(logvar))``, without gradient:
    ``z`` is what the high-level policy reads, the mean under ``policy_z = "mean"`` or the
    sample ``mean + exp(logvar / 2) * eps`` under ``"sample"`` (paper eq. `high_level_policy`;
    ``key`` is used only then), in training and deployment alike."""
    mean, logvar = vae.apply(params, ctx, mask, method=V.VAE.encode)
    z = V.sample_latent(mean, logvar, key) if cfg.policy_z == "sample" else mean
    return jax.lax.stop_gradient(mean), jax.lax.stop_gradient(z)


def policy_latent(vae: V.VAE, params: dict, z: jax.Array, cfg: MetaConfig) -> jax.Array:
    """What the high-level policy reads of the latent ``z`` (the encoder mean): ``z`` itself, or
    under ``policy_input = "latent_head"`` ``(z, m_hat)``, the target head's read-out of ``z`` in
    :func:`target_unit` (the same in training and deployment)."""
    if cfg.policy_input != "latent_head":
        return z
    zeros = jnp.zeros((*z.shape[:-1], 1))  # the head reads z alone; a and s only feed the other heads
    m_hat = vae.apply(params, z, zeros, jnp.concatenate([zeros, zeros], -1), method=V.VAE.decode)[3]
    return jnp.concatenate([z, m_hat[..., None]], -1)


def oracle_input(task_id: jax.Array, target: jax.Array, ranges: tuple[tuple[float, float], ...]) -> jax.Array:
    """The ``policy_input = "oracle"`` diagnostic's stand-in for ``z``: the task one-hot and
    :func:`target_unit`."""
    return jnp.concatenate([jax.nn.one_hot(task_id, V.NUM_TASKS), target_unit(task_id, target, ranges)[..., None]], -1)


def component_task_counts(labels: jax.Array, truth: jax.Array, k_max: int) -> jax.Array:
    """``(k_max, NUM_TASKS)`` contingency table: points of each task in each mixture component."""
    return jnp.zeros((k_max, V.NUM_TASKS)).at[labels, truth].add(1.0)


def label_purity(labels: jax.Array, truth: jax.Array, k_max: int) -> jax.Array:
    """Purity of a clustering against the task labels: the fraction of points whose cluster's
    majority task is their own (1 when every cluster holds one task)."""
    counts = component_task_counts(labels, truth, k_max)
    return jnp.sum(jnp.max(counts, axis=1)) / jnp.maximum(jnp.sum(counts), 1.0)


def target_r2(z: jax.Array, target: jax.Array) -> jax.Array:
    """How much of the target's variance a linear read-out of the latent explains: ``R^2`` of the
    least-squares fit ``target ~ z w + b`` (1: the magnitude is in ``z``, 0: only the task is).
    Within one task the policy has to read its target from ``z``; a latent whose mean moves by
    far less than its posterior spread over a task's target range carries the task alone."""
    zc, tc = z - jnp.mean(z, axis=0), target - jnp.mean(target)  # centred: the intercept is the means
    w = jnp.linalg.lstsq(zc, tc)[0]  # a projection of tc, so the residual is at most its sum of squares
    resid = jnp.sum(jnp.square(tc - zc @ w))
    return 1.0 - resid / jnp.maximum(jnp.sum(jnp.square(tc)), 1e-12)


# --------------------------------------------------------------------------- the frozen module


class MetaModule(NamedTuple):
    """What deployment reuses, frozen: encoder + decoder parameters, the DPMM prior and the
    high-level policy."""

    vae_params: dict
    prior: dpmm.DPMMState
    policy: AgentState


# a run dir saves its module in meta_module/, as params/ + meta_module.json
MODULE = FrozenSpec("meta_module", "meta_module.json", "meta-knowledge module")


def module_of(state: MetaState) -> MetaModule:
    """The frozen module's parts of a training state."""
    return MetaModule(state.vae_params, state.prior, state.agent)


def save_module(directory, cfg: MetaConfig, state: MetaState, **meta) -> None:
    """``directory/params`` (orbax) + ``directory/meta_module.json`` (config and ``meta``)."""
    save_frozen(directory, MODULE, module_of(state), cfg, **meta)


def module_record(directory: str | Path) -> tuple[Path, dict]:
    """The module folder in ``directory`` (the folder itself or a run dir's ``meta_module/``)
    and its ``meta_module.json`` (config, epochs, env steps, hparams, evaluation)."""
    return find_record(directory, MODULE)


def load_module(directory, cfg: MetaConfig, may_differ: tuple[str, ...] = ()) -> MetaModule:
    """The module saved by :func:`save_module` for ``cfg`` (clear errors when it is missing, made
    with another config but for the fields in ``may_differ``, or unreadable)."""

    def template() -> MetaModule:
        prog = make_meta(cfg)
        ex = {
            "ctx": jnp.zeros((1, cfg.context_len, V.CONTEXT_WIDTH)),
            "mask": jnp.zeros((1, cfg.context_len)),
            "a": jnp.zeros((1, 1)),
            "s": jnp.zeros((1, 2)),
        }
        key = jax.random.PRNGKey(0)
        params = prog.vae.init(key, ex["ctx"], ex["mask"], ex["a"], ex["s"], key)
        prior = dpmm.init(key, cfg.dpmm, jax.random.normal(key, (cfg.latent_buffer_size, cfg.latent_dim)))
        return MetaModule(params, prior, prog.agent.init(key, SACHParams.default()))

    return restore_frozen(directory, MODULE, template, cfg, may_differ)
