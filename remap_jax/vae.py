"""Task inference (paper section `meta_knowledge_acquisition`, eqs. `rec_loss` and the KL term):
a GRU encoder over a context window of transitions ``(s, r, s')`` gives ``q(z | c)``, a
diagonal Gaussian; the decoder ``(z, a_high, s) -> (s'_hat, r_hat, task logits)``, and with
``MetaConfig.target_head`` (an extension, not in the paper) a fourth head ``z -> m_hat``, the
task's target over its range's largest magnitude, fitted like the task logits to the label the
simplified agent's training knows.

Contexts are ``(H, 5)`` arrays (``x, v, r, x', v'``, oldest first) with a mask ``(H,)`` that is
0 on padded steps (fewer than ``H`` transitions since the episode began).  Padded steps leave
the GRU state untouched, so they cannot change ``z``.  Inputs are divided by
:data:`CONTEXT_SCALE` (positions and rewards of order 10, velocities of order 3) so the GRU's
gates start in their linear range; the same scaling serves the simplified agent and the
remapped bodies.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs.tasks import NUM_TASKS
from remap_jax import dpmm
from remap_jax.config import MetaConfig
from remap_jax.hparams import MetaHParams

CONTEXT_SCALE = jnp.array([10.0, 3.0, 10.0, 10.0, 3.0], jnp.float32)  # x, v, r, x', v'
CONTEXT_WIDTH = 5  # a context entry's width: x, v, r, x', v'


def context_row(s: jax.Array, r: jax.Array, s_next: jax.Array) -> jax.Array:
    """One context entry ``(s, r, s')`` (..., 5)."""
    return jnp.concatenate([s, jnp.asarray(r)[..., None], s_next], axis=-1).astype(jnp.float32)


def push(ctx: jax.Array, mask: jax.Array, row: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The window after appending ``row`` (drops the oldest entry)."""
    return jnp.concatenate([ctx[..., 1:, :], row[..., None, :]], axis=-2), jnp.concatenate(
        [mask[..., 1:], jnp.ones_like(mask[..., :1])], axis=-1
    )


class Encoder(nn.Module):
    """GRU over the (masked) context -> mean and log-variance of ``q(z | c)``."""

    hidden: int
    latent_dim: int

    @nn.compact
    def __call__(self, ctx: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        cell = nn.GRUCell(self.hidden)
        x = ctx / CONTEXT_SCALE
        h0 = jnp.zeros((*x.shape[:-2], self.hidden), jnp.float32)

        def step(cell, h, inp):
            xt, mt = inp
            h_new, _ = cell(h, xt)
            h = jnp.where(mt[..., None] > 0, h_new, h)
            return h, None

        scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0)
        h, _ = scan(cell, h0, (jnp.moveaxis(x, -2, 0), jnp.moveaxis(mask, -1, 0)))
        out = nn.Dense(2 * self.latent_dim)(h)
        mean, logvar = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(logvar, -10.0, 5.0)


class Decoder(nn.Module):
    """``(z, a_high, s) -> (s'_hat, r_hat, task logits)``: one MLP per head; with
    ``target_head`` a fourth, ``z -> m_hat`` (from the latent alone, so that ``z`` has to carry
    the target rather than the decoder reading it off ``s``)."""

    hidden: int
    obs_dim: int = 2
    target_head: bool = False

    @nn.compact
    def __call__(self, z: jax.Array, a: jax.Array, s: jax.Array) -> tuple[jax.Array, ...]:
        x = jnp.concatenate([z, a, s / CONTEXT_SCALE[:2]], axis=-1)

        def mlp(inp, out, name):
            h = nn.relu(nn.Dense(self.hidden, name=f"{name}_0")(inp))
            h = nn.relu(nn.Dense(self.hidden, name=f"{name}_1")(h))
            return nn.Dense(out, name=f"{name}_out")(h)

        heads = mlp(x, self.obs_dim, "state"), mlp(x, 1, "reward")[..., 0], mlp(x, NUM_TASKS, "task")
        return (*heads, mlp(z, 1, "target")[..., 0]) if self.target_head else heads


class VAE(nn.Module):
    """Encoder + decoder; ``__call__`` encodes, samples ``z`` by reparameterisation, decodes."""

    hidden: int
    latent_dim: int
    decoder_hidden: int
    target_head: bool = False

    def setup(self):
        self.encoder = Encoder(self.hidden, self.latent_dim)
        self.decoder = Decoder(self.decoder_hidden, target_head=self.target_head)

    def encode(self, ctx, mask):
        return self.encoder(ctx, mask)

    def decode(self, z, a, s):
        return self.decoder(z, a, s)

    def __call__(self, ctx, mask, a, s, key):
        mean, logvar = self.encoder(ctx, mask)
        z = sample_latent(mean, logvar, key)
        return (mean, logvar, z), self.decoder(z, a, s)


def make_vae(cfg: MetaConfig) -> VAE:
    """The task-inference model of a meta config (training and deployment build it here)."""
    return VAE(cfg.gru_hidden, cfg.latent_dim, cfg.decoder_hidden, cfg.target_head)


def sample_latent(mean: jax.Array, logvar: jax.Array, key: jax.Array) -> jax.Array:
    """``z = mean + exp(logvar / 2) * eps``, ``eps ~ N(0, I)`` (the reparameterisation trick)."""
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)


def latent_samples(vae: VAE, params, ctx: jax.Array, mask: jax.Array, key: jax.Array) -> jax.Array:
    """Posterior samples of the latent of each context, the observations the DPMM is fitted on
    (paper section `vi_dpmm`: "the latent samples generated from recent context windows").

    Samples, not the encoder means: the prior must model the aggregate posterior. Where the
    means of a latent dimension vary less than its posterior variance (an unused dimension: a
    constant mean), a mixture fitted on the means gets a component variance far below the
    posterior's, and the KL of ``L_I`` from the posteriors to that mixture grows without bound;
    fitted on samples, each component's variance includes the posterior variance."""
    mean, logvar = vae.apply(params, ctx, mask, method=VAE.encode)
    return sample_latent(mean, logvar, key)


def reconstruction_loss(
    pred: tuple, s_next: jax.Array, r: jax.Array, y: jax.Array, hp: MetaHParams, target: jax.Array | None = None,
    weight: jax.Array | None = None,
) -> tuple[jax.Array, dict]:  # fmt: skip
    """``L_rec = l_s MSE(s') + l_r MSE(r) + l_y CE(task)`` (eq. `rec_loss`); states and rewards in
    the context's scaled units, MSE averaged over the batch (and state dimensions).  With a
    target head (``pred`` of four) ``+ l_m MSE(m_hat, target)``, ``target`` in the head's units
    (the task's target over its range's largest magnitude).  ``weight`` (the shape of ``r``):
    the averages over the batch weighted by it (0 leaves an element out)."""

    def avg(x):
        return jnp.mean(x) if weight is None else jnp.sum(weight * x) / jnp.maximum(jnp.sum(weight), 1.0)

    s_hat, r_hat, logits = pred[:3]
    mse_s = avg(jnp.mean(jnp.square((s_hat - s_next) / CONTEXT_SCALE[:2]), axis=-1))
    mse_r = avg(jnp.square((r_hat - r) / CONTEXT_SCALE[2]))
    ce = avg(-jnp.take_along_axis(jax.nn.log_softmax(logits), y[..., None].astype(jnp.int32), axis=-1)[..., 0])
    loss = hp.lambda_s * mse_s + hp.lambda_r * mse_r + hp.lambda_y * ce
    acc = avg(jnp.argmax(logits, -1) == y)
    info = {"mse_state": mse_s, "mse_reward": mse_r, "ce_task": ce, "task_accuracy": acc}
    if len(pred) == 4:
        if target is None:
            raise ValueError("a decoder with a target head needs the batch's targets (its 'target_unit')")
        info["mse_target"] = avg(jnp.square(pred[3] - target))
        loss = loss + hp.lambda_m * info["mse_target"]
    return loss, {"rec_loss": loss, **info}


def kl_standard_normal(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """``KL(N(mean, diag e^logvar) || N(0, I))`` per point (the prior before the first DPMM fit)."""
    return 0.5 * jnp.sum(jnp.exp(logvar) + mean**2 - 1.0 - logvar, axis=-1)


def prior_kl(mean: jax.Array, logvar: jax.Array, state: dpmm.DPMMState, fitted: jax.Array) -> jax.Array:
    """The KL term of ``L_I``: to the DPMM mixture (responsibility-weighted, no gradient into the
    DPMM) once it has been fitted, to ``N(0, I)`` before."""
    return jnp.where(fitted, dpmm.mixture_kl(mean, logvar, state), kl_standard_normal(mean, logvar))


def inference_loss(params, vae: VAE, batch: dict, state: dpmm.DPMMState, fitted: jax.Array, hp: MetaHParams, key: jax.Array):
    """``L_I = L_rec + beta_KL * KL`` on a batch of replay rows (``ctx, mask, action, obs,
    next_obs, reward, task_id``, ``target_unit`` for a target head, and an optional ``weight``
    of each row in ``L_rec``).  With ``batch["episode"]``
    (``MetaConfig.reconstruction = "episode"``: ``obs, action, reward, next_obs`` of shape
    ``(B, k, ...)`` and their ``weight``, from :func:`remap_jax.meta.episode_rows`) each window's
    ``z`` decodes those ``k`` transitions of its episode in place of the row's own."""
    if "episode" not in batch:
        (mean, logvar, _), pred = vae.apply(params, batch["ctx"], batch["mask"], batch["action"], batch["obs"], key)
        rec, info = reconstruction_loss(
            pred, batch["next_obs"], batch["reward"], batch["task_id"], hp, batch.get("target_unit"), batch.get("weight")
        )
    else:
        ep = batch["episode"]
        mean, logvar = vae.apply(params, batch["ctx"], batch["mask"], method=VAE.encode)
        z = sample_latent(mean, logvar, key)
        shape = ep["reward"].shape  # (B, k)
        pred = vae.apply(params, jnp.broadcast_to(z[:, None], (*shape, z.shape[-1])), ep["action"], ep["obs"], method=VAE.decode)
        target = batch.get("target_unit")
        target = None if target is None else jnp.broadcast_to(target[:, None], shape)
        y = jnp.broadcast_to(batch["task_id"][:, None], shape)  # one task per episode
        rec, info = reconstruction_loss(pred, ep["next_obs"], ep["reward"], y, hp, target, ep["weight"])
    kl = jnp.mean(prior_kl(mean, logvar, state, fitted))
    loss = rec + hp.beta_kl * kl
    return loss, {**info, "kl": kl, "inference_loss": loss}
