"""Our SAC beside brax's own SAC (``brax.training.agents.sac``) on the same MJX env, the same
device, the same settings, in one process.

    python experiments/bench_sac.py --preset paper --out runs/bench_sac --envs halfcheetah hopper

For each env and each ``grad_updates_per_step`` both trainers run ``env_steps`` env steps with
128 envs, batch 512, (256, 256) networks, Adam 3e-4, gamma 0.99, tau 0.005, target entropy
``-0.5 |A|`` (brax's), observation normalisation on, brax's forward-running reward
(``EnvConfig.reward = "forward"``), ``evals`` deterministic evaluations of 128 episodes of
1000 steps.  Reported: steady-state env steps/s and gradient updates/s (evaluations and the
first, compiling epoch excluded, as brax's ``training/sps`` does), compile + prefill time,
and the evaluation return at equal env steps.  Our env keeps the x position in the observation
(goal tracking needs it); brax's drops it, as its default.

brax 0.14.2 calls ``jax.device_put_replicated``, which current jax has removed; this script
installs a drop-in (``jax.device_put`` of the stacked value onto a one-axis mesh, the
replacement jax's pmap migration guide gives) before brax is imported, and says so in its output.
Rows are written to ``OUT/bench_sac.json`` as each finishes; the table goes to
``docs/benchmarks.md``.  Each evaluation is ``(env steps, return, wall seconds since the
start)``; ``--target-return 3000`` adds each trainer's seconds to its first evaluation at that
return, compilation included, and ``--ours-recipe fast`` runs ours with the ``fast`` low-level
preset's SAC settings (its envs, batch and updates) beside brax's at the benchmark's:

    python experiments/bench_sac.py --preset paper --out runs/bench_fast --envs halfcheetah --ours-recipe fast --target-return 3000 --evals 20
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES, PLACEMENTS, PREFILL_POLICIES, STD_HEADS


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--envs", nargs="+", default=["halfcheetah"], choices=BODIES)
        p.add_argument("--updates", nargs="+", type=int, default=None, help="grad updates per env step (default: the preset's)")
        p.add_argument("--env-steps", type=int, default=None)
        p.add_argument("--evals", type=int, default=None, help="evaluations per run (default: the preset's)")
        p.add_argument("--no-brax", action="store_true", help="our trainer only")
        p.add_argument("--ours-recipe", default="bench", choices=("bench", "fast"),
                       help="our trainer's SAC: the benchmark's settings (brax's), or the fast low-level preset's (1024 envs, batch 4096, ...)")  # fmt: skip
        p.add_argument("--target-return", type=float, default=None,
                       help="also report each trainer's wall seconds (compilation included) to its first evaluation at this return")  # fmt: skip
        add_docs_flags(p, "docs/benchmarks.md")
        p.add_argument(
            "--docs-from",
            nargs="+",
            default=None,
            metavar="JSON",
            help="only write the docs table from saved rows: bench_sac.json files (lists) or docs/data "
            "files that keep them under 'rows', in this order; with --scaling, bench_sac_scaling.json files",
        )
        p.add_argument("--unroll", type=int, default=1, help="SACConfig.update_unroll for our trainer")
        p.add_argument("--flat-optimizer", action="store_true", help="SACConfig.flat_optimizer for our trainer")
        p.add_argument("--stacked-critics", action="store_true", help="SACConfig.stacked_critics for our trainer")
        p.add_argument(
            "--std-head", default="tanh_log_std", choices=STD_HEADS, help="SACConfig.std_head for our trainer (softplus: brax's)"
        )
        p.add_argument(
            "--prefill-policy",
            default="uniform",
            choices=PREFILL_POLICIES,
            help="SACConfig.prefill_policy for our trainer (initial: brax's)",
        )
        p.add_argument("--observe-x", action="store_true", help="ours with the x position in the observation (brax's envs: without)")
        p.add_argument("--placement", default="devices", choices=PLACEMENTS, help="--scaling shards on devices or vmapped on one")
        p.add_argument(
            "--scaling",
            nargs="+",
            type=int,
            default=None,
            metavar="N",
            help="ours only, data-parallel over N devices each (weak scaling); rows to bench_sac_scaling.json",
        )

    run, _, ns = parse(argv, "bench_sac.py", None, add)
    from remap_jax.runs.bench_sac import run as bench  # after the command line: JAX loads here

    return bench(run, ns)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
