"""What a run writes for people and tools, with no JAX (the reporting programs import it before
any run): JSON written atomically, a run's ``metrics.jsonl`` read back, markdown tables, and the
sections of a markdown document that a program keeps up to date."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def json_ready(x: Any) -> Any:
    """A JSON-serialisable copy of ``x`` (arrays to lists, tuples to lists, keys to str)."""
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray) or hasattr(x, "__array__"):  # also a jax.Array
        return np.asarray(x).tolist()
    return x


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temporary file then rename), so a crash leaves the old file; the
    folder is created if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(json_ready(obj), indent=2, sort_keys=True))
    tmp.replace(path)


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` (none if it is missing)."""
    p = Path(path)
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []


DOCS = Path(__file__).resolve().parents[1] / "docs"  # the tracked docs the --docs flags write into
BENCHMARKS = DOCS / "benchmarks.md"  # the benchmark scripts' tables


def results_page(name: str) -> Path:
    """The study page ``docs/results/<name>.md`` (one page per study; the index is its README)."""
    return DOCS / "results" / f"{name}.md"


def update_markdown_section(path: str | Path, section: str, body: str, title: str | None = None) -> None:
    """Replace (or append) the block between ``<!-- BEGIN section -->`` and ``<!-- END section -->``."""
    path = Path(path)
    text = path.read_text() if path.exists() else (f"# {title}\n" if title else "")
    begin, end = f"<!-- BEGIN {section} -->", f"<!-- END {section} -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        pre, rest = text.split(begin, 1)
        _, post = rest.split(end, 1)
        text = pre + block + post
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def markdown_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """A markdown table of ``rows`` (missing and ``None`` values empty, counts with thousands
    separators, floats to 3 significant digits below 100)."""

    def fmt(v: Any) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
        if isinstance(v, int) and not isinstance(v, bool):
            return f"{v:,}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
