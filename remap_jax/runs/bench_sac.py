"""Our SAC trainer beside brax's on the same env, sizes and device, as ``experiments/bench_sac.py``
runs it (its docstring says what is timed)."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from remap_jax.cli import RunArgs
from remap_jax.config import ParallelConfig, Placement, SACConfig, env_config, low_level_preset
from remap_jax.env_train import make_env_train
from remap_jax.hparams import SACHParams
from remap_jax.report import BENCHMARKS, markdown_table, update_markdown_section, write_json
from remap_jax.runs.runlog import device_name

DOCS = BENCHMARKS
SIZES = {"smoke": dict(prefill=8, num_envs=4, batch=32, env_steps=256, evals=2, horizon=16, updates=(1,), hidden=(16, 16)),
         "cpu": dict(prefill=16, num_envs=16, batch=128, env_steps=4096, evals=2, horizon=100, updates=(1,), hidden=(64, 64)),
         "paper": dict(prefill=64, num_envs=128, batch=512, env_steps=1_000_000, evals=5, horizon=1000, updates=(8, 64), hidden=(256, 256))}  # fmt: skip


def install_device_put_replicated() -> bool:
    """Give jax back ``device_put_replicated`` if it lacks it (brax 0.14.2 needs it)."""
    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.array(devices), ("d",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
        return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    return True


def run_brax(name: str, s: dict, updates: int, env_steps: int, seed: int) -> dict:
    from brax import envs as brax_envs
    from brax.training.agents.sac import networks as brax_networks
    from brax.training.agents.sac import train as brax_sac

    env = brax_envs.get_environment(name, backend="mjx")
    prefill = s["prefill"] * s["num_envs"]
    evals: list[tuple[int, float, float]] = []  # (env steps, return, seconds since the start)
    sps: list[float] = []
    t0 = time.perf_counter()

    def progress(step, metrics):
        evals.append((int(step), float(metrics["eval/episode_reward"]), time.perf_counter() - t0))
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            stamps.append(time.perf_counter() - t0)

    stamps: list[float] = []
    brax_sac.train(
        environment=env, num_timesteps=env_steps, episode_length=s["horizon"], num_envs=s["num_envs"], num_eval_envs=128,
        learning_rate=3e-4, discounting=0.99, tau=0.005, batch_size=s["batch"], grad_updates_per_step=updates,
        min_replay_size=prefill, max_replay_size=env_steps, num_evals=s["evals"], normalize_observations=True,
        deterministic_eval=True, seed=seed, progress_fn=progress,
        network_factory=functools.partial(brax_networks.make_sac_networks, hidden_layer_sizes=s["hidden"]),
    )  # fmt: skip
    steady = float(np.median(sps[1:])) if len(sps) > 1 else sps[0]
    return {"env_steps_per_s": steady, "grad_updates_per_s": steady * updates / s["num_envs"], "evals": evals,
            "first_epoch_s": stamps[0] if stamps else None, "total_s": time.perf_counter() - t0}  # fmt: skip


def sac_options(ns) -> dict:
    """The SACConfig fields the command line sets for our trainer (speed and std/prefill options)."""
    return {"update_unroll": ns.unroll, "flat_optimizer": ns.flat_optimizer, "stacked_critics": ns.stacked_critics,
            "std_head": ns.std_head, "prefill_policy": ns.prefill_policy}  # fmt: skip


def recipe_sac(recipe: str, name: str) -> SACConfig | None:
    """Our trainer's SAC settings for ``--ours-recipe``: ``"bench"`` (``None``: the benchmark's
    own sizes, brax's settings) or ``"fast"`` (the ``fast`` low-level preset's SAC on ``name``:
    thousands of envs, big batches, few updates per vectorized step)."""
    return None if recipe == "bench" else low_level_preset(recipe, name).sac


def seconds_to(evals: list, target: float) -> float | None:
    """The wall seconds (compilation included) at the first evaluation whose return reaches
    ``target``; ``evals``: ``(env steps, return, seconds)`` entries in order; ``None`` if none does."""
    return next((float(e[2]) for e in evals if e[1] >= target), None)


def run_ours(name: str, s: dict, updates: int, env_steps: int, seed: int, shards: int = 1, observe_x: bool = False,
             recipe: SACConfig | None = None, placement: Placement = "devices", **options) -> dict:  # fmt: skip
    """Our trainer on brax's observation (no x position) unless ``observe_x`` (the task envs'
    observation); ``options`` are SACConfig fields (:func:`sac_options`); ``shards > 1`` runs
    it data-parallel (``ParallelConfig(shards, placement)``) with ``shards`` times the envs and
    the batch (weak scaling: each shard keeps the preset's share), one shard per device or, with
    ``placement="vmap"``, all shards on one device.  ``recipe``: SAC settings instead of the
    benchmark's (:func:`recipe_sac`; ``updates`` is then its own)."""
    if recipe is not None:
        s = {**s, "num_envs": recipe.num_envs, "batch": recipe.batch_size}
    s = {**s, "num_envs": s["num_envs"] * shards, "batch": s["batch"] * shards}
    prefill_steps = s["prefill"] if recipe is None else recipe.prefill_steps
    n_rounds = s["evals"] - 1
    per_round = max(1, (env_steps - prefill_steps * s["num_envs"]) // (s["num_envs"] * n_rounds))
    sizes = dict(num_envs=s["num_envs"], batch_size=s["batch"], prefill_steps=prefill_steps,
                 replay_size=-(-env_steps // s["num_envs"]) * s["num_envs"], normalize_observations=True, **options)  # fmt: skip
    if recipe is None:
        cfg = SACConfig(hidden=s["hidden"], grad_updates_per_step=updates, **sizes)
    else:
        cfg = dataclasses.replace(recipe, **{**sizes, "replay_size": min(recipe.replay_size, sizes["replay_size"])})
        updates = cfg.grad_updates_per_step
    env = env_config(name, reward="forward", horizon=s["horizon"], observe_x=observe_x)
    prog = make_env_train(env, cfg, parallel=ParallelConfig(shards, placement))
    hp = SACHParams.default(target_entropy_scale=0.5)
    t0 = time.perf_counter()
    init, chunk, evaluate = jax.jit(prog.init), jax.jit(prog.run_chunk, static_argnums=2, donate_argnums=0), jax.jit(prog.evaluate)
    state = jax.block_until_ready(init(jax.random.PRNGKey(seed), hp))
    ev = evaluate(state, jax.random.PRNGKey(seed + 100))
    evals = [(int(state.env_steps), float(ev["return"]), time.perf_counter() - t0)]  # (env steps, return, seconds)
    times, stamps = [], []
    for r in range(n_rounds):
        t = time.perf_counter()
        state, m = chunk(state, hp, per_round)
        jax.block_until_ready(state.agent.actor_params)
        times.append(time.perf_counter() - t)
        stamps.append(time.perf_counter() - t0)
        ev = evaluate(state, jax.random.PRNGKey(seed + 101 + r))
        evals.append((int(state.env_steps), float(ev["return"]), time.perf_counter() - t0))
    steady = per_round * s["num_envs"] / (float(np.median(times[1:])) if len(times) > 1 else times[0])
    return {"env_steps_per_s": steady, "grad_updates_per_s": steady * updates / s["num_envs"], "evals": evals,
            "first_epoch_s": stamps[0], "total_s": time.perf_counter() - t0, "finite": bool(np.isfinite(float(m["critic_loss"]))),
            "sac": {"num_envs": cfg.num_envs, "batch_size": cfg.batch_size, "grad_updates_per_step": updates}}  # fmt: skip


def saved_rows(path: Path, keys: tuple[str, ...] = ("ours", "brax")) -> list[dict]:
    """The rows of a saved table, each with every one of ``keys``: a ``bench_sac.json`` list
    (both trainers; ``("devices", "ours")`` for a ``bench_sac_scaling.json``), or a dict that
    keeps them under ``rows`` (the files in ``docs/data``)."""
    data = json.loads(path.read_text())
    rows = data if isinstance(data, list) else data.get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, dict) and all(k in r for k in keys) for r in rows):
        raise ValueError(f"{path}: no rows with all of {list(keys)} (a saved list of rows, or a dict with 'rows')")
    return rows


def write_docs(rows: list[dict], preset: str) -> str:
    def options(r: dict) -> str:
        o = [f"unroll {r['unroll']}" if r.get("unroll", 1) > 1 else "", "flat Adam" if r.get("flat_optimizer") else "",
             "stacked critics" if r.get("stacked_critics") else "",
             f"{r['std_head']} std" if r.get("std_head", "tanh_log_std") != "tanh_log_std" else "",
             "initial-policy prefill" if r.get("prefill_policy") == "initial" else "",
             "x in obs" if r.get("observe_x", True) else "",  # rows before observe_x existed had it
             "CUDA-graph flags" if "command_buffer" in r.get("xla_flags", "") else "", r.get("ours_code", ""),
             "ours: the fast recipe's SAC" if r.get("ours_recipe", "bench") == "fast" else ""]  # fmt: skip
        return ", ".join(x for x in o if x) or "default"

    table = [{"env": r["env"], "updates/step": r["updates"], "device": r["device"], "options": options(r), "seed": r.get("seed", 0),
              "brax env steps/s": r["brax"]["env_steps_per_s"], "ours env steps/s": r["ours"]["env_steps_per_s"],
              "speed-up": r["ours"]["env_steps_per_s"] / r["brax"]["env_steps_per_s"],
              "brax grad updates/s": r["brax"]["grad_updates_per_s"], "ours grad updates/s": r["ours"]["grad_updates_per_s"],
              "brax 1st epoch s": r["brax"]["first_epoch_s"], "ours 1st epoch s": r["ours"]["first_epoch_s"],
              "env steps": r["brax"]["evals"][-1][0], "brax return": r["brax"]["evals"][-1][1], "ours return": r["ours"]["evals"][-1][1],
              **({f"{who} s to {r['target_return']:g}": "not reached" if r[who].get("seconds_to_target") is None else r[who]["seconds_to_target"]
                  for who in ("brax", "ours")} if "target_return" in r else {})}
             for r in rows]  # fmt: skip
    body = (f"`experiments/bench_sac.py --preset {preset}`: both trainers in one process, same env, same settings "
            "(128 envs, batch 512, (256, 256) networks, Adam 3e-4, gamma 0.99, tau 0.005, target entropy -0.5|A|, "
            "observation normalisation, forward-running reward). Steady-state throughput excludes evaluations and the "
            "first (compiling) epoch; '1st epoch s' is the wall time to the end of the first training epoch, compile "
            "and prefill included. Returns are deterministic 128-episode evaluations at the last evaluation.\n\n"
            + markdown_table(table, list(table[0])))  # fmt: skip
    update_markdown_section(DOCS, f"bench_sac_{preset}", body, title="Benchmarks")
    return body


def scaling(ns: argparse.Namespace, s: dict, args: RunArgs, out: Path) -> list[dict]:
    """Ours on 1, 2, 4, ... devices (``--scaling``); counts above the visible devices are
    recorded as not run."""
    rows = []
    for name in ns.envs:
        for u in ns.updates or s["updates"][:1]:
            for n in ns.scaling:
                row = {"env": name, "updates": u, "devices": n, "placement": ns.placement, "device": device_name(), "preset": args.preset,
                       "unroll": ns.unroll}  # fmt: skip
                if ns.placement == "devices" and n > jax.device_count():
                    row["ours"] = None
                    row["note"] = f"not run: {jax.device_count()} device(s) visible"
                else:
                    row["ours"] = run_ours(
                        name, s, u, (ns.env_steps or s["env_steps"]) * n, args.seed, shards=n, placement=ns.placement,
                        observe_x=ns.observe_x, **sac_options(ns),
                    )  # fmt: skip
                print(json.dumps(row), flush=True)
                rows.append(row)
                write_json(out / "bench_sac_scaling.json", rows)
    if ns.docs:
        print(write_scaling_docs(rows, args.preset))
    return rows


def write_scaling_docs(rows: list[dict], preset: str) -> str:
    """The ``--scaling`` table (rows of one preset) into ``docs/benchmarks.md``."""
    s = SIZES[preset]
    table = [{"env": r["env"], "updates/step": r["updates"], "shards": r["devices"], "placement": r["placement"], "device": r["device"],
              "envs": s["num_envs"] * r["devices"], "batch": s["batch"] * r["devices"],
              "env steps/s": r["ours"]["env_steps_per_s"] if r["ours"] else r["note"],
              "grad updates/s": r["ours"]["grad_updates_per_s"] if r["ours"] else "-"} for r in rows]  # fmt: skip
    body = (f"`experiments/bench_sac.py --preset {preset} --scaling ...`: our trainer data-parallel in N shards (`ParallelConfig.data_shards`, "
            "mesh axis `data`; placement `devices`: one GPU each, `vmap`: all on one GPU), weak scaling: "
            f"{s['num_envs']} envs and batch {s['batch']} per shard, gradients averaged across shards.\n\n"
            + markdown_table(table, list(table[0])))  # fmt: skip
    update_markdown_section(DOCS, f"bench_sac_scaling_{preset}", body, title="Benchmarks")
    return body


def run(args: RunArgs, ns: argparse.Namespace) -> list[dict]:
    """The benchmark once its command line is read (``args``: the common flags, ``ns``: its own)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if ns.docs_from:
        if ns.scaling:  # saved bench_sac_scaling.json lists
            rows = [r for f in ns.docs_from for r in saved_rows(Path(f), ("devices", "ours"))]
            print(write_scaling_docs(rows, args.preset))
            return rows
        rows = [r for f in ns.docs_from for r in saved_rows(Path(f))]
        print(write_docs(rows, args.preset))
        return rows
    patched = install_device_put_replicated()
    print(f"device: {device_name()}; jax {jax.__version__}; jax.device_put_replicated drop-in installed for brax: {patched}")
    s = {**SIZES[args.preset], **({"evals": ns.evals} if ns.evals else {})}
    if ns.scaling:
        return scaling(ns, s, args, out)
    rows = []
    for name in ns.envs:
        for u in ns.updates or s["updates"]:
            steps = ns.env_steps or (s["env_steps"] if u <= 8 else s["env_steps"] // 10)
            row = {"env": name, "updates": u, "device": device_name(), "preset": args.preset, "seed": args.seed, "drop_in_device_put_replicated": patched,
                   "unroll": ns.unroll, "flat_optimizer": ns.flat_optimizer, "stacked_critics": ns.stacked_critics, "std_head": ns.std_head,
                   "prefill_policy": ns.prefill_policy, "observe_x": ns.observe_x, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                   "ours_recipe": ns.ours_recipe,
                   "ours": run_ours(name, s, u, steps, args.seed, observe_x=ns.observe_x, recipe=recipe_sac(ns.ours_recipe, name),
                                    **sac_options(ns))}  # fmt: skip
            print(json.dumps({"env": name, "updates": u, "ours": row["ours"]}), flush=True)
            if not ns.no_brax:
                row["brax"] = run_brax(name, s, u, steps, args.seed)
                print(json.dumps({"env": name, "updates": u, "brax": row["brax"]}), flush=True)
            if ns.target_return is not None:  # the wall seconds to the target return, compilation included
                row["target_return"] = ns.target_return
                for who in ("ours", "brax"):
                    if who in row:
                        row[who]["seconds_to_target"] = seconds_to(row[who]["evals"], ns.target_return)
            rows.append(row)
            write_json(out / "bench_sac.json", rows)
    if ns.docs and not ns.no_brax:
        print(write_docs(rows, args.preset))
    return rows
