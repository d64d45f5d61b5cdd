"""The documentation runs as written: every Python block of README.md and docs/*.md is
executed, every ``dimctrl`` command line shown parses with the real parser (and the shipped
policies and scenarios it names exist), and every script in docs/examples runs."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys

import pytest

from tests.conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def _blocks(language: str) -> list[tuple[str, str]]:
    found = []
    for page in PAGES:
        for i, match in enumerate(BLOCK.finditer(page.read_text(encoding="utf-8"))):
            if match.group(1) == language:
                found.append((f"{page.relative_to(REPO)}#{i}", match.group(2)))
    return found


PLACEHOLDER = re.compile(r"\.\.\.|\[|\b[A-Z]+\b")  # ENV, NAME, S, [--env ENV], ...: not meant to run as written


def _command_lines() -> list[tuple[str, list[str]]]:
    """Every ``dimctrl ...`` invocation: in shell blocks (continuations joined, comments dropped)
    and in inline code spans of prose (unless written with placeholders)."""
    found = []
    for where, text in _blocks("bash"):
        for line in text.replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words and words[0] == "dimctrl":
                    found.append((where, words[1:]))
    for page in PAGES:
        prose = BLOCK.sub("", page.read_text(encoding="utf-8"))
        for match in re.finditer(r"`dimctrl ([^`]+)`", prose):
            words = shlex.split(" ".join(match.group(1).split()))
            if not PLACEHOLDER.search(match.group(1)) and not words[-1].startswith("--"):  # not a flag's name alone
                found.append((f"{page.relative_to(REPO)} (inline)", words))
    return found


def test_the_readme_is_short_and_has_examples():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) < 200
    assert _blocks("python") and _command_lines()
    for page in ("training", "models", "controller", "scenarios", "evaluation", "benchmarks"):
        assert f"(docs/{page}.md)" in readme, page


@pytest.mark.parametrize(("where", "code"), _blocks("python"), ids=[w for w, _ in _blocks("python")])
def test_python_examples_run_as_written(where, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not relying on the checkout as the working folder
    exec(compile(code, where, "exec"), {"__name__": "__docs__"})


@pytest.mark.parametrize(("where", "argv"), _command_lines(), ids=[" ".join(a[:2]) for _, a in _command_lines()])
def test_command_lines_parse_and_name_what_exists(where, argv):
    from dimctrl.artifacts import artifact_dir, read_metadata
    from dimctrl.cli import build_parser
    from dimctrl.imports import is_reference
    from dimctrl.resources import shipped_policies_dir
    from dimctrl.scenarios import get_scenario

    try:
        args = build_parser().parse_args(argv)  # an unknown flag or bad value exits here
    except SystemExit as exc:
        assert exc.code == 0 and "--help" in argv, f"{where}: dimctrl {' '.join(argv)} does not parse"
        return
    policy = getattr(args, "policy", None)
    sb3 = shipped_policies_dir() / f"{policy}.zip"
    if isinstance(policy, str) and not policy.startswith(("runs/", "models/")) and not is_reference(policy):
        assert sb3.is_file() or read_metadata(artifact_dir(policy))  # a shipped policy by name
    scenario = getattr(args, "scenario", None)
    if scenario and scenario != "nominal" and "{" not in scenario and not scenario.startswith("runs/"):
        get_scenario(scenario)


@pytest.mark.parametrize("script", sorted((REPO / "docs" / "examples").glob("*.py")), ids=lambda p: p.name)
def test_example_scripts_run(script, tmp_path):
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip()
