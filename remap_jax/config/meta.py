"""The meta stage's configs (task inference, the DPMM prior, the high-level policy) and their
validators (paper section `metaacquisition`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from envs.config import ConfigError, EnvConfig, _nonneg, _one_of, _positive, _positive_ints, env_config, validate_env
from remap_jax.config.parallel import ParallelConfig, validate_parallel, validate_sac_split, validate_split
from remap_jax.config.sac import SACConfig, validate_sac

PRIORS: tuple[str, ...] = ("dpmm", "stick_breaking", "gmm", "gaussian")
PolicyInput = Literal["latent", "latent_head", "oracle"]  # MetaConfig.policy_input
POLICY_INPUTS: tuple[str, ...] = get_args(PolicyInput)
PolicyZ = Literal["mean", "sample"]  # MetaConfig.policy_z
POLICY_ZS: tuple[str, ...] = get_args(PolicyZ)
Reconstruction = Literal["next", "episode"]  # MetaConfig.reconstruction
RECONSTRUCTIONS: tuple[str, ...] = get_args(Reconstruction)


@dataclass(frozen=True)
class DPMMConfig:
    """Static part of the DPMM prior (stick-breaking VI, Hughes & Sudderth 2013; paper section `vi_dpmm`).

    Components are diagonal Gaussians with a Normal-Gamma prior per dimension,
    ``mu | tau ~ N(0, 1 / (kappa0 tau))``, ``tau ~ Gamma(a0, rate=a0 * sF)``, so the prior mean
    of ``1 / tau`` is about ``sF``.  With ``standardize`` the data are shifted and scaled per
    dimension to zero mean and unit variance first (the prior is then relative to the data's
    own scale, as scikit-learn's data-dependent priors are).
    """

    prior: str = "dpmm"  # one of PRIORS: dpmm | stick_breaking | gmm | gaussian
    k_max: int = 16  # truncation
    num_batches: int = 4  # MemoVB batches the data are cut into
    passes: int = 2  # MemoVB passes per `update` call of the meta loop
    birth_components: int = 4  # fresh components a birth proposes
    birth_iters: int = 10  # restricted VI iterations that shape a birth proposal
    merge_candidates: int = 8  # closest pairs tried per merge move
    merge_from_pass: int = 1  # merges start at this pass (0-based; the authors: from the second)
    gmm_k: int = 2
    kappa0: float = 1e-2
    a0: float = 1.0
    sF: float = 1.0
    standardize: bool = True
    max_iters: int = 100  # passes of `fit`
    tol: float = 1e-6  # `fit` stops when the relative ELBO gain of a pass is below this


@dataclass(frozen=True)
class MetaConfig:
    """Meta-knowledge acquisition on the simplified agent (paper section `meta_knowledge_acquisition`)."""

    env: EnvConfig = field(default_factory=lambda: env_config("simplified"))
    context_len: int = 48
    latent_dim: int = 4
    gru_hidden: int = 25
    decoder_hidden: int = 35
    epochs: int = 1000
    trajectories_per_epoch: int = 80
    rec_steps_per_epoch: int = 128
    rec_batch_size: int = 4096
    latent_buffer_size: int = 4096
    epochs_per_chunk: int = 10  # epochs per jitted chunk (one log line; the checkpoint unit)
    eval_rounds: int = 4  # deterministic evaluation episodes per env on held-out task instances
    # what the high-level policy sees beside s: "latent" (the method: the encoder mean z),
    # "latent_head" (z and the target head's m_hat of it, an extension that needs target_head) or
    # "oracle" (the true task one-hot and its target over the range's largest magnitude, a
    # diagnostic of what the policy can do with a perfect latent; such a module is not deployed)
    policy_input: PolicyInput = "latent"
    # which z of the posterior the policy reads (in training and deployment): "mean" (the
    # encoder mean) or "sample" (a sample of N(mean, exp(logvar)) at every step, the authors'
    # sac_context_type "sample", paper eq. `high_level_policy`); the decoder's task reading in
    # deployment stays the mean's
    policy_z: PolicyZ = "mean"
    # > 0: the high-level policy sees x clipped to +-policy_x_clip (in training and deployment;
    # velocity episodes run far past the goal ranges:
    # docs/results/what-the-high-level-policy-can-do-with-a-perfect-latent-an.md); 0: x as it is
    policy_x_clip: float = 0.0
    # an extension (not the paper's): the decoder also regresses the task's target, over its
    # range's largest magnitude, from z alone (weight MetaHParams.lambda_m), as it classifies the
    # task, so that the latent has to carry the magnitude (docs/results/a-target-head-the-latent-carries-the-magnitude-and-the.md)
    target_head: bool = False
    # what a window's latent reconstructs in L_rec (eq. `rec_loss`): "next", the transition right
    # after the window; or "episode", `reconstruction_steps` transitions drawn uniformly from
    # the window's whole episode (one version of the authors' buffer,
    # stacked_replay_buffer.sample_random_few_step_batch with sample_episode, decodes every step
    # of the episode from the window's z), so that z has to explain the task far from the window
    reconstruction: Reconstruction = "next"
    reconstruction_steps: int = 16
    # the prefill acts with the initial policy on (s, z) (meta_preset keeps it so in every preset)
    sac: SACConfig = field(default_factory=lambda: SACConfig(prefill_policy="initial"))
    # data shards (remap_jax.parallel): each runs sac.num_envs / D envs into its own replay
    # block and samples 1/D of every SAC, task-inference and latent batch; the SAC and VAE
    # gradients are averaged, the latent buffer gathered so that every shard fits the same DPMM
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    dpmm: DPMMConfig = field(default_factory=DPMMConfig)


def validate_dpmm(cfg: DPMMConfig, prefix: str = "dpmm") -> None:
    _one_of(f"{prefix}.prior", cfg.prior, PRIORS)
    if not isinstance(cfg.k_max, int) or cfg.k_max < 1:
        raise ConfigError(f"{prefix}.k_max", cfg.k_max, "an integer >= 1")
    for n in ("num_batches", "passes", "birth_iters", "merge_candidates", "max_iters"):
        v = getattr(cfg, n)
        if not isinstance(v, int) or v < 1:
            raise ConfigError(f"{prefix}.{n}", v, "an integer >= 1")
    if not isinstance(cfg.birth_components, int) or cfg.birth_components < 1:
        raise ConfigError(f"{prefix}.birth_components", cfg.birth_components, "an integer >= 1 (a birth uses at most the free slots)")
    if not 1 <= cfg.gmm_k <= cfg.k_max:
        raise ConfigError(f"{prefix}.gmm_k", cfg.gmm_k, f"1..k_max={cfg.k_max}")
    for n in ("kappa0", "a0", "sF"):
        _positive(f"{prefix}.{n}", getattr(cfg, n))
    _nonneg(f"{prefix}.tol", cfg.tol)


def validate_meta(cfg: MetaConfig, prefix: str = "meta") -> None:
    validate_env(cfg.env, f"{prefix}.env")
    if cfg.env.name != "simplified":
        raise ConfigError(f"{prefix}.env.name", cfg.env.name, "'simplified' (meta-knowledge is learned on the simplified agent)")
    _positive_ints(
        prefix,
        cfg,
        (
            "context_len",
            "latent_dim",
            "gru_hidden",
            "decoder_hidden",
            "epochs",
            "trajectories_per_epoch",
            "rec_steps_per_epoch",
            "rec_batch_size",
            "latent_buffer_size",
            "epochs_per_chunk",
            "eval_rounds",
        ),
    )
    if cfg.context_len > cfg.env.horizon:
        raise ConfigError(f"{prefix}.context_len", cfg.context_len, f"<= {prefix}.env.horizon={cfg.env.horizon}")
    _one_of(f"{prefix}.policy_input", cfg.policy_input, POLICY_INPUTS)
    _one_of(f"{prefix}.policy_z", cfg.policy_z, POLICY_ZS)
    _one_of(f"{prefix}.reconstruction", cfg.reconstruction, RECONSTRUCTIONS)
    _positive_ints(prefix, cfg, ("reconstruction_steps",))
    if cfg.policy_input == "latent_head" and not cfg.target_head:
        raise ConfigError(
            f"{prefix}.policy_input", cfg.policy_input, f"'latent' or 'oracle' without {prefix}.target_head (the head it reads)"
        )
    _nonneg(f"{prefix}.policy_x_clip", cfg.policy_x_clip)
    validate_sac(cfg.sac, f"{prefix}.sac")
    validate_parallel(cfg.parallel, f"{prefix}.parallel")
    validate_sac_split(cfg.sac, cfg.parallel, prefix)
    validate_split(cfg.parallel, {"rec_batch_size": cfg.rec_batch_size, "latent_buffer_size": cfg.latent_buffer_size}, prefix)
    validate_dpmm(cfg.dpmm, f"{prefix}.dpmm")
    if cfg.latent_buffer_size % cfg.dpmm.num_batches:
        raise ConfigError(
            f"{prefix}.latent_buffer_size", cfg.latent_buffer_size, f"a multiple of {prefix}.dpmm.num_batches={cfg.dpmm.num_batches}"
        )
