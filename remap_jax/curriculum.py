"""The low-level curriculum as pure functions of the epoch (paper section `lowlevelpretrain`,
eqs. `curriculum_magnitude_scaling`, `curriculum_switch_interval`, `curriculum_horizon`,
`curriculum_reset`).  Every function takes a (possibly traced) integer epoch, so the schedule is
evaluated inside the jitted rollout and no stage change recompiles.

An epoch is ``rollouts_per_epoch`` finished episodes (the authors': 20 rollouts), counted over
all vmapped envs, so a body that falls early spends fewer env steps per epoch, as there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from remap_jax.config import CurriculumConfig


def _stage(boundaries: tuple[int, ...], epoch: jax.Array) -> jax.Array:
    """Index k with ``boundaries[k-1] <= epoch < boundaries[k]`` (0 before the first boundary)."""
    if not boundaries:
        return jnp.zeros_like(jnp.asarray(epoch, jnp.int32))
    return jnp.searchsorted(jnp.asarray(boundaries, jnp.int32), jnp.asarray(epoch, jnp.int32), side="right").astype(jnp.int32)


def horizon(cfg: CurriculumConfig, epoch: jax.Array) -> jax.Array:
    """``H(e) = H_k`` for ``E_{k-1} <= e < E_k`` (eq. `curriculum_horizon`)."""
    return jnp.asarray(cfg.horizons, jnp.int32)[_stage(cfg.horizon_epochs, epoch)]


def switches(cfg: CurriculumConfig, epoch: jax.Array) -> jax.Array:
    """``C(e)``: command updates per rollout."""
    return jnp.asarray(cfg.switches, jnp.int32)[_stage(cfg.switch_epochs, epoch)]


def switch_interval(cfg: CurriculumConfig, epoch: jax.Array) -> jax.Array:
    """``Delta(e) = floor(H(e) / C(e))`` (eq. `curriculum_switch_interval`); ``C(e) = 0`` gives
    ``H(e)``: the command is drawn at the episode start only."""
    c = switches(cfg, epoch)
    h = horizon(cfg, epoch)
    return jnp.where(c > 0, h // jnp.maximum(c, 1), h)


def velocity_scale(cfg: CurriculumConfig, epoch: jax.Array) -> jax.Array:
    """``alpha_e``: 1/2 before ``E_vel``, then 1 (eq. `curriculum_magnitude_scaling`)."""
    return jnp.where(jnp.asarray(epoch) < cfg.vel_half_until, 0.5, 1.0).astype(jnp.float32)


def wide_reset(cfg: CurriculumConfig, epoch: jax.Array) -> jax.Array:
    """Whether episodes start from ``p_rand`` (``e >= E_rand``; never when ``E_rand < 0``)."""
    if cfg.wide_reset_from < 0:
        return jnp.zeros_like(jnp.asarray(epoch), bool)
    return jnp.asarray(epoch) >= cfg.wide_reset_from


def is_switch_step(cfg: CurriculumConfig, epoch: jax.Array, tau: jax.Array) -> jax.Array:
    """Whether the command is resampled before in-episode step ``tau`` (``tau mod Delta(e) = 0``,
    eq. `curriculum_task_switch`; ``tau = 0`` is the episode start)."""
    return jnp.asarray(tau) % switch_interval(cfg, epoch) == 0
