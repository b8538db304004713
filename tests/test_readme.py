"""The README tells the truth: its results block is what benchmarks/readme_results.py renders
from the committed measurements, and every link points at a file in the repository."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("readme_results", ROOT / "benchmarks" / "readme_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_results_block_is_the_scripts_output():
    mod = _script()
    doc = json.loads(mod.DATA.read_text())
    assert mod.readme_block((ROOT / "README.md").read_text()) == mod.render(doc)


def test_links_point_into_the_repository():
    text = (ROOT / "README.md").read_text()
    assert "shared/" not in text and "DESIGN.md" not in text
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        assert (ROOT / target).exists(), target


def test_no_placeholder_left():
    text = (ROOT / "README.md").read_text()
    assert not re.search(r"\b[A-Z]+_(TIMES|TIME|SECTION|NOTES)\b", text)


# ---------------------------------------------------------------------------- the CLI's truth
def _click_tree():
    import typer.main

    from emtmpc.cli import app

    return typer.main.get_command(app)


def _leaves(cmd=None, path=()):
    cmd = cmd or _click_tree()
    subs = getattr(cmd, "commands", None)
    if subs:
        for name, sub in subs.items():
            yield from _leaves(sub, (*path, name))
    else:
        yield path, {o for p in cmd.params for o in getattr(p, "opts", [])}


def test_every_command_takes_json_as_the_readme_says():
    text = (ROOT / "README.md").read_text()
    assert "Every command takes `--json`" in text
    # the one exception the README names: hil vm passes another command's output through
    assert "(but `emt hil vm`, which runs" in text
    missing = [" ".join(path) for path, opts in _leaves() if "--json" not in opts]
    assert missing == ["hil vm"]


def test_usage_table_options_exist():
    """Every option the README's command table shows exists on that command."""
    leaves = dict(_leaves())
    text = (ROOT / "README.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| `emt ")]
    assert len(rows) >= 10
    for row in rows:
        for usage in re.findall(r"`(emt [^`]+)`", row.split("|")[1]):
            words = usage.split()[1:]
            head = []
            for w in words:
                if w.startswith(("-", "[", "\"")) or w.isupper() or not re.match(r"[a-z]", w):
                    break
                head.append(w)
            # "run\|plant\|..." names alternatives of the last word
            alternatives = [(*tuple(head[:-1]), alt) for alt in head[-1].split("\\|")] if head else []
            cmds = [p for p in leaves if any(p[:len(a)] == a for a in alternatives)]
            assert cmds, usage
            for opt in re.findall(r"(--[a-z][a-z0-9-]*)", usage):
                assert any(opt in leaves[c] for c in cmds), (usage, opt)


def test_results_block_follows_the_cli():
    """The first results table is the CLI's default objective; its rows are the CLI's strategy
    names in the CLI's order; its headers are the CLI's."""
    from emtmpc.cli.compare import DEFAULT_STRATEGIES
    from emtmpc.sim.spec import RunSpec

    mod = _script()
    block = mod.readme_block((ROOT / "README.md").read_text())
    titles = re.findall(r"`emt compare --objective (\w+)`", block)
    assert titles[0] == RunSpec().objective == "paper"
    first = block.split("**", 3)[2]
    names = [line.split("|")[1].strip().rstrip(" \\*") for line in first.splitlines()
             if line.startswith("| ") and not line.startswith("| strategy")]
    assert names == [s for s in DEFAULT_STRATEGIES if s in names] and len(names) == len(DEFAULT_STRATEGIES)
    header = next(line for line in first.splitlines() if line.startswith("| strategy"))
    assert "V vs DP %" in header.split("|")[4]        # the objective's own measure, third figure
