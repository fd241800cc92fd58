"""Orbax checkpoints of any training pytree, with its config and step.

A checkpoint is a step folder ``DIR/<step>/`` holding the pytree (``state``) and a JSON record
(``meta``: step, config, anything else the program wants back).  Orbax writes each one into a
temporary folder and renames it on success, so a checkpoint is either whole or absent; a save
never overwrites an existing step, and the oldest are dropped (``max_to_keep``) only after a
newer one was written whole.  A missing or unreadable checkpoint raises an error that names the
folder; nothing on disk is touched by a failed restore.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from remap_jax.config import ConfigError, normalized, to_dict
from remap_jax.errors import CheckpointCorruptError, CheckpointError, CheckpointNotFoundError, ConfigMismatchError
from remap_jax.report import json_ready, write_json


def fingerprint(directory: str | Path) -> str:
    """The sha256 of a saved module's folder: every file's path (relative, sorted) and bytes,
    orbax's unfinished temporary folders left out.  Two folders that hold the same module
    give the same value wherever they lie; a module trained on or replaced gives another."""
    root = Path(directory)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "orbax-checkpoint-tmp" not in str(p.relative_to(root))):
        h.update(str(f.relative_to(root).as_posix()).encode() + b"\0")
        h.update(f.read_bytes())
    return h.hexdigest()


def config_diff(saved: Any, now: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted field, saved value, current value)`` for every field where two JSON-ready
    configs differ (a field one of them lacks reads ``"<missing>"``)."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for k in sorted(set(saved) | set(now)):
            out += config_diff(saved.get(k, "<missing>"), now.get(k, "<missing>"), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if saved == now else [(prefix, saved, now)]


def diff_text(diffs: list[tuple[str, Any, Any]], most: int = 10, width: int = 60) -> str:
    """``field: saved a, now b; ...`` for the first ``most`` of :func:`config_diff`'s entries,
    each value cut at ``width`` characters."""

    def short(v: Any) -> str:
        r = repr(v)
        return r if len(r) <= width else r[: width - 3] + "..."

    text = "; ".join(f"{k}: saved {short(a)}, now {short(b)}" for k, a, b in diffs[:most])
    return text + (f"; and {len(diffs) - most} more" if len(diffs) > most else "")


def check_config(saved: dict, expect: dict, where: str, config_type: type | None = None, may_differ: tuple[str, ...] = ()) -> None:
    """Raise :class:`ConfigMismatchError` (naming ``where`` and up to ten differing fields)
    unless the ``saved`` config equals ``expect`` after JSON conversion.  With ``config_type``
    (a config dataclass) ``saved`` is read through :func:`remap_jax.config.normalized` first,
    so a save from before a field was added (it takes its default) or renamed still matches.
    Fields under the dotted names in ``may_differ`` are not compared."""
    if config_type is not None:
        try:
            saved = normalized(config_type, saved)
        except ConfigError as e:
            raise ConfigMismatchError(f"{where} was made with another config: {e}") from e
    diffs = [d for d in config_diff(json_ready(saved), json_ready(expect)) if not _within(d[0], may_differ)]
    if diffs:
        raise ConfigMismatchError(f"{where} was made with another config: {diff_text(diffs)}")


def _within(path: str, fields: tuple[str, ...]) -> bool:
    return any(path == f or path.startswith(f + ".") for f in fields)


def _like(restored: Any, target: Any) -> Any:
    """A restored leaf in the kind of the target's, so that a jitted program compiled for the
    target's kind serves the resumed state without compiling anew: zero-size leaves from the
    target; weakly typed scalars (e.g. brax's ``RunningStatisticsState.std_eps``, a Python
    float) weak again and leaves the target holds uncommitted to a device uncommitted again
    (orbax gives both back strongly typed and committed, which lowers to another program)."""
    if np.size(target) == 0:
        return target
    if isinstance(target, (bool, int, float)):
        return type(target)(np.asarray(restored).item())
    if getattr(target, "weak_type", False) and np.ndim(target) == 0:
        return jnp.asarray(np.asarray(restored).item())
    if isinstance(target, jax.Array) and not target.committed and isinstance(restored, jax.Array) and restored.committed:
        return jnp.asarray(np.asarray(restored))
    return restored


def _fill_empty(tree: Any) -> Any:
    """Zero-size leaves (e.g. MJX's actuator activations of a body without any) as one-element
    placeholders: orbax refuses to write empty arrays; they are restored from the target."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), np.asarray(x).dtype) if np.size(x) == 0 else x, tree)


class Checkpointer:
    """Saves and restores ``(state, meta)`` checkpoints in one folder."""

    def __init__(self, directory: str | Path, max_to_keep: int | None = 3):
        self.directory = Path(directory).absolute()
        self.directory.mkdir(parents=True, exist_ok=True)
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        )

    # ------------------------------------------------------------------ queries
    def steps(self) -> list[int]:
        self._mngr.reload()
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def set_aside_after(self, step: int) -> list[Path]:
        """Move the checkpoints newer than ``step`` out of the way (into
        ``<directory>_set_aside/<step>``, ``<step>.1``, ... if taken), so a run resumed from
        ``step`` writes its own newer steps; nothing is deleted.  Returns where they went."""
        moved = []
        for s in (s for s in self.steps() if s > step):
            dest = self.directory.with_name(self.directory.name + "_set_aside") / str(s)
            n = 0
            while dest.exists():
                n += 1
                dest = dest.with_name(f"{s}.{n}")
            dest.parent.mkdir(parents=True, exist_ok=True)
            (self.directory / str(s)).rename(dest)
            moved.append(dest)
        self._mngr.reload()
        return moved

    # ------------------------------------------------------------------ save / restore
    def save(self, step: int, state: Any, config: dict | None = None, **extra: Any) -> Path:
        """Write checkpoint ``step`` and wait until it is on disk; returns its folder."""
        step = int(step)
        if step in self.steps():
            raise CheckpointError(f"checkpoint step {step} already exists in {self.directory}; refusing to overwrite it")
        meta = json_ready({"step": step, "config": config or {}, **extra})
        self._mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_fill_empty(state)), meta=ocp.args.JsonSave(meta)))
        self._mngr.wait_until_finished()
        return self.directory / str(step)

    def meta(self, step: int | None = None) -> tuple[int, dict]:
        """``(step, meta)`` of checkpoint ``step`` (the newest by default), without its state."""
        steps = self.steps()
        if not steps:
            raise CheckpointNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:
            step = steps[-1]
        if step not in steps:
            raise CheckpointNotFoundError(f"no checkpoint step {step} in {self.directory} (have {steps})")
        try:
            return step, self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many types for unreadable files
            raise CheckpointCorruptError(
                f"checkpoint step {step} ({self.directory / str(step)}) is unreadable (its metadata; other steps: "
                f"{[s for s in steps if s != step]}, resume from one with --resume-step N): {type(e).__name__}: {str(e)[:400]}"
            ) from e

    def restore(
        self,
        target: Any,
        step: int | None = None,
        expect_config: dict | None = None,
        config_type: type | None = None,
        may_differ: tuple[str, ...] = (),
    ) -> tuple[Any, dict]:
        """Restore ``(state, meta)`` into the structure of ``target`` (newest step by default).

        ``expect_config``: if given, the saved config must equal it (after JSON conversion),
        else :class:`ConfigMismatchError` lists the differing fields.  With ``config_type`` (a
        config dataclass) the saved config is read through :func:`remap_jax.config.from_dict`
        first, so a module saved before a field was added (it takes its default) or renamed
        still loads.  Fields under the dotted names in ``may_differ`` are not compared.
        """
        step, meta = self.meta(step)
        steps = self.steps()
        where = self.directory / str(step)
        if expect_config is not None:
            check_config(meta.get("config", {}), expect_config, f"checkpoint {where}", config_type, may_differ)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _fill_empty(target))
        try:
            state = self._mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
        except Exception as e:
            raise CheckpointCorruptError(
                f"checkpoint step {step} ({where}) cannot be restored into the expected state (other steps: {[s for s in steps if s != step]}, "
                f"resume from one with --resume-step N): {type(e).__name__}: {str(e)[:400]}"
            ) from e
        state = jax.tree_util.tree_map(_like, state, target)
        bad = [
            jax.tree_util.keystr(p)
            for (p, a), b in zip(jax.tree_util.tree_leaves_with_path(state), jax.tree_util.tree_leaves(target), strict=True)
            if np.shape(a) != np.shape(b)
        ]
        if bad:
            raise CheckpointCorruptError(f"checkpoint {where} has leaves of other shapes than expected: {bad[:5]}")
        return state, meta

    def close(self) -> None:
        self._mngr.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class FrozenSpec(NamedTuple):
    """Where a kind of trained module lives in a run dir and what its errors call it: the meta
    module (:data:`remap_jax.meta.MODULE`) and a body's controller
    (:data:`remap_jax.low_level.CONTROLLER`) are saved, found and restored by one set of functions."""

    folder: str  # the module's folder in the run dir that saved it, e.g. "controller"
    record: str  # its JSON record (config and metadata), e.g. "controller.json"
    what: str  # its name in errors, e.g. "trained controller"


