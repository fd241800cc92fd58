"""Deployment results side by side, beside the paper's HalfCheetah rows (ReMAP and the four
baselines of its per-step MSE figure and its cost figure).

    python experiments/compare.py --out runs/compare --eval "halfcheetah, authors=runs/deploy_authors/halfcheetah/task/eval.json" \\
        hopper=runs/deploy/hopper/task/eval.json
    python experiments/compare.py --out runs/compare_fast --from-dir docs/data/deploy_fast_controllers_cpu   # every eval.json below

``--eval NAME=PATH`` names a row by ``NAME`` (``PATH``: an ``eval.json`` or a deployment folder
``OUT/<agent>/<target_source>/``); ``--from-dir D`` adds every ``eval.json`` below ``D``, named by
its folder.  Writes ``OUT/compare.md`` (a table per body: the paper's rows, then each row with
its method, protocol, target source, seeds x episodes and env steps), ``OUT/compare.json`` (the same
numbers), ``OUT/mse_per_step.png`` (the goal and velocity tasks' per-step squared error of
every row, the paper's ReMAP mean and final marked) and ``OUT/mse_per_step_<body>.png`` (each
body's rows, ReMAP's and the baselines', against simulated seconds: each method on its own
decision clock, a stride or a baseline's ``record_every`` env steps).  An ``OUT`` that holds a comparison is
refused (choose another ``--out``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

# only the command line's modules here: --help answers before JAX and matplotlib load
from remap_jax.cli import main_guard, parse
from remap_jax.config import ConfigError
from remap_jax.errors import RunDirError


def main(argv: Sequence[str] | None = None) -> dict:
    def add(p):
        p.add_argument("--eval", nargs="*", default=[], metavar="NAME=PATH", help="a row: its name and eval.json (or its folder)")
        p.add_argument("--from-dir", nargs="*", default=[], metavar="DIR", help="every eval.json below DIR, named by its folder")

    run, _, ns = parse(argv, "compare.py", None, add)
    from remap_jax.runs.compare import compare, read_eval  # after the command line: matplotlib loads here

    rows: dict[str, dict] = {}
    for item in ns.eval:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError("eval", item, "NAME=PATH (a row's name, then its eval.json)")
        rows[name] = read_eval(path)
    for d in ns.from_dir:
        found = sorted(Path(d).rglob("eval.json"))
        if not found:
            raise ConfigError("from_dir", d, "a folder with eval.json files below it")
        rows |= {str(p.parent.relative_to(d)): read_eval(p) for p in found}
    if not rows:
        raise ConfigError("eval", [], "at least one row (--eval NAME=PATH or --from-dir DIR)")
    out = Path(run.out)
    if (out / "compare.json").exists():
        raise RunDirError(f"{out} already holds a comparison (compare.json); choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    record = compare(rows, out)
    print(f"compare.py: {len(rows)} rows, {len(record['bodies'])} bodies -> {out / 'compare.md'}")
    return record


if __name__ == "__main__":
    main_guard(main)
    sys.exit(0)
