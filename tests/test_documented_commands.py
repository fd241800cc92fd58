"""Every ``python experiments/X.py ...`` command that the README's and the guide's code blocks and
the experiment files' docstrings show parses: its flags exist and its config validates (nothing runs)."""

import ast
import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
COMMAND = re.compile(r"python experiments/(\w+)\.py\s+(.*)")


def _logical_lines(text: str) -> list[str]:
    """Lines with ``\\`` continuations joined (docstrings hold them as ``\\\\`` before parsing)."""
    return re.sub(r"\\\s*\n\s*", " ", text).splitlines()


def documented_commands() -> list[tuple[str, str, str]]:
    """``(where, script, arguments)`` of each documented command line."""
    sources = []
    for doc in ("README.md", "docs/guide.md"):
        text = (ROOT / doc).read_text()
        sources += [(doc, block) for block in re.findall(r"```bash\n(.*?)```", text, re.S)]
    for path in sorted((ROOT / "experiments").glob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        sources.append((f"experiments/{path.name}", doc))
    found = []
    for where, text in sources:
        for line in _logical_lines(text):
            m = COMMAND.search(line)
            if m:
                args = m.group(2).split("#")[0].replace("[", "").replace("]", "")
                found.append((where, m.group(1), args.strip()))
    return found


class _Parsed(Exception):
    pass


COMMANDS = documented_commands()


def test_the_docs_show_commands_of_every_experiment():
    shown = {script for _, script, _ in COMMANDS}
    assert shown == {p.stem for p in (ROOT / "experiments").glob("*.py")}, shown


@pytest.mark.parametrize(("where", "script", "args"), COMMANDS, ids=[f"{w}:{s}:{i}" for i, (w, s, _) in enumerate(COMMANDS)])
def test_documented_command_parses(where, script, args, monkeypatch):
    mod = importlib.import_module(script)
    real = mod.parse

    def parse_then_stop(*a, **kw):
        real(*a, **kw)
        raise _Parsed

    monkeypatch.setattr(mod, "parse", parse_then_stop)
    # a command for a machine with more devices (--parallel.data-shards 4) parses here too: the check
    # of the machine (remap_jax.parallel.check_devices) is what runs on the machine itself
    monkeypatch.setattr("remap_jax.parallel.check_devices", lambda cfg, prefix="": None)
    with pytest.raises(_Parsed):
        try:
            mod.main(shlex.split(args))
        except SystemExit as e:  # argparse / tyro reject the flags
            raise AssertionError(f"{where}: `python experiments/{script}.py {args}` does not parse") from e


DOC_WRITERS = {"bench_baselines": "", "bench_dpmm": "", "bench_envs": "", "bench_group": "", "bench_recipes": "", "bench_sac": "", "bench_sac_update": "",
               "utd_study": "--agent hopper", "deploy_protocols": "--agent hopper --meta m --low l"}  # fmt: skip


@pytest.mark.parametrize("script", sorted(DOC_WRITERS))
def test_scripts_write_the_tracked_docs_only_with_docs(script, monkeypatch):
    """Every script that can write a table into docs/ does so only when given ``--docs``
    (``--no-docs``, the default, still parses)."""
    mod = importlib.import_module(script)
    real, seen = mod.parse, []

    def parse_then_stop(*a, **kw):
        seen.append(real(*a, **kw)[2])
        raise _Parsed

    monkeypatch.setattr(mod, "parse", parse_then_stop)
    for extra, wanted in (("", False), ("--no-docs", False), ("--docs", True)):
        with pytest.raises(_Parsed):
            mod.main(shlex.split(f"--out o {DOC_WRITERS[script]} {extra}"))
        assert seen[-1].docs is wanted