def save_frozen(directory: str | Path, spec: FrozenSpec, state: Any, config: Any, **meta: Any) -> Path:
    """A trained module as later stages load it: ``directory/params`` (orbax, a new step each
    save, the last two kept) and ``directory/<spec.record>`` (JSON: its config and ``meta``)."""
    d = Path(directory)
    with Checkpointer(d / "params", max_to_keep=2) as ck:
        ck.save((ck.latest_step() or 0) + 1, state, config=to_dict(config))
    return write_record(d, spec, config, **meta)


def write_record(directory: str | Path, spec: FrozenSpec, config: Any, **meta: Any) -> Path:
    """``directory/<spec.record>``: the module's config and ``meta`` as JSON, what
    :func:`read_record` reads (every saved form of a module writes it, the compact one too)."""
    d = Path(directory)
    write_json(d / spec.record, {"config": to_dict(config), **meta})
    return d


def read_record(directory: str | Path, spec: FrozenSpec) -> dict:
    """The JSON record that :func:`save_frozen` wrote in ``directory`` (its config and
    metadata); a clear error names the module when it is missing or unreadable."""
    record, what = spec.record, spec.what
    path = Path(directory) / record
    if not path.exists():
        raise CheckpointNotFoundError(f"no {what} in {directory} ({record} missing)")
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointCorruptError(f"{what} record {path} is unreadable: {type(e).__name__}: {e}") from e
    if not isinstance(out, dict) or "config" not in out:
        raise CheckpointCorruptError(f"{what} record {path} holds no config")
    return out


def find_record(directory: str | Path, spec: FrozenSpec) -> tuple[Path, dict]:
    """``(module folder, its record)``: ``directory`` itself when it holds the record, else its
    sub-folder ``spec.folder`` (``directory`` is then the run dir that saved the module there)."""
    d = Path(directory)
    for c in (d, d / spec.folder):
        if (c / spec.record).exists():
            return c, read_record(c, spec)
    raise CheckpointNotFoundError(f"no {spec.what} in {d} (looked for {spec.record} there and in {spec.folder}/)")


def restore_frozen(
    directory: str | Path, spec: FrozenSpec, make_template: Callable[[], Any], config: Any, may_differ: tuple[str, ...] = ()
) -> Any:
    """The state :func:`save_frozen` wrote for ``config`` (read through ``from_dict``, so older
    saves with fewer fields load; fields in ``may_differ`` are not compared) into
    ``make_template()``, which is only called once the record is there; a clear error names the
    module when it is not."""
    d = Path(directory)
    read_record(d, spec)
    with Checkpointer(d / "params") as ck:
        state, _ = ck.restore(make_template(), expect_config=to_dict(config), config_type=type(config), may_differ=may_differ)
    return state
