"""SAC networks: a tanh-squashed diagonal Gaussian actor (distrax) and twin Q critics (flax).

The critics may be LayerNorm MLPs, wider than the actor, and distributional (C51: a categorical
distribution over a fixed support of returns, Bellemare et al. 2017), as the recipes built for
massively parallel simulators use (FastTD3 / FastSAC, Seo et al. 2025); the matmuls may run in
bfloat16 with float32 parameters (``SACConfig.compute_dtype``)."""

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
    """``Dense -> [LayerNorm] -> ReLU`` per hidden width, then a linear output layer.

    ``layer_norm`` normalises each hidden layer's pre-activations (with a learned scale and
    offset); ``dtype`` is the matmuls' dtype (parameters stay float32, the output is float32).
    Parameter names (``Dense_i``, ``LayerNorm_i``) do not depend on either option's other
    setting, so a plain MLP's parameters load unchanged."""

    hidden: Sequence[int]
    out: int
    layer_norm: bool = False
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.dtype)
        for h in self.hidden:
            x = nn.Dense(h, dtype=dtype)(x)
            if self.layer_norm:
                x = nn.LayerNorm(dtype=jnp.float32)(x)
            x = nn.relu(x)
        return nn.Dense(self.out, dtype=jnp.float32)(x)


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
    dtype: str = "float32"  # the matmuls' (SACConfig.compute_dtype)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.std_head not in STD_HEADS:
            raise ValueError(f"unknown std_head {self.std_head!r}; one of {STD_HEADS}")
        out = MLP(self.hidden, 2 * self.action_size, dtype=self.dtype)(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        if self.std_head == "softplus":
            return mean, jnp.log(jax.nn.softplus(raw) + MIN_STD)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q networks ``(obs, action) -> (..., 2)`` (clipped double-Q).

    With ``num_atoms > 0`` each network is distributional (C51): it outputs ``(..., 2,
    num_atoms)`` logits of a categorical distribution over :func:`support` (``num_atoms``
    returns evenly spaced on ``[v_min, v_max]``), whose mean is the Q value
    (:func:`q_values`).  ``layer_norm`` and ``dtype`` as for :class:`MLP`.

    ``stacked`` (``SACConfig.stacked_critics``) holds the two networks as one ensemble whose
    parameters have a leading axis of 2 (``nn.vmap``), so each layer of both is one batched
    matmul instead of two: the same functions, half the critics' matmuls (speed only; layout
    ``{"qs": leaf[2, ...]}`` instead of ``{"q0": leaf, "q1": leaf}``, see :func:`stack_critics`).
    """

    hidden: Sequence[int]
    stacked: bool = False
    layer_norm: bool = False
    num_atoms: int = 0
    v_min: float = -100.0
    v_max: float = 100.0
    dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        out = max(self.num_atoms, 1)
        kw = {"layer_norm": self.layer_norm, "dtype": self.dtype}
        if self.stacked:
            ensemble = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=-2, axis_size=2)
            y = ensemble(self.hidden, out, name="qs", **kw)(x)  # (..., 2, out)
        else:
            y = jnp.stack([MLP(self.hidden, out, name=f"q{i}", **kw)(x) for i in range(2)], axis=-2)
        return y if self.num_atoms else y[..., 0]


def support(critic: TwinCritic) -> jax.Array:
    """The returns a distributional critic's atoms stand for: ``num_atoms`` points from
    ``v_min`` to ``v_max``."""
    return jnp.linspace(critic.v_min, critic.v_max, critic.num_atoms, dtype=jnp.float32)


def q_values(critic: TwinCritic, out: jax.Array) -> jax.Array:
    """``(..., 2)`` Q values from the critic's output ``out``: the output itself for scalar
    critics, each distribution's mean ``sum_i softmax(logits)_i z_i`` for distributional ones."""
    if not critic.num_atoms:
        return out
    return jnp.sum(jax.nn.softmax(out, axis=-1) * support(critic), axis=-1)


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
    space (:mod:`remap_jax.low_level_group`) is the policy over the unmasked dimensions."""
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
