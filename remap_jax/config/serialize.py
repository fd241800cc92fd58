"""Configs to and from JSON: :func:`to_dict` for records and checkpoints, :func:`from_dict`
for reading them back (older saves, with fewer or renamed fields, load)."""

from __future__ import annotations

import dataclasses
from dataclasses import fields, is_dataclass
from typing import Any

from envs.config import ConfigError


def to_dict(cfg: Any) -> Any:
    """A JSON-ready view of a config (dataclasses to dicts, tuples to lists)."""
    if is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [to_dict(v) for v in cfg]
    if hasattr(cfg, "item") and getattr(cfg, "shape", None) == ():
        return cfg.item()
    return cfg


# fields renamed since configs were first saved: (class name, old name) -> new name
RENAMED_FIELDS: dict[tuple[str, str], str] = {}
# fields moved since from a nested config into a sibling: (old field, old name) -> (new field,
# new name), in a config that holds both fields.  The sharding settings left SACConfig for the
# stage's ParallelConfig (sac.num_devices, later sac.data_shards, and sac.shard_placement)
MOVED_FIELDS: dict[tuple[str, str], tuple[str, str]] = {
    ("sac", "num_devices"): ("parallel", "data_shards"),
    ("sac", "data_shards"): ("parallel", "data_shards"),
    ("sac", "shard_placement"): ("parallel", "placement"),
}


def from_dict(cls: type, data: dict, base: Any = None) -> Any:
    """The config of type ``cls`` that :func:`to_dict` turned into ``data`` (a saved
    ``config.json``); unknown keys are an error, missing keys keep the defaults (of ``base``,
    ``cls()`` unless given: a nested config's are its parent field's default, e.g. the meta
    stage's ``SACConfig(prefill_policy="initial")``), renamed keys (:data:`RENAMED_FIELDS`) are
    read under their new names and moved ones (:data:`MOVED_FIELDS`) in their new place."""
    base = cls() if base is None else base
    data = {RENAMED_FIELDS.get((cls.__name__, k), k): v for k, v in _moved(cls, data).items()}
    known = {f.name for f in fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{cls.__name__}.{sorted(unknown)[0]}", data[sorted(unknown)[0]], f"a field of {cls.__name__} {sorted(known)}")
    values = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        default, v = getattr(base, f.name), data[f.name]
        if is_dataclass(default):
            values[f.name] = from_dict(type(default), v, default)
        elif isinstance(default, tuple) or isinstance(v, list):  # JSON lists back to (hashable) tuples
            values[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        else:
            values[f.name] = v
    return dataclasses.replace(base, **values)


def _moved(cls: type, data: dict) -> dict:
    """``data`` (a saved ``cls``) with the keys of :data:`MOVED_FIELDS` that ``cls`` has both
    fields of under their new field (a value saved there already wins); ``data`` is left as it is."""
    known = {f.name for f in fields(cls)}
    out = dict(data)
    for (src, old), (dst, new) in MOVED_FIELDS.items():
        if {src, dst} <= known and isinstance(out.get(src), dict) and old in out[src]:
            out[src] = {k: v for k, v in out[src].items() if k != old}
            out[dst] = {new: data[src][old], **out.get(dst, {})}
    return out


def normalized(cls: type, data: dict) -> dict:
    """A saved config ``data`` as the current ``cls`` writes it: read through
    :func:`from_dict` (missing fields take their defaults, renamed ones their new names) and
    back through :func:`to_dict`, so saves from older versions compare field by field."""
    return to_dict(from_dict(cls, data))
