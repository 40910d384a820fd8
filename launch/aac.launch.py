"""The aac_ros stack: sim_arm, controller, planner and (optionally) the recorder.

    ros2 launch aac_ros aac.launch.py                        # lockstep sim (sim time, /clock)
    ros2 launch aac_ros aac.launch.py mode:=realtime         # 1 kHz steady-clock sim, wall time
    ros2 launch aac_ros aac.launch.py record:=true bag_path:=reach_bag
    ros2 launch aac_ros aac.launch.py nodes:=controller,planner use_sim_time:=false  # real arm
    ros2 launch aac_ros aac.launch.py namespace:=arm2        # a second stack beside the first

Arguments: ``mode`` (lockstep | realtime), ``use_sim_time`` (auto = true in lockstep, false in
realtime; passed to every node but sim_arm, which is the /clock source in lockstep),
``urdf_path`` ('' = the package's arm), ``record`` (start the recorder), ``bag_path``
('' = a time-stamped directory), ``nodes`` (comma-separated subset of
sim_arm,controller,planner,recorder,viz; default sim_arm,controller,planner; ``record`` adds the
recorder),
``namespace`` ('' = none; else node names and every stack topic, ``/clock`` too, move under
it, as ``aac-ros up --namespace``).
Each node loads its installed parameter file ``share/aac_ros/config/<node>.yaml``; the
arguments override it.
"""
from __future__ import annotations

import os

PACKAGE = "aac_ros"
NODES = ("sim_arm", "controller", "planner", "recorder", "viz")
MODES = ("lockstep", "realtime")
ARGUMENTS = {  # name: (default, description)
    "mode": ("lockstep", "sim_arm mode: lockstep (sim time, /clock) or realtime (wall time)"),
    "use_sim_time": ("auto", "use_sim_time of controller, planner, recorder: true, false or "
                             "auto (true in lockstep, false in realtime)"),
    "urdf_path": ("", "URDF of the arm ('' = the package's config/human_arm.urdf)"),
    "record": ("false", "also start the recorder (true/false)"),
    "bag_path": ("", "recorder bag directory ('' = aac_ros_<date-time> in the working directory)"),
    "nodes": ("sim_arm,controller,planner", "comma-separated nodes to start, of "
                                            + ",".join(NODES)),
    "namespace": ("", "run the stack under this namespace (node names and every stack topic, "
                      "/clock too), beside another stack in the same ROS domain"),
}


def _bool(text: str, name: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "1", "yes", "on"):
        return True
    if value in ("false", "0", "no", "off"):
        return False
    raise ValueError(f"launch argument {name}:={text!r}: expected true or false")


def node_specs(values: dict[str, str], config_dir: str) -> list[dict]:
    """The nodes to start for the argument ``values``: ``[{executable, name, parameters}]``.

    ``parameters`` is the list handed to ``launch_ros.actions.Node``: the node's parameter
    file, then a dict of overrides. Raises ``ValueError`` (one line) for a bad argument.
    """
    mode = values.get("mode", ARGUMENTS["mode"][0]).strip()
    if mode not in MODES:
        raise ValueError(f"launch argument mode:={mode!r}: expected lockstep or realtime")
    sim_time_text = values.get("use_sim_time", "auto").strip().lower()
    sim_time = mode == "lockstep" if sim_time_text == "auto" else _bool(sim_time_text,
                                                                          "use_sim_time")
    names = [n.strip() for n in values.get("nodes", ARGUMENTS["nodes"][0]).split(",")
             if n.strip()]
    unknown = [n for n in names if n not in NODES]
    if unknown:
        raise ValueError(f"launch argument nodes: unknown node(s) {', '.join(unknown)} "
                         f"(choose from {','.join(NODES)})")
    if _bool(values.get("record", "false"), "record") and "recorder" not in names:
        names.append("recorder")
    urdf = values.get("urdf_path", "").strip()
    bag = values.get("bag_path", "").strip()
    from aac_ros.topics import STACK_TOPICS, normalize_namespace

    try:
        ns = normalize_namespace(values.get("namespace", ""))
    except ValueError as exc:
        raise ValueError(f"launch argument namespace: {exc}") from None
    remappings = [(t, ns + t) for t in STACK_TOPICS] if ns else []
    specs = []
    for name in NODES:  # a fixed order: the source of /clock and states first
        if name not in names:
            continue
        overrides: dict = {}
        if name == "sim_arm":
            overrides["mode"] = mode
        else:
            overrides["use_sim_time"] = sim_time
        if urdf and name != "recorder":
            overrides["urdf_path"] = urdf
        if bag and name == "recorder":
            overrides["bag_path"] = bag
        if ns and name == "recorder":
            overrides["topics"] = [f"{ns}/.*", "/diagnostics", "/rosout"]
        params: list = []
        param_file = os.path.join(config_dir, f"{name}.yaml")
        if os.path.isfile(param_file):
            params.append(param_file)
        params.append(overrides)
        specs.append({"executable": name, "name": name, "parameters": params,
                      "namespace": ns, "remappings": remappings})
    return specs


def _config_dir() -> str:
    from ament_index_python.packages import get_package_share_directory

    return os.path.join(get_package_share_directory(PACKAGE), "config")


def _launch_setup(context, *args, **kwargs):  # noqa: ARG001 - OpaqueFunction signature
    from launch_ros.actions import Node

    values = {name: context.launch_configurations.get(name, default)
              for name, (default, _) in ARGUMENTS.items()}
    return [Node(package=PACKAGE, executable=s["executable"], name=s["name"],
                 namespace=s["namespace"], parameters=s["parameters"],
                 remappings=s["remappings"], output="screen", emulate_tty=True)
            for s in node_specs(values, _config_dir())]


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in ARGUMENTS.items()]
        + [OpaqueFunction(function=_launch_setup)])
