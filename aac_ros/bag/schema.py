"""Message definitions for bag schemas, built from the installed ``.msg`` files.

The MCAP ``ros2`` profile stores, per schema, the *concatenated* message definition in
``ros2msg`` encoding, the same text rosbag2 writes::

    <text of pkg/msg/Type.msg>
    ================================================================================
    MSG: dep_pkg/DepType
    <text of dep_pkg/msg/DepType.msg>
    ...

The top-level file comes first, then every (transitive) dependency once, in depth-first
pre-order. The ``.msg`` files are found through the ament index
(``<share of pkg>/msg/Type.msg``), so no generated Python code is parsed. This module does not
import rclpy.
"""
from __future__ import annotations

import functools
import importlib
import json
import re
from pathlib import Path

from aac_ros.errors import UserError

SEPARATOR = "=" * 80
PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
_TYPE_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)/(?:msg/)?([A-Za-z_][A-Za-z0-9_]*)$")


def split_type(type_name: str) -> tuple[str, str]:
    """``"pkg/msg/Type"`` or ``"pkg/Type"`` -> ``("pkg", "Type")``.

    Raises
    ------
    UserError
        If the name is not of either form.
    """
    match = _TYPE_RE.match(type_name.strip())
    if not match:
        raise UserError(f"not a ROS message type name: {type_name!r} (expected pkg/msg/Type)")
    return match.group(1), match.group(2)


def normalize_type(type_name: str) -> str:
    """The rosbag2 spelling of a type name: ``"pkg/msg/Type"``."""
    pkg, name = split_type(type_name)
    return f"{pkg}/msg/{name}"


def _share_dir(pkg: str) -> Path:
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        return Path(get_package_share_directory(pkg))
    except (PackageNotFoundError, LookupError, ValueError) as exc:
        raise UserError(f"message package {pkg!r} not found in the ament index "
                        "(is AMENT_PREFIX_PATH set?)") from exc


def msg_path(type_name: str) -> Path:
    """Path of the installed ``.msg`` file of a message type."""
    pkg, name = split_type(type_name)
    path = _share_dir(pkg) / "msg" / f"{name}.msg"
    if not path.is_file():
        raise UserError(f"message definition {path} of {pkg}/msg/{name} not found")
    return path


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    """Text of the installed ``.msg`` file (as is, comments included)."""
    return msg_path(type_name).read_text(encoding="utf-8")


def _field_types(text: str, pkg: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text, as ``"pkg/Type"``, in field order."""
    out: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        type_token = line.split()[0]
        base = re.sub(r"\[.*\]$", "", type_token)   # arrays: T[], T[3], T[<=3]
        base = re.sub(r"<=\d+$", "", base)          # bounded strings: string<=10
        if base in PRIMITIVES:
            continue
        if "/" in base:
            dep_pkg, dep_name = split_type(base)
        elif base == "Header":
            dep_pkg, dep_name = "std_msgs", "Header"
        else:
            dep_pkg, dep_name = pkg, base
        out.append(f"{dep_pkg}/{dep_name}")
    return out


def dependencies(type_name: str) -> list[str]:
    """Transitive message dependencies (``"pkg/Type"``), depth-first pre-order, each once."""
    seen: list[str] = []
    root_pkg, root_name = split_type(type_name)
    root = f"{root_pkg}/{root_name}"

    def visit(name: str) -> None:
        pkg, _ = split_type(name)
        for dep in _field_types(msg_text(name), pkg):
            if dep != root and dep not in seen:
                seen.append(dep)
                visit(dep)

    visit(root)
    return seen


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The concatenated ``ros2msg`` definition of a type (see the module docstring).

    Examples
    --------
    >>> text = message_definition("sensor_msgs/msg/JointState")  # doctest: +SKIP
    >>> "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Time" in text
    True
    """
    parts = [msg_text(type_name)]
    for dep in dependencies(type_name):
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{msg_text(dep)}")
    return "\n".join(parts)


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """The RIHS01 type hash from the installed ``Type.json`` ('' when not available)."""
    pkg, name = split_type(type_name)
    try:
        path = _share_dir(pkg) / "msg" / f"{name}.json"
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UserError):
        return ""
    full = f"{pkg}/msg/{name}"
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


@functools.lru_cache(maxsize=None)
def starts_with_header(type_name: str) -> bool:
    """Whether the type's first field is a ``std_msgs/Header`` (its stamp then leads the CDR)."""
    for raw in msg_text(type_name).splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        token = line.split()[0]
        return token in ("std_msgs/Header", "std_msgs/msg/Header", "Header")
    return False


def message_class(type_name: str) -> type:
    """The generated Python class of a message type (imports ``pkg.msg``; no rclpy needed)."""
    pkg, name = split_type(type_name)
    try:
        module = importlib.import_module(f"{pkg}.msg")
        return getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"message type {pkg}/msg/{name} is not installed "
                        f"(cannot import {pkg}.msg.{name})") from exc
