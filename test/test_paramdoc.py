"""One source per parameter: the nodes' declarations make docs/parameters.md, and every
shipped ``config/<node>.yaml`` agrees with them.

The declarations are read back from real node objects (:mod:`aac_ros.paramdoc`). The YAML may
give a value other than the declared default only on a line that says so ("overrides the
default"); every declared parameter appears in the YAML (as a key, or commented out).
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
import yaml

from aac_ros.paramdoc import NODE_CLASSES, declared, markdown
from aac_ros.paths import config_path


@pytest.fixture(scope="module")
def tables():
    return {exe: declared(exe) for exe in NODE_CLASSES}


def _same(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("exe", [e for e in NODE_CLASSES if config_path(f"{e}.yaml").is_file()])
def test_config_yaml_follows_the_declarations(exe, tables):
    rows = {r["name"]: r for r in tables[exe]}
    text = config_path(f"{exe}.yaml").read_text()
    (key, node), = yaml.safe_load(text).items()
    assert key == f"/**/{exe}", "keyed for any namespace"
    params = node["ros__parameters"]
    lines = {m.group(1): m.group(0) for m in re.finditer(r"^\s*#?\s*(\w+):.*$", text, re.M)}
    for name, value in params.items():
        assert name in rows, f"{exe}.yaml sets {name}, which {exe} does not declare"
        if not _same(value, rows[name]["default"]):
            assert "overrides the default" in lines[name], (
                f"{exe}.yaml: {name} = {value!r}, declared default {rows[name]['default']!r}")
    missing = [n for n in rows if n not in lines]
    assert not missing, f"{exe}.yaml does not mention {missing}"


def test_parameters_doc_is_generated_from_the_declarations(tables):
    doc = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"
    assert doc.read_text() == markdown(tables), \
        "docs/parameters.md is stale: regenerate with `aac-ros params --markdown`"


def test_every_parameter_has_a_description_and_runtime_ones_are_marked(tables):
    for exe, rows in tables.items():
        names = [r["name"] for r in rows]
        assert len(names) == len(set(names)), f"{exe} declares a parameter twice"
        for r in rows:
            assert r["description"].strip(), (exe, r["name"])
    runtime = {r["name"] for r in tables["controller"] if r["runtime"]}
    assert runtime == {"effort_scale", "state_timeout"}


def test_params_command(python, ros_env):
    r = subprocess.run([python, "-m", "aac_ros.cli", "params", "controller"], env=ros_env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "controller.effort_scale (double) = 1.0  [run time]" in r.stdout
    bad = subprocess.run([python, "-m", "aac_ros.cli", "params", "gripper"], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown node" in bad.stderr and "Traceback" not in bad.stderr
