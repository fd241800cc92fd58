"""Train several bodies' SMAI controllers side by side as one jitted program (paper section
`lowlevelpretrain`, :mod:`remap_jax.low_level_group`).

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

``--seeds N`` trains ``N`` learners per body in the same program (the members are bodies x
seeds, named ``<agent>_s<k>``; each writes ``OUT/<agent>_s<k>/`` as above). Each body's member
kept is the one with the best score on validation commands
(:data:`remap_jax.low_level.VALIDATION_COMMANDS`, never the test ones): ``OUT/<agent>/`` is a copy
of it, with ``selection.json`` (every member's validation report) and ``test_commands.json``
(the kept member on :data:`remap_jax.low_level.TEST_COMMANDS`).

``--export-every K`` also saves every member's controller (``OUT/<member>/controller/``: actor,
critics, Adam moments, statistics, the curriculum's epoch and the counters; a few MB) every
``K`` chunks, so a run stopped from outside (a GPU lease that ends) can go on elsewhere with
``--continue-from OUT`` (every member found there; the replay is refilled from the current policy).

``--hp NAME=V ...`` sets SAC hyperparameters (``gamma``, ``lr_critic``, ...) for every member;
``--seed-hp NAME=V0,V1,...`` gives each body's seed ``k`` the ``k``-th value, a sweep in one
program (one value per seed), and the kept member is then the best setting on validation.
Each member's values are in ``OUT/<member>/hparams.json`` (all in ``OUT/hparams.json``;
``--resume`` refuses others):

    python experiments/low_level_group.py --agents hopper walker2d --preset fast --seeds 2 --seed-hp gamma=0.99,0.995 --out runs/gamma

``--continue-from AGENT=DIR ...`` starts those bodies from saved controllers (``DIR`` as for
``low_level_train.py --continue-from``: their actor, critics, Adam moments and statistics, the
curriculum at their epoch; the replay starts afresh), the others from scratch, when the run's
own checkpoints are gone (e.g. on the next lent machine):

    python experiments/low_level_group.py --agents halfcheetah ant --preset paper --out runs/low_group2 --continue-from halfcheetah=runs/low_group/halfcheetah ant=runs/low_group/ant
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import main_guard, parse, parse_grid, parse_hparams, print_summary
from remap_jax.config import BODIES, SAC_HP_NAMES, ConfigError, low_level_preset, paper_budget


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--agents", nargs="+", required=True, choices=BODIES)
        p.add_argument("--seeds", type=int, default=1, help="learners per body, trained in the same program")
        p.add_argument("--continue-from", nargs="*", default=[], metavar="NAME=DIR|DIR", help="saved controllers to start members from")
        p.add_argument("--paper-budget", action="store_true", help="each body's budget the paper's env steps for it")
        p.add_argument("--export-every", type=int, default=0, help="save every member's controller every K chunks (0: at the end)")
        p.add_argument("--eval-steps", type=int, default=400, help="steps of the validation and test command episodes")
        p.add_argument("--eval-episodes", type=int, default=10, help="episodes per validation and test command")
        p.add_argument(
            "--hp", nargs="*", default=[], metavar="NAME=V", help=f"SAC hyperparameters of every member, NAME one of {SAC_HP_NAMES}"
        )
        p.add_argument("--seed-hp", nargs="*", default=[], metavar="NAME=V0,V1,...",
                       help="one value per seed (as many as --seeds): each body's seed k trains with the k-th, a sweep in one program")  # fmt: skip

    run, first, ns = parse(argv, "low_level_group.py", lambda ns: low_level_preset(ns.preset, ns.agents[0]), add, checkpoints=True)
    if ns.export_every < 0:
        raise ConfigError("export_every", ns.export_every, "0 (at the end only) or a number of chunks > 0")
    for name in ("eval_steps", "eval_episodes"):
        if getattr(ns, name) <= 0:
            raise ConfigError(name, getattr(ns, name), "an integer > 0")
    shared, per_seed = parse_hparams(ns.hp, SAC_HP_NAMES), parse_grid(ns.seed_hp, SAC_HP_NAMES, "seed_hp")
    from remap_jax.low_level_group import member_hparams  # after the command line: JAX loads here
    from remap_jax.runs.low_level_group import continue_sources, group_config, train

    hp = member_hparams(len(ns.agents), ns.seeds, shared, per_seed)  # refused before anything is built
    group = group_config(run.preset, ns.agents, first, ns.seeds)
    if ns.paper_budget:
        group = dataclasses.replace(group, bodies=tuple(paper_budget(c) for c in group.bodies))
    sources = continue_sources(ns.continue_from, ns.agents, ns.seeds)
    result = train(group, Path(run.out), run.seed, run.resume, run.max_wall_s, sources, ns.export_every, (ns.eval_steps, ns.eval_episodes),
                   run.resume_step, hp)  # fmt: skip
    print_summary("low_level_group.py", result, run.out)
    return result


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
