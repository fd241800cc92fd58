"""Deployment on one body, as ``experiments/deploy_eval.py`` runs it (paper section `metareuse`,
the protocol of its Experiments section): the frozen modules loaded, the stride predictor
adapted and then frozen for the evaluation in each target source, every seed vmapped in one
compiled program, ``eval.json`` and the figures, and the deployment's folder rules."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from envs.tasks import VELOCITY_IDS
from remap_jax import plots
from remap_jax.checkpoint import fingerprint
from remap_jax.config import (
    TARGET_SOURCES,
    TASK_NAMES,
    ConfigError,
    DeployConfig,
    LowLevelConfig,
    MetaConfig,
    from_dict,
    to_dict,
)
from remap_jax.deploy import (
    Modules,
    controller_x,
    episode_tasks,
    leak_switches,
    make_deploy,
    program_config,
    summarize,
    target_table,
)
from remap_jax.low_level import controller_record, load_controller
from remap_jax.meta import load_module, module_record
from remap_jax.paper import PAPER_TARGETS
from remap_jax.report import write_json
from remap_jax.runs.runlog import RunDir, device_name


def parse_targets(values: Sequence[str] | None) -> tuple[tuple[float, ...], ...] | None:
    """``--targets``: ``paper``, or ``4 k`` numbers (``k`` per task, task-major); ``None`` for
    targets sampled from the task ranges."""
    if values is None:
        return None
    if list(values) == ["paper"]:
        return PAPER_TARGETS
    try:
        nums = [float(v) for v in values]
    except ValueError:
        raise ConfigError("targets", tuple(values), "'paper' or numbers") from None
    if len(nums) % 4:
        raise ConfigError("targets", tuple(values), "4 k numbers: k per task (goal fwd, goal bwd, vel fwd, vel bwd)")
    k = len(nums) // 4
    return tuple(tuple(nums[i * k : (i + 1) * k]) for i in range(4))


def module_identity(meta_dir: str | Path, low_dir: str | Path) -> dict:
    """What a deployment ran on: per module (``meta``, ``low``) the folder's
    :func:`~remap_jax.checkpoint.fingerprint` and its training env steps.  ``config.json``
    records it, so a deployment read back later can be told from one of other modules that
    were saved under the same path since."""
    (m_dir, m_json), (c_dir, c_json) = module_record(meta_dir), controller_record(low_dir)
    return {"meta": {"fingerprint": fingerprint(m_dir), "env_steps": int(m_json.get("env_steps", 0))},
            "low": {"fingerprint": fingerprint(c_dir), "env_steps": int(c_json.get("env_steps", 0))}}  # fmt: skip


def check_identity(saved_dir: Path, identity: dict, where: str) -> bool:
    """Refuse (:class:`~remap_jax.config.ConfigError`, naming ``where``) a deployment in
    ``saved_dir`` (``OUT/<agent>/``) made with other modules than ``identity``
    (:func:`module_identity`): by the fingerprints its ``config.json`` records, or, for one from
    before they were recorded, by the env steps its ``eval.json`` files count.  True when the
    fingerprints matched, False when only the env steps could be compared."""
    cfg_file = saved_dir / "config.json"
    recorded = json.loads(cfg_file.read_text()).get("config", {}).get("modules") if cfg_file.exists() else None
    if recorded is not None:
        for k in ("meta", "low"):
            if recorded[k]["fingerprint"] != identity[k]["fingerprint"]:
                raise ConfigError(where, str(saved_dir), f"a deployment of the {k} module given now ({k} folder fingerprint differs: "
                                  f"it was retrained or replaced since); choose another --out")  # fmt: skip
        return True
    names = {"meta": "meta", "low": "low_level"}
    for ev_file in sorted(saved_dir.glob("*/eval.json")):
        steps = json.loads(ev_file.read_text()).get("env_steps", {})
        for k, n in names.items():
            if n in steps and steps[n] != identity[k]["env_steps"]:
                raise ConfigError(where, str(ev_file), f"a deployment of the {k} module given now (made with one of {steps[n]:,} env "
                                  f"steps, not {identity[k]['env_steps']:,}); choose another --out")  # fmt: skip
    return False


def load_modules(meta_dir: str | Path, low_dir: str | Path, agent: str) -> tuple[MetaConfig, LowLevelConfig, Modules, dict]:
    m_dir, m_json = module_record(meta_dir)
    c_dir, c_json = controller_record(low_dir)
    meta_cfg = from_dict(MetaConfig, m_json["config"])
    low_cfg = from_dict(LowLevelConfig, c_json["config"])
    if low_cfg.env.name != agent:
        raise ConfigError("agent", agent, f"the body the controller in {c_dir} was trained for ({low_cfg.env.name!r})")
    mods = Modules(load_module(m_dir, meta_cfg), load_controller(c_dir, low_cfg, c_json["obs_size"], c_json["act_size"]))
    steps = {"meta": int(m_json.get("env_steps", 0)), "low_level": int(c_json.get("env_steps", 0))}
    return meta_cfg, low_cfg, mods, steps


def evaluator(meta_cfg, low_cfg, dcfg: DeployConfig, given: bool) -> Callable[..., tuple[dict, int]]:
    """``evaluate(mods, key, target_source, targets=None)``: adaptation then evaluation for
    every seed (vmapped) under ``dcfg``'s protocol; records with a leading seed axis, and the
    adaptation's env steps.  ``targets`` (with ``given``): the ``(4, episodes_per_task)``
    evaluation targets (:func:`target_table`), else sampled.  With the "finetune_decoder" leak
    the evaluation runs with the decoder the adaptation fine-tuned (the module passed in is not
    changed).  One compiled program (:func:`_evaluator`) serves both target sources, every
    protocol (traced flags), any modules and any given targets (arguments, not constants)."""
    run = _evaluator(meta_cfg, low_cfg, program_config(dcfg), given)
    switches = leak_switches(dcfg.leaks)

    def evaluate(mods: Modules, key: jax.Array, target_source: str, targets: jax.Array | None = None) -> tuple[dict, int]:
        return run(mods, key, target_source, targets, switches)

    return evaluate


@functools.lru_cache(maxsize=16)
def _evaluator(meta_cfg, low_cfg, dcfg: DeployConfig, given: bool) -> Callable[..., tuple[dict, int]]:
    """:func:`evaluator`'s program, ``evaluate(mods, key, target_source, targets, switches)``;
    memoised by its (hashable) arguments, so a second deployment with the same configs in a
    process reuses the compiled program."""
    prog = make_deploy(meta_cfg, low_cfg, dcfg)
    tasks_cfg = low_cfg.env.tasks

    def one_seed(mods, k, inferred, tgt, switches):
        k_init, k_ad_t, k_ad, k_ev_t, k_ev = jax.random.split(k, 5)
        st, buf = prog.init_stride(k_init)
        adapt_steps = jnp.int32(0)
        for r in range(dcfg.adaptation_rounds):
            task = episode_tasks(jax.random.fold_in(k_ad_t, r), tasks_cfg, dcfg.adaptation_episodes)
            res = prog.run(mods, st, buf, jax.random.fold_in(k_ad, r), task, True, inferred, switches)
            st, buf, adapt_steps = res.stride, res.buffer, adapt_steps + res.env_steps
            mods = mods._replace(meta=mods.meta._replace(vae_params=res.vae_params))
        res = prog.run(mods, st, buf, k_ev, episode_tasks(k_ev_t, tasks_cfg, dcfg.episodes_per_task, tgt), False, inferred, switches)
        return res.records, adapt_steps

    run = jax.jit(jax.vmap(one_seed, in_axes=(None, 0, None, None, None)))

    def evaluate(mods: Modules, key: jax.Array, target_source: str, targets: jax.Array | None, switches: jax.Array) -> tuple[dict, int]:
        if (targets is not None) != given:
            raise ValueError(f"this evaluator was built for {'given' if given else 'sampled'} targets")
        rec, steps = run(mods, jax.random.split(key, dcfg.seeds), jnp.asarray(target_source == "inferred"), targets, switches)
        return jax.tree_util.tree_map(np.asarray, rec), int(np.sum(steps))

    return evaluate


def protocol_record(dcfg: DeployConfig) -> dict:
    """What ``eval.json`` says of the protocol: its name and every switch."""
    return {"protocol": dcfg.protocol, "leaks": list(dcfg.leaks), "decoder_finetuned": "finetune_decoder" in dcfg.leaks,
            "finetune_lr": dcfg.finetune_lr, "task_switch_threshold": dcfg.task_switch_threshold,
            "lock_start_step": dcfg.lock_start_step, "lock_ratio": dcfg.lock_ratio}  # fmt: skip


def protocol_modes(dcfg: DeployConfig, modes: Sequence[str] | None) -> tuple[str, ...]:
    """The target sources to run: ``modes`` (default both; ``strict`` allows only ``inferred``)."""
    if dcfg.protocol == "strict":
        if modes is not None and tuple(modes) != ("inferred",):
            raise ConfigError("modes", tuple(modes), "('inferred',) for protocol 'strict' (no true target)")
        return ("inferred",)
    return TARGET_SOURCES if modes is None else tuple(modes)


def figures(rec: dict, out: Path, title: str) -> dict:
    """The deployment figures; returns the encoding-vs-target regression R^2 per task."""
    hl = rec["sq_error"].shape[-1]
    tid = rec["task_id"][0]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.3))
    for i, (ax, name) in enumerate(zip(axes, TASK_NAMES, strict=True)):
        eps = rec["sq_error"][:, tid == i].reshape(-1, hl)
        mu, sd = eps.mean(0), eps.std(0)
        ax.plot(mu)
        ax.fill_between(np.arange(hl), np.maximum(mu - sd, 0), mu + sd, alpha=0.3)
        ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel("high-level step")
    axes[0].set_ylabel("squared error")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / "mse_per_step.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.3))
    for i, (ax, name) in enumerate(zip(axes, TASK_NAMES, strict=True)):
        q = rec["vx"][0] if i in VELOCITY_IDS else rec["x"][0]
        for e in np.nonzero(tid == i)[0][:4]:
            (line,) = ax.plot(q[e])
            ax.axhline(rec["target"][0, e], ls="--", color=line.get_color())
        ax.set_title(name)
        ax.set_xlabel("high-level step")
    axes[0].set_ylabel("position / velocity")
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=110)
    plt.close(fig)
    warm = min(10, hl - 1)
    z = rec["z"][:, :, warm:].reshape(-1, rec["z"].shape[-1])
    labels = np.broadcast_to(rec["task_id"][:, :, None], rec["z"].shape[:3])[:, :, warm:].reshape(-1)
    plots.latent_tsne(z, labels, out / "latent_tsne.png", title=f"{title}: deployed latents")
    pred = rec["decoded"].reshape(-1)  # the decoder's reading, also where the oracle channel was acted on
    true = np.broadcast_to(rec["task_id"][:, :, None], rec["decoded"].shape).reshape(-1)
    plots.confusion(true, pred, out / "confusion.png", title=f"{title}: decoded task")
    from sklearn.linear_model import LinearRegression

    r2 = {}
    fig, ax = plt.subplots(figsize=(5, 4))
    for i, name in enumerate(TASK_NAMES):
        m = tid == i
        zi = rec["z"][:, m, warm:].mean(axis=2).reshape(-1, rec["z"].shape[-1])
        ti = np.broadcast_to(rec["target"][:, m], (*rec["z"].shape[:1], int(m.sum()))).reshape(-1)
        if len(np.unique(ti)) < 2:
            r2[name] = None
            continue
        reg = LinearRegression().fit(zi, ti)
        r2[name] = float(reg.score(zi, ti))
        ax.scatter(ti, reg.predict(zi), s=6, label=f"{name} (R2 {r2[name]:.2f})")
    ax.set_xlabel("target")
    ax.set_ylabel("linear read-out of z")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "encoding_regression.png", dpi=110)
    plt.close(fig)
    return r2


def deploy(
    dcfg: DeployConfig, agent: str, meta_dir, low_dir, out_root: Path, modes=None, targets=None, seed: int = 0, resume: bool = False
) -> dict:
    """Adapt and evaluate ``agent`` in each mode (default: :func:`protocol_modes`);
    ``OUT/<agent>/<mode>/eval.json`` and figures.  ``targets``: per task a tuple of evaluation
    targets (:func:`parse_targets`), or None (sampled).  ``OUT/<agent>/config.json`` records the
    deployment (config, modules, targets, seed; git commit, package versions, device) as a
    training run's does: a folder that holds one is refused unless ``resume``, which runs only
    the modes without an ``eval.json`` and refuses another config by field.  A mode's
    ``eval.json`` is never overwritten; everything is checked before anything runs."""
    modes = protocol_modes(dcfg, modes)
    root = Path(out_root) / agent
    taken = [str(root / m / "eval.json") for m in modes if (root / m / "eval.json").exists()]
    if taken and not (root / "config.json").exists():  # a deployment from before config.json was written
        raise ConfigError("out", str(out_root), f"a folder without a deployment of {agent} ({taken[0]} would be overwritten)")
    meta_cfg, low_cfg, mods, steps = load_modules(meta_dir, low_dir, agent)  # a missing module is refused before the record
    record = {"deploy": to_dict(dcfg), "agent": agent, "meta": str(meta_dir), "low": str(low_dir), "seed": seed,
              "targets": None if targets is None else [list(t) for t in targets], "modules": module_identity(meta_dir, low_dir)}  # fmt: skip
    RunDir(root, record, resume=resume, tensorboard=False, metrics=False).close()
    results = {m: json.loads((root / m / "eval.json").read_text()) for m in modes if (root / m / "eval.json").exists()}
    modes = [m for m in modes if m not in results]
    evaluate = evaluator(meta_cfg, low_cfg, dcfg, targets is not None) if modes else None
    table = None if targets is None else target_table(targets, dcfg.episodes_per_task)
    for mode in modes:
        out = root / mode
        out.mkdir(parents=True, exist_ok=True)
        rec, adapt_steps = evaluate(mods, jax.random.PRNGKey(seed), mode, table)
        summary = summarize(rec)
        r2 = figures(rec, out, f"{agent} ({mode}, {dcfg.protocol})")
        ev = {"agent": agent, "target_source": mode, "seeds": dcfg.seeds, "episodes_per_task": dcfg.episodes_per_task,
              "horizon": dcfg.high_level_steps, **summary,
              "env_steps": {**steps, "deploy_adaptation": adapt_steps},
              "mean_stride": float(rec["stride"].mean()), "encoding_regression_r2": r2, "device": device_name(),
              "targets_given": targets is not None, "targets": None if targets is None else [list(t) for t in targets],
              "channel_source": dcfg.channel_source, "controller_x": controller_x(low_cfg, dcfg), **protocol_record(dcfg)}  # fmt: skip
        write_json(out / "eval.json", ev)
        results[mode] = ev
        print(f"{agent} {mode}: goal mse mean {ev['goal_mse_mean']:.3g} final {ev['goal_mse_final']:.3g}; vel mse mean "
              f"{ev['vel_mse_mean']:.3g} first10 {ev['vel_mse_first10']:.3g} final {ev['vel_mse_final']:.3g}; "
              f"task accuracy {ev['task_accuracy']:.3f}; fall rate {ev['fall_rate']:.3f}"
              + (f" (median fall at low-level step {ev['fall_step_quartiles'][1]:.0f})" if ev["fall_step_quartiles"] else ""))  # fmt: skip
    return results
