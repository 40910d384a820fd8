"""``launch/aac.launch.py``: installed by setup.py, and the description it builds.

* setup.py's ``data_files`` install the launch file into ``share/aac_ros/launch`` (always runs).
* The node list the file derives from its arguments (its pure ``node_specs``; always runs).
* With ``launch`` / ``launch_ros`` importable (a ROS 2 machine): ``generate_launch_description``
  declares the arguments, and the Nodes it creates for given arguments have the right
  package, executables, names, parameter files and parameters; and the installed file, run by
  ``launch`` as ``ros2 launch aac_ros aac.launch.py`` does, gives a working stack: a goal sent
  to it is acknowledged and reached. Skipped otherwise (no ``launch`` on PyPI).
"""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from aac_ros.topics import DIAGNOSTICS

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "launch" / "aac.launch.py"


def load_launch_module():
    spec = importlib.util.spec_from_file_location("aac_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def data_files() -> dict[str, list[str]]:
    """setup.py's data_files, evaluated in the repository (glob patterns expanded)."""
    import os
    import setuptools

    captured: dict = {}
    old_setup, old_cwd = setuptools.setup, os.getcwd()
    setuptools.setup = lambda **kw: captured.update(kw)
    try:
        os.chdir(ROOT)
        code = compile((ROOT / "setup.py").read_text(), str(ROOT / "setup.py"), "exec")
        exec(code, {"__name__": "__main__", "__file__": str(ROOT / "setup.py")})  # noqa: S102
    finally:
        setuptools.setup = old_setup
        os.chdir(old_cwd)
    return {dest: list(files) for dest, files in captured["data_files"]}


def test_setup_installs_the_launch_file():
    files = data_files()
    assert "launch/aac.launch.py" in files.get("share/aac_ros/launch", []), files
    assert LAUNCH_FILE.is_file()
    ast.parse(LAUNCH_FILE.read_text())


def test_node_specs_follow_the_arguments(tmp_path):
    m = load_launch_module()
    for name in m.NODES:
        (tmp_path / f"{name}.yaml").write_text(f"{name}:\n  ros__parameters: {{}}\n")
    specs = m.node_specs({}, str(tmp_path))
    assert [s["executable"] for s in specs] == ["sim_arm", "controller", "planner"]
    by = {s["name"]: s["parameters"] for s in specs}
    assert by["sim_arm"] == [str(tmp_path / "sim_arm.yaml"), {"mode": "lockstep"}]
    assert by["controller"][1] == {"use_sim_time": True}
    assert by["planner"][1] == {"use_sim_time": True}

    specs = m.node_specs({"mode": "realtime", "record": "true", "bag_path": "b",
                          "urdf_path": "/x.urdf"}, str(tmp_path))
    by = {s["name"]: s["parameters"][-1] for s in specs}
    assert list(by) == ["sim_arm", "controller", "planner", "recorder"]
    assert by["sim_arm"] == {"mode": "realtime", "urdf_path": "/x.urdf"}
    assert by["planner"] == {"use_sim_time": False, "urdf_path": "/x.urdf"}
    assert by["recorder"] == {"use_sim_time": False, "bag_path": "b"}

    specs = m.node_specs({"nodes": "controller, planner", "use_sim_time": "false"},
                         str(tmp_path))
    assert [(s["name"], s["parameters"][-1]) for s in specs] == [
        ("controller", {"use_sim_time": False}), ("planner", {"use_sim_time": False})]
    assert all(s["namespace"] == "" and s["remappings"] == [] for s in specs)

    specs = m.node_specs({"namespace": "arm2", "record": "true"}, str(tmp_path))
    from aac_ros.topics import STACK_TOPICS

    for s in specs:
        assert s["namespace"] == "/arm2"
        assert dict(s["remappings"]) == {t: "/arm2" + t for t in STACK_TOPICS}
    assert specs[-1]["parameters"][-1]["topics"] == ["/arm2/.*", DIAGNOSTICS, "/rosout"]
    for bad in ({"mode": "fast"}, {"nodes": "sim_arm,gripper"}, {"use_sim_time": "maybe"},
                {"namespace": "9lives"}):
        with pytest.raises(ValueError) as exc:
            m.node_specs(bad, str(tmp_path))
        assert "\n" not in str(exc.value) and "launch argument" in str(exc.value)


def _have(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


@pytest.mark.skipif(not (_have("launch") and _have("launch_ros")),
                    reason="launch / launch_ros not importable (ROS 2 only, not on PyPI)")
def test_launch_description_loads_and_builds_the_nodes(monkeypatch, tmp_path):
    from launch import LaunchContext, LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch_ros.actions import Node

    m = load_launch_module()
    for name in m.NODES:
        (tmp_path / f"{name}.yaml").write_text(f"{name}:\n  ros__parameters: {{}}\n")
    monkeypatch.setattr(m, "_config_dir", lambda: str(tmp_path))
    ld = m.generate_launch_description()
    assert isinstance(ld, LaunchDescription)
    args = {a.name: a for a in ld.entities if isinstance(a, DeclareLaunchArgument)}
    assert set(args) == {"mode", "use_sim_time", "urdf_path", "record", "bag_path", "nodes",
                         "namespace"}
    opaque = [a for a in ld.entities if isinstance(a, OpaqueFunction)]
    assert len(opaque) == 1

    context = LaunchContext()
    context.launch_configurations.update({"mode": "realtime", "record": "true",
                                          "bag_path": str(tmp_path / "bag")})
    for name, arg in args.items():
        context.launch_configurations.setdefault(
            name, "".join(s.perform(context) for s in arg.default_value))
    nodes = opaque[0].execute(context)
    assert all(isinstance(n, Node) for n in nodes)
    assert [n.node_package for n in nodes] == ["aac_ros"] * 4
    assert [n.node_executable for n in nodes] == ["sim_arm", "controller", "planner",
                                                  "recorder"]
    for n in nodes:  # parameter files and overrides as node_specs says
        n._perform_substitutions(context)
    files = {n.node_executable: [p for p, is_file in n._Node__expanded_parameter_arguments
                                 if is_file] for n in nodes}
    assert files["sim_arm"][0] == str(tmp_path / "sim_arm.yaml")
    sim = effective_parameters(files["sim_arm"], "sim_arm")
    assert sim["mode"] == "realtime" and "use_sim_time" not in sim
    rec = effective_parameters(files["recorder"], "recorder")
    assert rec["bag_path"] == str(tmp_path / "bag") and rec["use_sim_time"] is False
    assert effective_parameters(files["planner"], "planner")["use_sim_time"] is False


def effective_parameters(param_files: list[str], node: str) -> dict:
    """The parameters a node gets from its --params-file list (later files win)."""
    import yaml

    out: dict = {}
    for path in param_files:
        data = yaml.safe_load(Path(path).read_text()) or {}
        for key in ("/**", f"/**/{node}", node, f"/{node}"):
            out.update((data.get(key) or {}).get("ros__parameters", {}))
    return out


LAUNCH_RUNNER = """
import sys
from launch import LaunchService
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource

service = LaunchService()
service.include_launch_description(IncludeLaunchDescription(
    PythonLaunchDescriptionSource(sys.argv[1])))
sys.exit(service.run())
"""


@pytest.mark.skipif(not (_have("launch") and _have("launch_ros")),
                    reason="launch / launch_ros not importable (ROS 2 only, not on PyPI)")
def test_installed_launch_file_runs_a_stack_that_reaches_a_goal(tmp_path, ros_env):
    """``colcon build``, then the installed launch file with its defaults (lockstep sim,
    controller, planner) as ``ros2 launch`` runs it; a goal is accepted and reached."""
    import os
    import signal
    import subprocess
    import sys

    import rclpy

    from aac_ros.nodes.send_goal import GoalClient
    from test_colcon import colcon_install

    prefix, env = colcon_install(tmp_path)
    env.update({k: ros_env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    launch_file = prefix / "share" / "aac_ros" / "launch" / "aac.launch.py"
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH_RUNNER, str(launch_file)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_launch_run", context=ctx)
    try:
        client = GoalClient(node)
        assert client.wait_until(lambda: proc.poll() is not None or (
            client.planner_ready() and client.state_ns >= 0), 180.0), "stack not up"
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        names = list(client.posture)
        target = [client.posture[n] for n in names]
        elbow = names.index("elbow_flexion")
        target[elbow] = 1.0
        ack = client.send("launched-1", names, [target], [0.8], 0, timeout=30.0)
        assert ack is not None and ack.accepted, ack
        assert client.wait_until(lambda: abs(client.posture["elbow_flexion"] - 1.0) < 1e-3
                                 and proc.poll() is None, 60.0), client.posture
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
    assert proc.returncode == 0, proc.stdout.read()[-3000:]
