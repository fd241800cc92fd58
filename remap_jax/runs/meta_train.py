"""The meta stage's run (``experiments/meta_train.py`` parses its command line and calls
:func:`train`; ``meta_sweep.py``, ``dpmm_refit.py`` and the pipeline use the same pieces): the
training run with its checkpoints, resume and ``--continue-from``, the held-out evaluation
(``eval.json``) and the module's outputs and figures.  The program itself is
:func:`remap_jax.meta.make_meta`."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from sklearn.metrics import adjusted_rand_score

from envs.tasks import VELOCITY_IDS
from remap_jax import dpmm, plots
from remap_jax import vae as V
from remap_jax.checkpoint import Checkpointer, ConfigMismatchError
from remap_jax.config import (
    CONTINUE_MAY_DIFFER,
    META_HP_NAMES,
    META_STAGE_HP_NAMES,
    SAC_HP_NAMES,
    TASK_NAMES,
    ConfigError,
    MetaConfig,
    to_dict,
)
from remap_jax.hparams import DPMMHParams, MetaHParams, MetaStageHParams, SACHParams
from remap_jax.meta import (
    MODULE,
    MetaModule,
    MetaProgram,
    MetaState,
    component_task_counts,
    label_purity,
    load_module,
    make_meta,
    module_of,
    module_record,
    save_module,
    target_r2,
    target_scale,
)
from remap_jax.report import write_json
from remap_jax.runs.driver import check_continuation, continuation, record_continuation, resume_state, run_chunks
from remap_jax.runs.runlog import RunDir


def evaluate(prog: MetaProgram, cfg: MetaConfig, module: MetaModule, key: jax.Array) -> dict:
    """Deterministic episodes of the meta-knowledge ``module`` on fresh task instances: per
    step the true task, the decoder's prediction, the latent, and the tracked quantity; summary
    numbers."""

    @jax.jit
    def one(k):
        _, (row, z, info, _) = prog.rollout(module.vae_params, module.policy, k, True)
        pred = prog.vae.apply(module.vae_params, z, row["action"], row["obs"], method=V.VAE.decode)
        info = {**info, "z_sample": V.latent_samples(prog.vae, module.vae_params, row["ctx"], row["mask"], jax.random.fold_in(k, 1))}
        if cfg.target_head:  # the head's target from the encoder mean, in the task's units
            info["target_hat"] = pred[3] * target_scale(row["task_id"], cfg.env.tasks.ranges())
        return row, z, info, jnp.argmax(pred[2], -1)

    outs = [one(k) for k in jax.random.split(key, cfg.eval_rounds)]
    # the rounds side by side along the env axis: z (T, E, D), the rest (T, E)
    row, z, info, pred = jax.tree_util.tree_map(lambda *a: np.concatenate([np.asarray(x) for x in a], axis=1), *outs)
    y = row["task_id"]
    warm = min(10, cfg.context_len)  # steps of context before the prediction is judged
    acc_all, acc_warm = float(np.mean(pred[1:] == y[1:])), float(np.mean(pred[warm:] == y[warm:]))
    zs, ys = z[warm:].reshape(-1, z.shape[-1]), y[warm:].reshape(-1)
    labels = np.asarray(dpmm.predict(module.prior, jnp.asarray(zs)))
    counts = np.asarray(component_task_counts(labels, ys, cfg.dpmm.k_max)).astype(int)
    quantity = np.where(np.isin(y, VELOCITY_IDS), info["v"], info["x"])
    err = np.abs(quantity - info["target"])
    last = max(1, min(20, err.shape[0] // 4))

    def task_means(vals, ids):  # the mean of vals over each task's entries
        return {n: float(vals[ids == i].mean()) if np.any(ids == i) else None for i, n in enumerate(TASK_NAMES)}

    per_task = task_means(err[-last:], y[-last:])
    # how much of each task's target variance the latent carries after the warm-up steps: its
    # mean (what the policy sees) and a posterior sample (what the decoder and the DPMM see)
    ts, z_smp = info["target"][warm:].reshape(-1), info["z_sample"][warm:].reshape(zs.shape)

    def r2(zz):
        return {n: float(target_r2(jnp.asarray(zz[ys == i]), jnp.asarray(ts[ys == i]))) if np.sum(ys == i) > zz.shape[-1] + 1 else None
                for i, n in enumerate(TASK_NAMES)}  # fmt: skip

    head = {}
    if cfg.target_head:  # mean |m_hat - target| after the warm-up steps
        head = {"target_head_error_per_task": task_means(np.abs(info["target_hat"][warm:] - info["target"][warm:]).reshape(-1), ys)}
    return {
        "summary": {
            "task_accuracy": acc_all,
            f"task_accuracy_after_{warm}_steps": acc_warm,
            "dpmm_components": float(dpmm.n_effective(module.prior)),
            "dpmm_ari": float(adjusted_rand_score(ys, labels)),
            "dpmm_purity": float(label_purity(labels, ys, cfg.dpmm.k_max)),
            # held-out latents per component (the components that hold any), one count per task
            "dpmm_task_counts": {str(k): counts[k].tolist() for k in np.nonzero(counts.sum(1))[0]},
            "tracking_error_final_per_task": per_task,
            "latent_mean_target_r2_per_task": r2(zs),
            "latent_sample_target_r2_per_task": r2(z_smp),
            **head,
            "episode_return": float(np.mean(np.sum(row["reward"], axis=0))),
            "episodes": int(y.shape[1]),
        },
        "z": zs,
        "y": ys,
        "pred": pred[warm:].reshape(-1),
        "info": info,
        "task": y,
    }


def tracking_figure(ev: dict, out: Path, dt: float, per_task: int = 4) -> None:
    """The simplified agent's position (goal tasks) or velocity (velocity tasks) over an episode
    for several targets of each task; targets dashed."""
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    task, info = ev["task"], ev["info"]
    t = np.arange(task.shape[0]) * dt
    for i, (ax, name) in enumerate(zip(axes, TASK_NAMES, strict=True)):
        envs_i = np.nonzero(task[0] == i)[0][:per_task]
        q = info["v"] if i in VELOCITY_IDS else info["x"]
        for e in envs_i:
            (line,) = ax.plot(t, q[:, e])
            ax.plot(t, info["target"][:, e], "--", color=line.get_color())
        ax.set_title(name)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position / velocity")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


HP_NAMES = META_STAGE_HP_NAMES  # meta_train.py --hp, meta_sweep.py --grid


def make_hparams(given: dict[str, float], cfg: MetaConfig) -> MetaStageHParams:
    """The stage's hyperparameters: the defaults but for ``given`` (names of :data:`HP_NAMES`);
    a weight that ``cfg`` has no term for is refused."""
    if "lambda_m" in given and not cfg.target_head:
        raise ConfigError("hp", f"lambda_m={given['lambda_m']}", "given with meta.target_head on (the weight of its loss)")
    base = MetaStageHParams.default()
    meta = MetaHParams.default(**{k: v for k, v in given.items() if k in META_HP_NAMES and k != "dpmm_alpha"})
    sac = SACHParams.default(**{k: v for k, v in given.items() if k in SAC_HP_NAMES})  # the high-level policy's
    dpmm_ = DPMMHParams.default(given["dpmm_alpha"]) if "dpmm_alpha" in given else base.dpmm
    return MetaStageHParams(meta, sac, dpmm_)


def check_continue(directory: str | Path, record: dict, cfg: MetaConfig, hparams: dict) -> None:
    """Refuse to go on from the module in ``directory`` (``record``: its ``meta_module.json``)
    under another config (:func:`~remap_jax.runs.driver.check_continuation`), other ``hparams``, or
    from an epoch inside a chunk."""
    check_continuation(directory, record, cfg)
    if "hparams" in record and record["hparams"] != hparams:
        raise ConfigMismatchError(f"{directory} was trained with hparams {record['hparams']}, this run has {hparams}")
    if int(record["epochs"]) % cfg.epochs_per_chunk:
        raise ConfigMismatchError(
            f"{directory} stopped at epoch {record['epochs']}, not a multiple of epochs_per_chunk={cfg.epochs_per_chunk}"
        )


def continue_from(cfg: MetaConfig, state: MetaState, directory: str | Path, record: dict) -> MetaState:
    """``state`` with the module in ``directory`` (``record``: its ``meta_module.json``;
    encoder + decoder, fitted DPMM, high-level agent), the epoch at the module's, the env-step
    count at its own plus this prefill and a key of its own."""
    module = load_module(directory, cfg, CONTINUE_MAY_DIFFER)
    epochs = int(record["epochs"])
    state = state._replace(vae_params=module.vae_params, agent=module.policy, prior=module.prior, fitted=jnp.array(epochs > 0),
                           key=jax.random.fold_in(state.key, epochs), env_steps=state.env_steps + int(record["env_steps"]),
                           epoch=jnp.int32(epochs))  # fmt: skip
    return state


def train(
    cfg: MetaConfig,
    out: Path,
    seed: int = 0,
    resume: bool = False,
    max_wall_s: float | None = None,
    hparams: dict | None = None,
    continue_dir: str | Path | None = None,
    resume_step: int | None = None,
) -> dict:
    """The whole run of a config (``meta_train.py`` parses its command line into it); ``hparams``
    overrides the default :class:`MetaStageHParams` (names of :data:`HP_NAMES`); ``continue_dir`` is
    ``--continue-from``; ``resume_step`` is ``--resume-step``."""
    given = dict(hparams or {})
    if continue_dir is not None:
        continue_dir, record = module_record(continue_dir)
        check_continue(continue_dir, record, cfg, given)  # refused before anything is written
    hp = make_hparams(given, cfg)
    rd = RunDir(out, cfg, resume=resume)
    ck_config = {**to_dict(cfg), "hparams": given}  # a resume must use the same hyperparameters
    prog = make_meta(cfg)
    state = jax.jit(prog.init)(jax.random.PRNGKey(seed), hp)
    chunk = jax.jit(prog.run_epochs, static_argnums=2)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, ck_config, resume, resume_step)
    if continue_dir is not None and start == 0:
        state = continue_from(cfg, state, continue_dir, record)
        start = int(record["epochs"])
        record_continuation(out, continue_dir, record, cfg)
    write_json(out / "hparams.json", given)
    n_chunks = -(-cfg.epochs // cfg.epochs_per_chunk)

    def chunk_fn(st, c):
        st, m = chunk(st, hp, cfg.epochs_per_chunk)
        return st, {k: float(v) for k, v in m.items()}

    state, done = run_chunks(
        state, chunk_fn, n_chunks=n_chunks, start=start // cfg.epochs_per_chunk, steps_per_chunk=cfg.epochs_per_chunk, rd=rd, ck=ck,
        config=ck_config, wall_s=wall_s, max_wall_s=max_wall_s, checkpoint_every=1, desc="meta-knowledge", finite_keys=("inference_loss", "critic_loss"),
        extra=lambda st: {"env_steps": int(st.env_steps)},
    )  # fmt: skip
    rd.close()
    # the module and its evaluation are written also when the run stopped early (--max-wall-s):
    # a partly trained module is inspectable and deployable; "finished" says which it is
    result = {"epochs_done": int(state.epoch), "finished": done >= n_chunks, "env_steps": int(state.env_steps)}
    if (origin := continuation(out)) is not None:
        result["continued_from"] = origin
    result.update(write_module_outputs(prog, cfg, state, out, seed, given, result))
    plots.training_curves(out / "metrics.jsonl", out / "reward_curve.png", ["episode_return", "task_accuracy", "components"], title="meta")
    return result


def write_module_outputs(prog: MetaProgram, cfg: MetaConfig, state: MetaState, out: Path, seed: int, given: dict, head: dict) -> dict:
    """The end of a run (``meta_train.py``, or one member of ``meta_sweep.py``): ``out/meta_module``
    (saved before the evaluation too, so a kill during it keeps the module), its evaluation on
    held-out task instances (key ``seed + 1000``) in ``out/eval.json`` after the entries of
    ``head``, and the plots of the latents, the decoder's confusion and the tracking.  Returns
    the evaluation summary."""
    record = {"env_steps": int(state.env_steps), "epochs": int(state.epoch), "hparams": given}
    save_module(out / MODULE.folder, cfg, state, **record, eval=None)
    ev = evaluate(prog, cfg, module_of(state), jax.random.PRNGKey(seed + 1_000))
    write_json(out / "eval.json", {**head, **ev["summary"]})
    save_module(out / MODULE.folder, cfg, state, **record, eval=ev["summary"])
    plots.latent_tsne(ev["z"], ev["y"], out / "latent_tsne.png", title=f"latents (ARI {ev['summary']['dpmm_ari']:.2f})")
    plots.confusion(ev["y"], ev["pred"], out / "confusion.png", title="decoder task prediction")
    tracking_figure(ev, out / "tracking.png", cfg.env.simplified.dt)
    return ev["summary"]
