"""The topic contract (aac_ros.topics) is the one the nodes, the recorder and the docs use."""
from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

from aac_ros import topics

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("page, qos", [("docs/nodes.md", True), ("README.md", False)])
def test_docs_topic_table_is_the_contract(page, qos):
    table = topics.markdown_table(qos=qos)
    assert table in (ROOT / page).read_text(), (
        f"{page}'s topic table differs from aac_ros.topics; it should read:\n{table}")


@pytest.mark.parametrize("topic", topics.TOPICS, ids=lambda t: t.name)
def test_every_contract_type_exists(topic):
    package, kind, name = topic.type.split("/")
    assert kind == "msg"
    module = importlib.import_module(f"{package}.msg")
    assert hasattr(module, name), f"{topic.name}: no message type {topic.type}"


def test_stack_and_recorded_topics_are_in_the_contract():
    names = {t.name for t in topics.TOPICS}
    assert len(names) == len(topics.TOPICS), "a topic listed twice"
    assert set(topics.STACK_TOPICS) <= names and set(topics.RECORDED) <= names
    from aac_ros.nodes.recorder import CONTRACT_TOPICS

    assert list(CONTRACT_TOPICS) == list(topics.RECORDED)
    for name, (type_name, profile) in CONTRACT_TOPICS.items():
        qos = topics.BY_NAME[name].qos
        assert type_name == topics.BY_NAME[name].type
        assert (profile.depth, profile.reliability.name, profile.durability.name) == (
            qos.depth, "RELIABLE" if qos.reliable else "BEST_EFFORT",
            "TRANSIENT_LOCAL" if qos.transient_local else "VOLATILE")


def test_every_topic_parameter_defaults_to_a_contract_name():
    """Each node's ``*_topic`` parameter (docs/parameters.md, generated from the declarations
    and checked by test_paramdoc) names a topic of the contract."""
    names = {t.name for t in topics.TOPICS}
    rows = re.findall(r'^\| `(\w+_topic)` \| string \| `"([^"]*)"`',
                      (ROOT / "docs" / "parameters.md").read_text(), re.M)
    assert len(rows) >= 10
    for param, default in rows:
        assert default in names, f"{param} = {default!r} is not in aac_ros.topics"


def _codes(pattern: str) -> dict[str, set[str]]:
    """Reason-code string literals matched by ``pattern`` (group 1) per source file."""
    found: dict[str, set[str]] = {}
    for path in (ROOT / "aac_ros").rglob("*.py"):
        codes = set(re.findall(pattern, path.read_text()))
        if codes:
            found[str(path.relative_to(ROOT))] = codes
    return found


@pytest.mark.parametrize("pattern, catalogue", [
    (r'GoalRejected\(\s*"(\w+)"', topics.GOAL_REASONS + topics.STATE_REASONS
     + topics.HAND_REASONS),
    (r'_rejection\(\w+, "(\w+)"', topics.PLANNER_REASONS),
    (r'PolicyRejected\(\s*"(\w+)"', topics.POLICY_REASONS),
    (r'reason = (?:WARN|ERROR|reason or), "(\w+)"|reason = reason or "(\w+)"',
     topics.SIM_REASONS),
])
def test_every_reason_code_in_the_source_is_in_the_contract(pattern, catalogue):
    found = _codes(pattern)
    assert found, f"no code matched {pattern!r}: the test no longer sees the source"
    for path, codes in found.items():
        codes = {c for group in codes for c in (group if isinstance(group, tuple) else (group,))
                 if c}
        assert codes <= set(catalogue), f"{path}: {sorted(codes - set(catalogue))} not in topics"


def test_controller_faults_are_contract_constants():
    """Every fault the controller enters is named by a constant of the contract."""
    for code in topics.CONTROLLER_REASONS:
        assert getattr(topics, code.upper()) == code
    calls = []
    for rel in ("aac_ros/core/safety.py", "aac_ros/nodes/controller.py"):
        calls += re.findall(r"(?:_enter_fault|\.fail)\((?:topics\.)?(\w+),",
                            (ROOT / rel).read_text())
    calls = [c for c in calls if c not in ("self", "reason")]  # the definitions, fail()
    assert len(calls) >= 4, calls
    assert {getattr(topics, c) for c in calls} <= set(topics.CONTROLLER_REASONS), calls
