"""Several bodies' SMAI controllers trained side by side as one jitted program, as
``experiments/low_level_group.py`` runs it (:mod:`remap_jax.low_level_group`): the group's
config from the command line's, continuation of members from saved controllers, the chunks,
exports, each member's folder as a body trained alone writes one, and with several seeds the
member kept per body on validation commands."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from remap_jax.checkpoint import Checkpointer
from remap_jax.config import (
    CONTINUE_MAY_DIFFER,
    LOW_LEVEL_BROADCAST,
    ConfigError,
    LowLevelConfig,
    LowLevelGroupConfig,
    low_level_preset,
    shared_low_level,
    to_dict,
    validate,
)
from remap_jax.hparams import SACHParams
from remap_jax.low_level import (
    CONTROLLER,
    TEST_COMMANDS,
    VALIDATION_COMMANDS,
    controller_record,
    eval_config,
    evaluate_on_commands,
    load_controller,
    make_low_level_eval,
    save_controller,
)
from remap_jax.low_level_group import GroupProgram, GroupState, make_low_level_group, member_hparams, member_names, pad, unpad
from remap_jax.report import json_ready, write_json
from remap_jax.runs.driver import check_continuation, continuation, record_continuation, resume_state, run_chunks
from remap_jax.runs.low_level_train import continued_env, finish, max_chunks, outcome
from remap_jax.runs.runlog import RunDir
from remap_jax.sac.agent import AgentState


def group_config(preset: str, agents: Sequence[str], first, seeds: int = 1) -> LowLevelGroupConfig:
    """The bodies' presets with ``first``'s (the first agent's config after the overrides)
    shared fields; an override of any other field is refused by name."""
    base = low_level_preset(preset, agents[0])
    for f in dataclasses.fields(base):
        if f.name not in LOW_LEVEL_BROADCAST and getattr(first, f.name) != getattr(base, f.name):
            raise ConfigError(
                f.name, getattr(first, f.name), f"the preset's value: a group run overrides only {', '.join(LOW_LEVEL_BROADCAST)}"
            )
    return validate(LowLevelGroupConfig(tuple(shared_low_level(preset, a, first) for a in agents), seeds))


def continue_sources(items: Sequence[str], agents: Sequence[str], seeds: int) -> dict[str, str]:
    """``{member: saved controller}`` from ``--continue-from`` items: ``NAME=DIR`` (``NAME`` a
    member, or with one seed the body's name) or ``DIR``, a group's run dir, whose every member
    folder with a controller is taken."""
    names = member_names(agents, seeds)
    out: dict[str, str] = {}
    for item in items:
        name, sep, directory = item.partition("=")
        if sep:
            if name not in names:
                raise ConfigError("continue_from", item, f"NAME=DIR with NAME one of the members {list(names)}, or a group's run dir")
            out[name] = directory
            continue
        found = {m: str(Path(item) / m) for m in names if (Path(item) / m / CONTROLLER.folder).exists()}
        if not found:
            raise ConfigError(
                "continue_from", item, f"NAME=DIR items, or a group's run dir holding <member>/{CONTROLLER.folder}/ for {list(names)}"
            )
        out.update(found)
    return out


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
    continue_dirs: dict[str, str] | None = None, export_every: int = 0, selection: tuple[int, int] = (400, 10),
    resume_step: int | None = None, hparams: SACHParams | None = None,
) -> dict:  # fmt: skip
    """The whole run of a group config into ``out`` (``low_level_group.py`` parses its command line into it);
    ``continue_dirs``: ``{member: saved controller}`` to start those members from;
    ``selection``: the validation episodes' ``(steps, episodes per command)``; ``resume_step``:
    ``--resume-step``; ``hparams``: the members' SAC hyperparameters
    (:func:`~remap_jax.low_level_group.member_hparams`; the defaults when ``None``)."""
    return run(group, out, seed, resume, max_wall_s, continue_dirs, export_every, selection, resume_step, hparams)[0]


def hparams_record(hp: SACHParams, names: Sequence[str]) -> dict[str, dict[str, float]]:
    """``{member: {name: value}}`` of per-member hyperparameters (``hparams.json``)."""
    return {n: {f.name: float(np.asarray(getattr(hp, f.name))[m]) for f in dataclasses.fields(hp)} for m, n in enumerate(names)}


def check_hparams(out: Path, record: dict, resume: bool) -> None:
    """On ``--resume`` the members' hyperparameters must be those the run started with
    (``out/hparams.json``): a :class:`ConfigError` naming the first that differs, before anything
    is compiled or written."""
    saved = out / "hparams.json"
    if not (resume and saved.exists()):
        return
    before = json.loads(saved.read_text())
    for member, values in record.items():
        for name, v in values.items():
            was = before.get(member, {}).get(name)
            if was is None or not np.isclose(was, v, rtol=1e-6):
                raise ConfigError(
                    "hp", f"{member}: {name}={v:g}", f"the run's own {name}={was} ({saved}): --resume with the same --hp/--seed-hp"
                )


def continue_body(prog: GroupProgram, cfg: LowLevelConfig, state: GroupState, m: int, directory: Path, record: dict) -> GroupState:
    """``state`` with member ``m`` going on from the saved controller in ``directory`` (its
    ``record``), as :func:`remap_jax.runs.low_level_train.continue_from` does for a body trained alone."""
    b, k = divmod(m, prog.seeds)
    agent = load_controller(directory, cfg, prog.obs_sizes[b], prog.act_sizes[b], CONTINUE_MAY_DIFFER)
    own = jax.tree_util.tree_map(lambda x: x[k], state.env_state[b])
    own, episodes = continued_env(cfg, own, record)
    env_state = jax.tree_util.tree_map(lambda full, x: full.at[k].set(x), state.env_state[b], own)
    env_states = tuple(env_state if i == b else s for i, s in enumerate(state.env_state))
    return pad(prog, state, m, agent)._replace(env_state=env_states, env_steps=state.env_steps.at[m].add(int(record["env_steps"])),
                                               episodes=state.episodes.at[m].add(episodes))  # fmt: skip


def score_candidates(
    candidates: dict[str, tuple[LowLevelConfig, AgentState]], seed: int, steps: int = 400, per: int = 10
) -> tuple[str, dict, dict]:
    """``(best, reports, test)``: every candidate controller's
    :func:`~remap_jax.low_level.command_report` on the validation commands (``per`` episodes of
    ``steps`` steps each, on a program of its own config), the name of the one with the lowest
    score, and that one's report on the test commands (each held, and under ``switching`` the
    commands cycling every ``steps // 4`` steps).  Candidates of one config share one compiled
    rollout for all three; the keys are fixed by ``seed``, so scores of one body's controllers
    from different runs compare."""
    n_envs = max(len(VALIDATION_COMMANDS), len(TEST_COMMANDS)) * per
    programs: dict[str, object] = {}

    def program(cfg: LowLevelConfig):  # one per evaluation config
        key = json.dumps(json_ready(to_dict(eval_config(cfg, n_envs, steps))), sort_keys=True)
        if key not in programs:
            programs[key] = make_low_level_eval(cfg, n_envs, steps)
        return programs[key]

    validation = _padded(VALIDATION_COMMANDS, n_envs, per)
    reports = {name: evaluate_on_commands(program(cfg), agent, validation, steps, per, key=jax.random.PRNGKey(seed + 101))[0]
               for name, (cfg, agent) in candidates.items()}  # fmt: skip
    best = min(reports, key=lambda n: reports[n]["score"])
    cfg, kept = candidates[best]
    ev = program(cfg)
    test, _ = evaluate_on_commands(ev, kept, TEST_COMMANDS, steps, per, key=jax.random.PRNGKey(seed + 202))
    switching, _ = evaluate_on_commands(ev, kept, TEST_COMMANDS, steps, per, max(steps // 4, 1), jax.random.PRNGKey(seed + 303))
    test["switching"] = switching
    return best, reports, test


def write_selection(
    dest: Path, source: Path, best: str, reports: dict, test: dict, hparams: dict, into: str = "", extra: dict | None = None
) -> None:
    """``dest`` becomes a copy of the kept candidate's folder ``source`` (under ``dest/into``
    when given) with ``selection.json`` (every candidate's validation report and
    hyperparameters, and ``extra``) and ``test_commands.json``; built aside and moved in place
    at the end, so a stop halfway leaves the previous ``dest`` whole."""
    tmp = dest.parent / f".{dest.name}.selecting"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp / into)
    selection = {"kept": best, "by": "score on the validation commands", "validation": reports, "hparams": hparams, **(extra or {})}
    write_json(tmp / "selection.json", selection)
    write_json(tmp / "test_commands.json", {"member": best, **test})
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)


def select_members(
    prog: GroupProgram, group: LowLevelGroupConfig, state: GroupState, out: Path, seed: int, steps: int = 400, per: int = 10
) -> dict:
    """Each body's member with the best :func:`score_candidates` score, copied to
    ``out/<agent>/`` with ``selection.json`` and its ``test_commands.json``
    (:func:`write_selection`; the previous selection, derived from the members' folders, is
    replaced)."""
    names = member_names([c.env.name for c in group.bodies], prog.seeds)
    chosen = {}
    for b, cfg in enumerate(group.bodies):
        agent = cfg.env.name
        members = [names[b * prog.seeds + k] for k in range(prog.seeds)]
        best, reports, test = score_candidates({n: (cfg, unpad(prog, state, names.index(n))) for n in members}, seed, steps, per)
        hps = {n: json.loads((out / n / "hparams.json").read_text()) for n in members if (out / n / "hparams.json").exists()}
        write_selection(out / agent, out / best, best, reports, test, hps)
        chosen[agent] = {"kept": best, "validation_score": reports[best]["score"], "test": test}
    return chosen


def _padded(commands, n_envs: int, per: int):
    """``commands`` repeated to fill ``n_envs // per`` slots, so that every command set runs
    with the same number of envs (one compiled rollout); a repeat is reported once (the
    report is keyed by command)."""
    slots = n_envs // per
    return tuple(commands[i % len(commands)] for i in range(slots))


def run(
    group: LowLevelGroupConfig, out: Path, seed: int = 0, resume: bool = False, max_wall_s: float | None = None,
    continue_dirs: dict[str, str] | None = None, export_every: int = 0, selection: tuple[int, int] = (400, 10),
    resume_step: int | None = None, hparams: SACHParams | None = None,
) -> tuple[dict, GroupState, GroupProgram]:  # fmt: skip
    """:func:`train`, also returning the final padded state and the program (for tests)."""
    cfgs = group.bodies
    agents = [c.env.name for c in cfgs]
    names = member_names(agents, group.seeds)
    member_cfg = [c for c in cfgs for _ in range(group.seeds)]
    first = cfgs[0]
    sources = {}
    for name, source in (continue_dirs or {}).items():
        directory, record = controller_record(source)
        check_continuation(directory, record, member_cfg[names.index(name)])  # refused before anything is written
        sources[name] = (directory, record)
    hp = member_hparams(len(cfgs), group.seeds) if hparams is None else hparams
    hp_record = hparams_record(hp, names)
    check_hparams(out, hp_record, resume)
    rd = RunDir(out, group, resume=resume)
    write_json(out / "hparams.json", hp_record)
    for name in names:
        write_json(out / name / "hparams.json", hp_record[name])
    prog = make_low_level_group(group)
    state = jax.jit(prog.init)(jax.random.PRNGKey(seed), hp, prog.budget)  # budgets as data: one program for any
    chunk = jax.jit(prog.run_chunk, static_argnums=2)
    ck = Checkpointer(out / "checkpoints")
    state, start, wall_s = resume_state(ck, state, to_dict(group), resume, resume_step)
    if start == 0:
        for name, (directory, record) in sources.items():
            m = names.index(name)
            state = continue_body(prog, member_cfg[m], state, m, directory, record)
            record_continuation(out / name, directory, record, member_cfg[m])

    def epochs(st) -> np.ndarray:
        return np.asarray(prog.epochs(st))

    def export(st) -> None:
        ep, steps = epochs(st), np.asarray(st.env_steps)
        for m, name in enumerate(names):
            b = m // group.seeds
            save_controller(out / name / CONTROLLER.folder, member_cfg[m], unpad(prog, st, m), env_steps=int(steps[m]), epochs=int(ep[m]),
                            obs_size=prog.obs_sizes[b], act_size=prog.act_sizes[b])  # fmt: skip

    def chunk_fn(st, c):
        st, m = chunk(st, hp, first.chunk_steps)
        ep, steps, grads = epochs(st), np.asarray(st.env_steps), np.asarray(st.agent.grad_steps)
        row = {"env_steps": int(steps.sum())}
        for i, name in enumerate(names):
            row.update({f"{name}/env_steps": int(steps[i]), f"{name}/grad_steps": int(grads[i]), f"{name}/epoch": int(ep[i]),
                        f"{name}/episodes": int(st.episodes[i]), **{f"{name}/{k}": float(v[i]) for k, v in m.items()}})  # fmt: skip
        return st, row

    def after(st, c) -> None:  # exports once the chunk's losses are known finite
        if export_every and (c + 1) % export_every == 0:
            export(st)

    def over(st) -> bool:
        return bool(np.all(np.asarray(prog.done(st))))

    if not over(state):
        first_chunk, steps_now = start // first.chunk_steps, np.asarray(state.env_steps)
        n_chunks = max(max_chunks(c, int(steps_now[m]), first_chunk) for m, c in enumerate(member_cfg))
        state, _ = run_chunks(
            state, chunk_fn, n_chunks=n_chunks, start=first_chunk, steps_per_chunk=first.chunk_steps,
            rd=rd, ck=ck, config=to_dict(group), wall_s=wall_s, max_wall_s=max_wall_s, checkpoint_every=first.checkpoint_every,
            desc=f"low-level {'+'.join(names)}", finite_keys=tuple(f"{n}/critic_loss" for n in names),
            extra=lambda st: {"env_steps": [int(x) for x in st.env_steps], "epochs": [int(x) for x in epochs(st)]},
            stop=over, after=after,
        )  # fmt: skip
    rd.close()
    ep = epochs(state)
    results = {}
    for m, name in enumerate(names):
        b, cfg = m // group.seeds, member_cfg[m]
        split_metrics(out, name)
        result = {"agent": agents[b], "member": name, **outcome(cfg, int(ep[m]), int(state.env_steps[m])), "trained_in_group": list(names)}
        if (origin := continuation(out / name)) is not None:
            result["continued_from"] = origin
        # with several seeds the members are scored on command sets by select_members instead
        results[name] = finish(prog.bodies[b], cfg, unpad(prog, state, m), out / name, result, evaluate=group.seeds == 1)
    summary = {"finished": all(r["finished"] for r in results.values()), "bodies": results}
    if group.seeds > 1:
        summary["selected"] = select_members(prog, group, state, out, seed, *selection)
    return summary, state, prog
