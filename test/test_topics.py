"""The topic contract (aac_ros.topics) is the one the nodes, the recorder and the docs use."""
from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

from aac_ros import topics

ROOT = Path(__file__).resolve().parent.parent


def test_docs_topic_table_is_the_contract():
    text = (ROOT / "docs" / "nodes.md").read_text()
    assert topics.markdown_table() in text, (
        "docs/nodes.md's topic table differs from aac_ros.topics; it should read:\n"
        + topics.markdown_table())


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
