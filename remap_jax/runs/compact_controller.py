"""A saved controller in its compact form, as ``experiments/compact_controller.py`` makes it
(:func:`remap_jax.low_level.save_compact_controller`)."""

from __future__ import annotations

from pathlib import Path

from remap_jax.config import ConfigError
from remap_jax.low_level import CONTROLLER, controller_record, load_saved_controller, save_compact_controller


def compact(low: str | Path, out: Path, no_critic: bool = False) -> Path:
    """Write the controller at ``low`` (a ``controller/`` or its run dir) into the new folder
    ``out`` in compact form, without its critics when ``no_critic``.  An ``out`` that holds a
    controller, and ``no_critic=False`` for an actor-only source, are refused before anything is
    written."""
    if (out / CONTROLLER.record).exists():
        raise ConfigError("out", str(out), f"a folder without a {CONTROLLER.record} (nothing saved is overwritten)")
    directory, record = controller_record(low)
    if record.get("with_critic", True) is False and not no_critic:
        raise ConfigError("no_critic", False, f"--no-critic: {directory} holds no critics to keep (an actor-only compact controller)")
    cfg, state = load_saved_controller(directory, record)
    meta = {k: v for k, v in record.items() if k not in ("config", "compact", "with_critic", "compacted_from")}
    save_compact_controller(out, cfg, state, with_critic=not no_critic, compacted_from=record.get("compacted_from", str(directory)), **meta)
    print(f"{directory} -> {out} ({sum(f.stat().st_size for f in out.iterdir()) / 1e6:.2f} MB)")
    return out
