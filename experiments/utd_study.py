"""Update-to-data study of a low-level controller: one training run per (gradient updates per
vectorized step, batch size) setting and seed, everything else the same, compared at equal env
steps::

    python experiments/utd_study.py --agent halfcheetah --preset paper --out runs/utd \\
        --settings 1:256 4:256 16:256 4:1024 --seeds 0 1 --sac.num-envs 16 --sac.hidden 256 256 \\
        --sac.replay-size 200000 --epochs 6

Each ``U:B`` runs ``low_level_train.py`` with ``--sac.grad-updates-per-step U --sac.batch-size B``
on the config the preset and the remaining flags give, into ``OUT/u{U}_b{B}_s{seed}``; a run that
already finished there is read, not run again (a stopped one resumes); a run that diverges
(a non-finite critic loss) is listed as such and the others go on.  With ``N`` envs an
update-to-data ratio is ``U / N`` and the transitions sampled per env step ``U * B / N``.  The
table (training tracking error and reward averaged over three equal windows of env steps, the
fixed-command errors of ``eval_commands.json``, wall time, and the mean over seeds per setting)
goes to ``OUT/utd_study.json`` and, with ``--docs``, to ``docs/results/update-to-data-study-{agent}-{platform}.md``
(section ``utd_study_{agent}_{platform}``).  Settings are
shapes of the jitted program (static config), so they run one after another, not vmapped.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here (no JAX): --help answers before JAX loads
from remap_jax.cli import add_docs_flags, main_guard, parse
from remap_jax.config import BODIES, ConfigError, low_level_preset, validate


def parse_setting(text: str) -> tuple[int, int]:
    """``"U:B"`` -> ``(updates per vectorized step, batch size)``."""
    try:
        u, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise ConfigError("settings", text, "UPDATES:BATCH, two integers, e.g. 4:1024") from None
    if u < 1 or b < 1:
        raise ConfigError("settings", text, "UPDATES:BATCH with both >= 1")
    return u, b


def main(argv: Sequence[str] | None = None) -> list[dict]:
    def add(p):
        p.add_argument("--agent", required=True, choices=BODIES)
        p.add_argument("--settings", nargs="+", default=["1:256", "4:256", "16:256", "4:1024"], help="UPDATES:BATCH per run")
        p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
        add_docs_flags(p, "docs/results/update-to-data-study-<agent>-<platform>.md")

    run, base, ns = parse(argv, "utd_study.py", lambda ns: low_level_preset(ns.preset, ns.agent), add)
    settings = [parse_setting(s) for s in ns.settings]
    configs = {
        (u, b): dataclasses.replace(base, sac=dataclasses.replace(base.sac, grad_updates_per_step=u, batch_size=b)) for u, b in settings
    }
    for c in configs.values():  # every setting is checked before the first run
        validate(c)
    from remap_jax.runs.utd_study import study  # after the command line: JAX loads here

    return study(configs, ns.seeds, Path(run.out), run.max_wall_s, run.preset, ns.docs)


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
