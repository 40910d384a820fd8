"""The commands in README.md and docs/*.md exist as written (a docs check).

Every ``aac-ros ...`` snippet names a real subcommand, and every ``--option`` it uses is in
that subcommand's ``--help``; every ``-p NAME:=`` given to ``aac-ros run NODE`` / ``ros2 run
aac_ros NODE`` is a parameter the node declares; every ``ros2 launch aac_ros aac.launch.py
ARG:=`` is an argument of the launch file.
"""
from __future__ import annotations

import re
import subprocess
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PLACEHOLDERS = {"EXE", "NODE", "CMD", "X"}


def _snippets(pattern: str) -> list[tuple[str, str]]:
    out = []
    for doc in DOCS:
        for line in doc.read_text().splitlines():
            for m in re.finditer(pattern, line):
                out.append((doc.name, m.group(0)))
    return out


def _commands() -> dict[str, str]:
    from aac_ros.cli import COMMANDS

    return COMMANDS


@lru_cache(maxsize=None)
def _help(python: str, env_key: tuple, sub: str) -> str:
    r = subprocess.run([python, "-m", "aac_ros.cli", *sub.split(), "--help"], env=dict(env_key),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (sub, r.stderr[-500:])
    return r.stdout + r.stderr


@lru_cache(maxsize=None)
def _declared(node: str) -> set[str]:
    from aac_ros.paramdoc import NODE_CLASSES, declared

    if node in NODE_CLASSES:
        return {r["name"] for r in declared(node)} | {"use_sim_time"}
    if node == "replay":
        from aac_ros.nodes.replay import PARAMETERS

        return set(PARAMETERS) | {"use_sim_time"}
    return set()


AAC = r"aac-ros [a-z][a-z-]*(?: [a-z][a-z_-]*)?[^`|\n]*"


def test_every_aac_ros_snippet_names_a_subcommand_and_its_options(python, ros_env):
    from aac_ros.cli import NODES

    commands = _commands()
    env_key = tuple(sorted(ros_env.items()))
    checked = 0
    for doc, snippet in _snippets(AAC):
        words = [w.rstrip("\\") for w in snippet.split()]
        if len(words) < 2 or words[1].endswith(":") or words[1] in ("up", "demo") and \
                len(words) > 2 and words[2] == "/":
            continue                                    # "aac-ros demo: ..." is output text
        sub = " ".join(words[1:3]) if " ".join(words[1:3]) in commands else words[1]
        if sub == "run":
            exe = words[2].strip("[]…") if len(words) > 2 else "EXE"
            assert exe in NODES or exe in PLACEHOLDERS, f"{doc}: {snippet!r}: no node {exe!r}"
            rest = " ".join(words[3:])
            if exe == "send_goal":
                opts = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", rest.split("--ros-args")[0]))
                help_text = _help(python, env_key, "run send_goal")
                for o in opts:
                    assert o in help_text, f"{doc}: {snippet!r}: send_goal has no {o}"
            params = re.findall(r"-p\s+\"?([a-z_]+):=", rest)
            if params and exe not in PLACEHOLDERS:
                unknown = set(params) - _declared(exe)
                assert not unknown, f"{doc}: {snippet!r}: {exe} declares no {sorted(unknown)}"
            checked += 1
            continue
        assert sub in commands, f"{doc}: {snippet!r}: no subcommand {sub!r}"
        opts = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", snippet))
        help_text = _help(python, env_key, sub)
        for o in opts - {"--help"}:
            assert o in help_text, f"{doc}: {snippet!r}: `aac-ros {sub}` has no {o}"
        checked += 1
    assert checked > 30


def test_ros2_run_and_launch_snippets_use_real_parameters_and_arguments():
    from test_launch import load_launch_module

    launch = load_launch_module()
    runs = _snippets(r"ros2 run aac_ros [a-z_]+[^`|\n]*")
    assert runs
    for doc, snippet in runs:
        exe = snippet.split()[3]
        params = re.findall(r"-p\s+\"?([a-z_]+):=", snippet)
        unknown = set(params) - _declared(exe) if params else set()
        assert not unknown, f"{doc}: {snippet!r}: {exe} declares no {sorted(unknown)}"
    launches = _snippets(r"ros2 launch aac_ros aac\.launch\.py[^`|\n#]*")
    assert launches
    for doc, snippet in launches:
        for arg in re.findall(r"([a-z_]+):=", snippet):
            assert arg in launch.ARGUMENTS, f"{doc}: {snippet!r}: no launch argument {arg!r}"


@pytest.mark.parametrize("doc", [d.name for d in DOCS])
def test_docs_link_only_to_files_that_exist(doc):
    path = next(d for d in DOCS if d.name == doc)
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        assert (path.parent / target).exists(), f"{doc}: broken link {target}"
