"""A meta-training hyperparameter grid times seeds as one vmapped, jitted program, as
``experiments/meta_sweep.py`` runs it: every member a lane of ``jax.vmap`` over
:func:`remap_jax.meta.make_meta`'s epochs, a diverged member marked in its own row, and every
finite member's module, evaluation and plots as ``meta_train.py`` writes them."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from remap_jax import parallel
from remap_jax.checkpoint import Checkpointer
from remap_jax.config import TASK_NAMES, ConfigError, MetaSweepConfig, to_dict
from remap_jax.meta import make_meta
from remap_jax.report import write_json
from remap_jax.runs.driver import resume_state, run_chunks
from remap_jax.runs.meta_train import HP_NAMES, make_hparams, write_module_outputs
from remap_jax.runs.runlog import RunDir, device_name
from remap_jax.runs.sweep import members, write_report

SHORT = {"goal_forward": "gf", "goal_backward": "gb", "velocity_forward": "vf", "velocity_backward": "vb"}


def member_row(point: dict, seed: int, summary: dict | None) -> dict:
    """One line of the table: the member's hyperparameters, seed and evaluation (``None``:
    it diverged)."""
    row = {**point, "seed": seed, "status": "ok" if summary is not None else "diverged (non-finite loss)"}
    if summary is None:
        return row
    row.update({k: summary[k] for k in ("task_accuracy", "dpmm_components", "dpmm_ari", "episode_return")})
    for task in TASK_NAMES:
        row[f"err_{SHORT[task]}"] = summary["tracking_error_final_per_task"][task]
        row[f"r2_{SHORT[task]}"] = summary["latent_sample_target_r2_per_task"][task]
        if "target_head_error_per_task" in summary:
            row[f"head_err_{SHORT[task]}"] = summary["target_head_error_per_task"][task]
    return row


def train(
    cfg: MetaSweepConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
    resume_step: int | None = None,
) -> list[dict]:  # fmt: skip
    """The meta sweep of ``cfg`` into ``out``: one row per member (its hyperparameters, seed,
    evaluation, status), also in ``sweep.json`` and ``sweep.md``."""
    mcfg = cfg.meta
    points, seeds = members(cfg, HP_NAMES)
    rows = [(p, s) for p in points for s in seeds]
    if parallel.sharded(mcfg.parallel):
        raise ConfigError(
            "meta.parallel.data_shards", mcfg.parallel.data_shards, "1 in a sweep (members, not data, are spread over --devices)"
        )
    n = -(-len(rows) // cfg.devices) * cfg.devices  # padded to a multiple of the devices
    hps = parallel.pad_members(jax.tree_util.tree_map(lambda *v: jnp.stack(v), *[make_hparams(p, mcfg) for p, _ in rows]), n)
    keys = parallel.pad_members(jnp.stack([jax.random.PRNGKey(seed + s) for _, s in rows]), n)
    out = Path(out)
    rd = RunDir(out, cfg, resume=resume)
    prog = make_meta(mcfg)
    init_v = jax.jit(parallel.map_members(prog.init, n, cfg.devices))
    chunk_v = jax.jit(parallel.map_members(lambda st, hp: prog.run_epochs(st, hp, mcfg.epochs_per_chunk), n, cfg.devices))
    state = init_v(keys, hps)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, to_dict(cfg), resume, resume_step)
    n_chunks = -(-mcfg.epochs // mcfg.epochs_per_chunk)

    def chunk_fn(st, c):
        st, m = chunk_v(st, hps)
        ok = parallel.finite_members((st.vae_params, st.agent), n)[: len(rows)]
        means = {k: float(np.asarray(v)[: len(rows)][ok].mean()) if ok.any() else float("nan") for k, v in m.items()}
        return st, {**means, "members_diverged": int((~ok).sum())}

    state, done = run_chunks(
        state, chunk_fn, n_chunks=n_chunks, start=start // mcfg.epochs_per_chunk, steps_per_chunk=mcfg.epochs_per_chunk, rd=rd,
        ck=ck, config=to_dict(cfg), wall_s=wall_s, max_wall_s=max_wall_s, checkpoint_every=1,
        desc=f"meta sweep x{len(rows)}", extra=lambda st: {"env_steps": int(st.env_steps[0])},
    )  # fmt: skip
    rd.close()
    ok = parallel.finite_members((state.vae_params, state.agent), n)  # also right after a resume of a finished sweep, when no chunk ran
    table = []
    for i, (p, s) in enumerate(rows):
        summary = None
        if ok[i]:
            member = jax.tree_util.tree_map(lambda x, i=i: x[i], state)
            head = {"hparams": p, "seed": seed + s, "epochs_done": int(member.epoch), "env_steps": int(member.env_steps)}
            summary = write_module_outputs(prog, mcfg, member, out / "members" / f"{i:02d}", seed + s, p, head)
        table.append(member_row(p, s, summary))
    finished = done >= n_chunks
    write_json(out / "sweep.json", {"device": device_name(), "config": to_dict(cfg), "finished": finished,
                                    "epochs_done": int(state.epoch[0]), "env_steps": int(state.env_steps[0]), "members": table})  # fmt: skip
    per_member = [*points[0], "seed", "status", "task_accuracy", "dpmm_components", "dpmm_ari", "episode_return",
                  *(f"err_{v}" for v in SHORT.values()), *(f"r2_{v}" for v in SHORT.values()),
                  *((f"head_err_{v}" for v in SHORT.values()) if mcfg.target_head else ())]  # fmt: skip
    title = f"Meta sweep, prior {mcfg.dpmm.prior}, {int(state.epoch[0])} epochs ({device_name()})"
    write_report(out, title, points, len(seeds), table, ["task_accuracy", "dpmm_ari", "episode_return", "err_vf", "err_vb"], per_member)
    return table
