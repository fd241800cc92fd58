"""Figures of every stage as PNG files (matplotlib, Agg backend): training curves from a run's
``metrics.jsonl``, command tracking, latent t-SNE, confusion matrices, per-step MSE curves."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from envs.tasks import GOAL_IDS, NUM_TASKS, VELOCITY_IDS
from remap_jax.config import TASK_NAMES
from remap_jax.report import read_metrics


def training_curves(metrics_path: str | Path, out: str | Path, keys: Sequence[str], x: str = "env_steps", title: str = "") -> Path:
    """One panel per key of ``metrics.jsonl`` against ``x``."""
    rows = read_metrics(metrics_path)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.2), squeeze=False)
    for ax, k in zip(axes[0], keys, strict=True):
        pts = [(r.get(x, r["step"]), r[k]) for r in rows if k in r and r[k] is not None]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.plot(xs, ys)
        ax.set_xlabel(x)
        ax.set_title(k)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


def command_tracking(rollout: dict, out: str | Path, env_index: int = 0, dt: float = 1.0, title: str = "") -> Path:
    """Commanded (dashed) vs achieved position and velocity of one env over an episode; the
    active channel decides which panel a command is drawn in."""
    ch = np.asarray(rollout["channel"])[:, env_index]
    tgt = np.asarray(rollout["target"])[:, env_index]
    t = np.arange(len(ch)) * dt
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for ax, key, vel in ((axes[0], "x", False), (axes[1], "vx", True)):
        ax.plot(t, np.asarray(rollout[key])[:, env_index], label="achieved")
        mine = np.isin(ch, VELOCITY_IDS if vel else GOAL_IDS)
        ax.plot(t, np.where(mine, tgt, np.nan), "k--", label="commanded")
        ax.set_ylabel("velocity" if vel else "position")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    axes[1].set_xlabel("time (s)" if dt != 1.0 else "step")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


def confusion(labels: np.ndarray, predicted: np.ndarray, out: str | Path, title: str = "") -> np.ndarray:
    """Row-normalised confusion matrix of the decoder's task prediction; returns the counts."""
    from sklearn.metrics import confusion_matrix

    cm = confusion_matrix(labels, predicted, labels=list(range(len(TASK_NAMES))))
    norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(4.6, 4))
    ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
    for i in range(len(TASK_NAMES)):
        for j in range(len(TASK_NAMES)):
            ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black")
    short = [n.replace("velocity", "vel").replace("_forward", " fwd").replace("_backward", " bwd") for n in TASK_NAMES]
    ax.set_xticks(range(NUM_TASKS), short, rotation=30)
    ax.set_yticks(range(NUM_TASKS), short)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return cm


def latent_tsne(z: np.ndarray, labels: np.ndarray, out: str | Path, title: str = "", seed: int = 0, max_points: int = 2000) -> Path:
    """t-SNE (scikit-learn) of latents coloured by true task.  Fitted on one thread: its
    OpenMP loop over a few thousand points at most gains little from more, and where the CPU is
    busy (training, JAX's own threads, tests side by side) its threads wait on each other: two
    16-point fits took 81 s in the pipeline's smoke test with another test beside it."""
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(z))[:max_points]
    z, labels = np.asarray(z)[idx], np.asarray(labels)[idx]
    if z.shape[1] <= 2:
        emb = z
    else:
        with threadpool_limits(1):
            emb = TSNE(2, perplexity=min(30.0, max(2.0, (len(z) - 1) / 3)), random_state=seed).fit_transform(z)
    fig, ax = plt.subplots(figsize=(5, 4.4))
    for c, name in enumerate(TASK_NAMES):
        m = labels == c
        ax.scatter(emb[m, 0], emb[m, 1], s=4, label=name)
    ax.legend(markerscale=3, fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)
