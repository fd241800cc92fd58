"""Command lines of the experiment files: ``--preset P --out DIR [overrides]`` (SPEC section 3).

``--preset`` picks a named config; any field of it can then be overridden with tyro's dotted
flags, e.g. ``--env.horizon 100`` or ``--sac.batch-size 512``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import tyro

from remap_jax.config import PRESETS, ConfigError, validate

C = TypeVar("C")


@dataclass(frozen=True)
class RunArgs:
    preset: str
    out: str
    resume: bool
    max_wall_s: float | None
    seed: int


def parse(
    argv: Sequence[str] | None,
    prog: str,
    default_config: Callable[[argparse.Namespace], C] | None,
    add_args: Callable[[argparse.ArgumentParser], None] | None = None,
    default_preset: str = "cpu",
) -> tuple[RunArgs, C | None, argparse.Namespace]:
    """Common flags, the program's own flags (``add_args``) and the config overrides.

    ``default_config(namespace)`` builds the preset's config (it may read program flags such as
    ``--agent``); the remaining arguments override its fields and the result is validated.
    """
    p = argparse.ArgumentParser(prog=prog, description=__doc__, allow_abbrev=False)
    p.add_argument("--preset", default=default_preset, choices=PRESETS)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--max-wall-s", type=float, default=None, help="stop (after a checkpoint) before this many seconds")
    p.add_argument("--seed", type=int, default=0)
    if add_args is not None:
        add_args(p)
    ns, rest = p.parse_known_args(argv)
    if ns.max_wall_s is not None and ns.max_wall_s <= 0:
        raise ConfigError("max_wall_s", ns.max_wall_s, "a number of seconds > 0")
    cfg = None
    if default_config is not None:
        base = default_config(ns)
        cfg = tyro.cli(type(base), default=base, args=list(rest), prog=f"{prog} [config overrides]") if rest else base
        validate(cfg)
    elif rest:
        p.error(f"unrecognized arguments: {' '.join(rest)}")
    run = RunArgs(preset=ns.preset, out=ns.out, resume=ns.resume, max_wall_s=ns.max_wall_s, seed=ns.seed)
    return run, cfg, ns


def main_guard(main: Callable[[Sequence[str] | None], Any]) -> None:
    """Run ``main`` and turn config errors into a one-line message and exit code 2."""
    import sys

    try:
        main(None)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
