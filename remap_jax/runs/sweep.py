"""A SAC hyperparameter grid times seeds as one vmapped, jitted program, as
``experiments/sweep.py`` runs it: every member a lane of ``jax.vmap`` over
:func:`remap_jax.env_train.make_env_train`'s rounds (spread over ``devices`` with
:func:`remap_jax.parallel.map_members`), a diverged member marked in its own row, the table
per member and per grid point.  :func:`members` and :func:`write_report` serve the meta sweep too."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from remap_jax import parallel
from remap_jax.checkpoint import Checkpointer
from remap_jax.cli import parse_grid
from remap_jax.config import SAC_HP_NAMES, ConfigError, SweepConfig, to_dict
from remap_jax.env_train import make_env_train
from remap_jax.hparams import SACHParams
from remap_jax.report import markdown_table, write_json
from remap_jax.runs.driver import resume_state, run_chunks
from remap_jax.runs.runlog import RunDir, device_name


def members(cfg, names: Sequence[str] = SAC_HP_NAMES) -> tuple[list[dict[str, float]], list[int]]:
    """Grid points (one dict per point, cartesian product of ``cfg.grid``) and the seeds
    ``0 .. cfg.seeds - 1``; members are ordered point-major: point 0 seed 0, point 0 seed 1, ..."""
    grid = parse_grid(cfg.grid, names)
    points = [dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grid.values())] or [{}]
    return points, list(range(cfg.seeds))


def write_report(out: Path, title: str, points: list[dict], n_seeds: int, table: list[dict], stats: Sequence[str],
                 member_columns: Sequence[str]) -> str:  # fmt: skip
    """``out/sweep.md`` (also printed): per grid point the seeds that finished (status ``ok``)
    and the mean and std over them of each of ``stats``, then one line per member of ``table``."""
    per_point = []
    for p in points:
        got = [r for r in table if all(r[k] == p[k] for k in p) and r["status"] == "ok"]
        line = {**p, "seeds_ok": f"{len(got)}/{n_seeds}"}
        for k in stats:
            vals = [r[k] for r in got if r.get(k) is not None]
            line[f"{k}_mean"] = float(np.mean(vals)) if vals else None
            line[f"{k}_std"] = float(np.std(vals)) if vals else None
        per_point.append(line)
    md = (f"# {title}\n\n## Per grid point (over seeds)\n\n" + markdown_table(per_point, list(per_point[0]))
          + "\n\n## Per member\n\n" + markdown_table(table, list(member_columns)) + "\n")  # fmt: skip
    (out / "sweep.md").write_text(md)
    print(md)
    return md


def train(
    cfg: SweepConfig, out: str | Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None, resume_step: int | None = None
) -> list[dict]:
    """The sweep of ``cfg`` into ``out``: one row per member (its hyperparameters, seed, final
    evaluation, status), also in ``sweep.json`` and ``sweep.md``."""
    points, seeds = members(cfg)
    rows = [(p, s) for p in points for s in seeds]
    if parallel.sharded(cfg.parallel):
        raise ConfigError("parallel.data_shards", cfg.parallel.data_shards, "1 in a sweep (members, not data, are spread over --devices)")
    n = -(-len(rows) // cfg.devices) * cfg.devices  # padded to a multiple of the devices
    hps = parallel.pad_members(jax.tree_util.tree_map(lambda *v: jnp.stack(v), *[SACHParams.default(**p) for p, _ in rows]), n)
    keys = parallel.pad_members(jnp.stack([jax.random.PRNGKey(seed + s) for _, s in rows]), n)
    out = Path(out)
    rd = RunDir(out, cfg, resume=resume)
    prog = make_env_train(cfg.env, cfg.sac, parallel=cfg.parallel)

    init_v = jax.jit(parallel.map_members(prog.init, n, cfg.devices))
    round_v = jax.jit(parallel.map_members(lambda st, hp, k: prog.run_round(st, hp, k, cfg.steps_per_round), n, cfg.devices))
    fold_v = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))
    state = init_v(keys, hps)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, to_dict(cfg), resume, resume_step)
    last: dict[str, np.ndarray] = {}

    def finite(state) -> np.ndarray:
        """Members whose parameters and last evaluation are finite (the others diverged)."""
        return parallel.finite_members(state.agent, n)[: len(rows)] & np.isfinite(last["eval_return"])

    def chunk_fn(state, r):
        state, m = round_v(state, hps, fold_v(keys, 1_000 + r))
        last.update({k: np.asarray(v)[: len(rows)] for k, v in m.items()})
        ok = finite(state)
        return state, {"env_steps": int(state.env_steps[0]), "members_diverged": int((~ok).sum()),
                       "eval_return_mean": float(last["eval_return"][ok].mean()) if ok.any() else float("nan"),
                       "eval_return_best": float(last["eval_return"][ok].max()) if ok.any() else float("nan")}  # fmt: skip

    state, _ = run_chunks(
        state, chunk_fn, n_chunks=cfg.rounds, start=start, rd=rd, ck=ck, config=to_dict(cfg), wall_s=wall_s,
        max_wall_s=max_wall_s, checkpoint_every=1, desc=f"sweep {cfg.env.name} x{len(rows)}", extra=lambda st: {"env_steps": int(st.env_steps[0])},
    )  # fmt: skip
    rd.close()
    if not last:  # resumed a finished sweep: evaluate once more for the table
        _, m = round_v(state, hps, fold_v(keys, 99))
        last = {k: np.asarray(v)[: len(rows)] for k, v in m.items()}
    ok, table = finite(state), []
    for i, (p, s) in enumerate(rows):
        table.append({**p, "seed": s, "status": "ok" if ok[i] else "diverged (NaN)",
                      "eval_return": float(last["eval_return"][i]) if ok[i] else None,
                      "eval_tracking_error": float(last["eval_tracking_error"][i]) if ok[i] else None,
                      "env_steps": int(state.env_steps[i])})  # fmt: skip
    write_json(out / "sweep.json", {"device": device_name(), "config": to_dict(cfg), "members": table})
    write_report(out, f"Sweep on {cfg.env.name} ({device_name()})", points, len(seeds), table, ["eval_return"],
                 [*points[0], "seed", "status", "eval_return", "eval_tracking_error", "env_steps"])  # fmt: skip
    return table
