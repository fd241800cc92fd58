"""Train several bodies' SMAI controllers side by side as one jitted program (paper section
`lowlevelpretrain`, :mod:`remap_jax.lowlevel_group`).

    python experiments/low_level_group.py --agents halfcheetah ant walker2d hopper --preset paper --out runs/low_group
    python experiments/low_level_group.py --agents halfcheetah ant walker2d hopper --preset paper --out runs/low_group --resume

Each body keeps its own preset (env, reward, curriculum, epochs) from
:func:`remap_jax.config.low_level_preset`; the SAC settings are shared, since the bodies'
updates are one ``vmap`` (on a GPU, where an update is bound by kernel latency, ``B`` bodies
cost about the launches of one).  Overrides may change only ``--sac.*``, ``--chunk-steps``,
``--checkpoint-every`` and ``--max-env-steps`` (each body's own budget, checked after every
step; ``--paper-budget`` gives each body the paper's env steps for it instead), which apply
to every body.  A body whose curriculum has run its epochs, or which has spent its budget,
stops and waits, frozen, for the others.

Writes ``config.json`` (every body's config), ``metrics.jsonl`` (per body ``<agent>/<metric>``),
TensorBoard events and orbax checkpoints (``--resume`` continues from the newest); at the end,
also after a stop by ``--max-wall-s``, each body's folder ``OUT/<agent>/`` as
``low_level_train.py`` writes one (``controller/`` at the body's own sizes, its
``metrics.jsonl``, ``eval_commands.json``, ``reward_curve.png``, ``command_tracking.png``), so
``deploy_eval.py --low OUT/<agent>`` and ``low_level_train.py --continue-from OUT/<agent>`` take it.

``--continue-from AGENT=DIR ...`` starts those bodies from saved controllers (``DIR`` as for
``low_level_train.py --continue-from``: their actor, critics, Adam moments and statistics, the
curriculum at their epoch; the replay starts afresh), the others from scratch, when the run's
own checkpoints are gone (e.g. on the next lent machine):

    python experiments/low_level_group.py --agents halfcheetah ant --preset paper --out runs/low_group2 --continue-from halfcheetah=runs/low_group/halfcheetah ant=runs/low_group/ant
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from low_level_train import continued_env, finish, max_chunks, outcome  # experiments/ is on the path

from remap_jax.checkpoint import Checkpointer
from remap_jax.cli import main_guard, parse
from remap_jax.config import (
    BODIES,
    CONTINUE_MAY_DIFFER,
    LOW_LEVEL_BROADCAST,
    ConfigError,
    LowLevelConfig,
    LowLevelGroupConfig,
    SACHParams,
    low_level_preset,
    paper_budget,
    shared_low_level,
    to_dict,
    validate,
)
from remap_jax.driver import check_continuation, continuation, record_continuation, resume_state, run_chunks
from remap_jax.lowlevel import controller_record, load_controller
from remap_jax.lowlevel_group import GroupProgram, GroupState, make_low_level_group, pad, unpad
from remap_jax.runlog import RunDir


def group_config(preset: str, agents: Sequence[str], first) -> LowLevelGroupConfig:
    """The bodies' presets with ``first``'s (the first agent's config after the overrides)
    shared fields; an override of any other field is refused by name."""
    base = low_level_preset(preset, agents[0])
    for f in dataclasses.fields(base):
        if f.name not in LOW_LEVEL_BROADCAST and getattr(first, f.name) != getattr(base, f.name):
            raise ConfigError(
                f.name, getattr(first, f.name), f"the preset's value: a group run overrides only {', '.join(LOW_LEVEL_BROADCAST)}"
            )
    return validate(LowLevelGroupConfig(tuple(shared_low_level(preset, a, first) for a in agents)))


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--agents", nargs="+", required=True, choices=BODIES)
        p.add_argument("--continue-from", nargs="*", default=[], metavar="AGENT=DIR", help="saved controllers to start bodies from")
        p.add_argument("--paper-budget", action="store_true", help="each body's budget the paper's env steps for it")

    run, first, ns = parse(argv, "low_level_group.py", lambda ns: low_level_preset(ns.preset, ns.agents[0]), add)
    group = group_config(run.preset, ns.agents, first)
    if ns.paper_budget:
        group = LowLevelGroupConfig(tuple(paper_budget(c) for c in group.bodies))
    sources = dict(item.split("=", 1) for item in ns.continue_from if "=" in item)
    if len(sources) != len(ns.continue_from) or set(sources) - set(ns.agents):
        raise ConfigError("continue_from", ns.continue_from, f"AGENT=DIR items with AGENT one of --agents {ns.agents}")
    return train(group, Path(run.out), run.seed, run.resume, run.max_wall_s, sources)


def split_metrics(out: Path, agent: str) -> None:
    """``out/<agent>/metrics.jsonl``: the body's own lines of the group's log, unprefixed."""
    prefix = f"{agent}/"
    lines = []
    for line in (out / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        own = {k[len(prefix) :]: v for k, v in row.items() if k.startswith(prefix)}
        lines.append(json.dumps({"step": row["step"], "wall_s": row["wall_s"], **own}))
    (out / agent).mkdir(parents=True, exist_ok=True)
    (out / agent / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def train(
    group: LowLevelGroupConfig, out: Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
    continue_dirs: dict[str, str] | None = None,
) -> dict:  # fmt: skip
    """The whole program for a group config (``main`` parses the command line into it);
    ``continue_dirs``: ``{agent: saved controller}`` to start those bodies from."""
    return run(group, out, seed, resume, max_wall_s, continue_dirs)[0]


def continue_body(prog: GroupProgram, cfg: LowLevelConfig, state: GroupState, b: int, directory: Path, record: dict) -> GroupState:
    """``state`` with body ``b`` going on from the saved controller in ``directory`` (its
    ``record``), as :func:`low_level_train.continue_from` does for a body trained alone."""
    agent = load_controller(directory, cfg, prog.obs_sizes[b], prog.act_sizes[b], CONTINUE_MAY_DIFFER)
    env_state, episodes = continued_env(cfg, state.env_state[b], record)
    env_states = tuple(env_state if i == b else s for i, s in enumerate(state.env_state))
    return pad(prog, state, b, agent)._replace(env_state=env_states, env_steps=state.env_steps.at[b].add(int(record["env_steps"])),
                                               episodes=state.episodes.at[b].add(episodes))  # fmt: skip


def run(
    group: LowLevelGroupConfig, out: Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
    continue_dirs: dict[str, str] | None = None,
) -> tuple[dict, GroupState, GroupProgram]:  # fmt: skip
    """:func:`train`, also returning the final padded state and the program (for tests)."""
    cfgs = group.bodies
    names = [c.env.name for c in cfgs]
    first = cfgs[0]
    sources = {}
    for name, source in (continue_dirs or {}).items():
        directory, record = controller_record(source)
        check_continuation(directory, record, cfgs[names.index(name)])  # refused before anything is written
        sources[name] = (directory, record)
    rd = RunDir(out, group, resume=resume)
    hp = SACHParams.default()
    prog = make_low_level_group(group)
    state = jax.jit(prog.init)(jax.random.PRNGKey(seed), hp, prog.budget)  # budgets as data: one program for any
    chunk = jax.jit(prog.run_chunk, static_argnums=2)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, to_dict(group), resume)
    if start == 0:
        for name, (directory, record) in sources.items():
            b = names.index(name)
            state = continue_body(prog, cfgs[b], state, b, directory, record)
            record_continuation(out / name, directory, record, cfgs[b])

    def epochs(st) -> np.ndarray:
        return np.asarray(prog.epochs(st))

    def chunk_fn(st, c):
        st, m = chunk(st, hp, first.chunk_steps)
        ep, steps, grads = epochs(st), np.asarray(st.env_steps), np.asarray(st.agent.grad_steps)
        row = {"env_steps": int(steps.sum())}
        for b, name in enumerate(names):
            row.update({f"{name}/env_steps": int(steps[b]), f"{name}/grad_steps": int(grads[b]), f"{name}/epoch": int(ep[b]),
                        f"{name}/episodes": int(st.episodes[b]), **{f"{name}/{k}": float(v[b]) for k, v in m.items()}})  # fmt: skip
        return st, row

    def over(st) -> bool:
        return bool(np.all(np.asarray(prog.done(st))))

    if not over(state):
        state, _ = run_chunks(
            state, chunk_fn, n_chunks=max(max_chunks(c) for c in cfgs), start=start // first.chunk_steps, steps_per_chunk=first.chunk_steps,
            rd=rd, ck=ck, config=to_dict(group), wall_s=wall_s, max_wall_s=max_wall_s, checkpoint_every=first.checkpoint_every,
            desc=f"low-level {'+'.join(names)}", finite_keys=tuple(f"{n}/critic_loss" for n in names),
            extra=lambda st: {"env_steps": [int(x) for x in st.env_steps], "epochs": [int(x) for x in epochs(st)]},
            stop=over,
        )  # fmt: skip
    rd.close()
    ep = epochs(state)
    results = {}
    for b, (name, cfg) in enumerate(zip(names, cfgs, strict=True)):
        split_metrics(out, name)
        result = {"agent": name, **outcome(cfg, int(ep[b]), int(state.env_steps[b])), "trained_in_group": names}
        if (origin := continuation(out / name)) is not None:
            result["continued_from"] = origin
        results[name] = finish(prog.bodies[b], cfg, unpad(prog, state, b), out / name, result)
    return {"finished": all(r["finished"] for r in results.values()), "bodies": results}, state, prog


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
