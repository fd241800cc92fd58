"""SAC networks: a tanh-squashed diagonal Gaussian actor (distrax) and twin Q critics (flax)."""

from __future__ import annotations

from collections.abc import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

from remap_jax.config import STD_HEADS

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
MIN_STD = 1e-3  # the floor of the "softplus" head (brax's NormalTanhDistribution min_std)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """``obs -> (mean, log_std)`` of the pre-tanh Gaussian.

    ``std_head`` (``SACConfig.std_head``) maps the network's raw scale output ``x`` to the
    standard deviation:

    - ``"tanh_log_std"``: ``log_std = LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) (tanh(x) + 1) / 2``,
      a bounded log-std whose gradient never vanishes at a clip; ``x = 0`` gives std
      ``exp(-1.5) = 0.22``.
    - ``"softplus"``: ``std = softplus(x) + MIN_STD`` (brax's SAC); ``x = 0`` gives std 0.69, a
      wider first policy.
    """

    hidden: Sequence[int]
    action_size: int
    std_head: str  # one of STD_HEADS; the default is SACConfig's

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.std_head not in STD_HEADS:
            raise ValueError(f"unknown std_head {self.std_head!r}; one of {STD_HEADS}")
        out = MLP(self.hidden, 2 * self.action_size)(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        if self.std_head == "softplus":
            return mean, jnp.log(jax.nn.softplus(raw) + MIN_STD)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q networks ``(obs, action) -> (..., 2)`` (clipped double-Q).

    ``stacked`` (``SACConfig.stacked_critics``) holds the two networks as one ensemble whose
    parameters have a leading axis of 2 (``nn.vmap``), so each layer of both is one batched
    matmul instead of two: the same functions, half the critics' matmuls (speed only; layout
    ``{"qs": leaf[2, ...]}`` instead of ``{"q0": leaf, "q1": leaf}``, see :func:`stack_critics`).
    """

    hidden: Sequence[int]
    stacked: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        if self.stacked:
            ensemble = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=-1, axis_size=2)
            return ensemble(self.hidden, 1, name="qs")(x)[..., 0, :]
        return jnp.concatenate([MLP(self.hidden, 1, name=f"q{i}")(x) for i in range(2)], axis=-1)


def stack_critics(params: dict) -> dict:
    """Separate-layout :class:`TwinCritic` parameters in the ``stacked`` layout: the same two
    networks, so both layouts can be run from one set of parameters."""
    inner = params["params"]
    return {"params": {"qs": jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), inner["q0"], inner["q1"])}}


def squashed_gaussian(mean: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """``tanh(u)``, ``u ~ N(mean, diag exp(log_std)^2)``; its ``log_prob`` includes the
    change of variables ``- sum log(1 - tanh(u)^2)``."""
    return distrax.Transformed(distrax.MultivariateNormalDiag(mean, jnp.exp(log_std)), distrax.Block(distrax.Tanh(), ndims=1))


def sample_action(
    actor: Actor, params, obs: jax.Array, key: jax.Array, action_mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """A reparameterized action in ``(-1, 1)`` and its log-probability.

    ``action_mask`` (0/1 per action dimension) makes the masked dimensions absent: they are 0
    in the action and left out of the log-probability, so a policy padded to a wider action
    space (:mod:`remap_jax.lowlevel_group`) is the policy over the unmasked dimensions."""
    mean, log_std = actor.apply(params, obs)
    if action_mask is None:
        return squashed_gaussian(mean, log_std).sample_and_log_prob(seed=key)
    per_dim = distrax.Transformed(distrax.Normal(mean, jnp.exp(log_std)), distrax.Tanh())
    a, logp = per_dim.sample_and_log_prob(seed=key)
    return a * action_mask, jnp.sum(logp * action_mask, axis=-1)


def mean_action(actor: Actor, params, obs: jax.Array, action_mask: jax.Array | None = None) -> jax.Array:
    """The deterministic (evaluation) action ``tanh(mean)`` (masked dimensions 0)."""
    a = jnp.tanh(actor.apply(params, obs)[0])
    return a if action_mask is None else a * action_mask
