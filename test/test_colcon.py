"""``colcon build`` of a clean copy of the package installs what ``ros2 run`` needs.

``ros2 run aac_ros EXE`` looks the package up in the ament index (``AMENT_PREFIX_PATH``) and runs
``<prefix>/lib/aac_ros/EXE``; this test checks both halves from a fresh colcon install.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
EXES = ("planner", "controller", "sim_arm", "recorder", "replay", "send_goal", "viz")


def _clean_copy(dst: Path) -> None:
    """The files a clean clone has: git's tracked files (or the tree without build products)."""
    try:
        files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                               check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        shutil.copytree(ROOT, dst, ignore=shutil.ignore_patterns(
            ".venv", "build", "install", "log", "__pycache__", ".git", "*.egg-info"))
        return
    for f in filter(None, files):
        if (ROOT / f).is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, dst / f)


def colcon_install(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """``colcon build`` of a clean copy in ``tmp_path/ws``: the install prefix, and the
    environment ``source install/setup.bash`` would give (ament index, PYTHONPATH)."""
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.exists():
        colcon = shutil.which("colcon")
    assert colcon, "colcon is a test dependency (colcon-common-extensions)"
    src = tmp_path / "ws" / "src" / "aac_ros"
    src.mkdir(parents=True)
    _clean_copy(src)
    ws = tmp_path / "ws"
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    r = subprocess.run([str(colcon), "build", "--base-paths", "src",
                        "--event-handlers", "console_direct-"],
                       cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    prefix = ws / "install" / "aac_ros"
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env["AMENT_PREFIX_PATH"] = f"{prefix}{os.pathsep}{env.get('AMENT_PREFIX_PATH', '')}"
    env["PYTHONPATH"] = str(site)
    return prefix, env


def test_colcon_build_installs_executables_and_ament_index(tmp_path):
    prefix, env = colcon_install(tmp_path)
    for exe in EXES:
        path = prefix / "lib" / "aac_ros" / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "aac_ros").is_file()
    assert (prefix / "share" / "aac_ros" / "package.xml").is_file()
    assert (prefix / "share" / "aac_ros" / "config" / "human_arm.urdf").is_file()
    site = Path(env["PYTHONPATH"])
    # What `ros2 run aac_ros planner` does: resolve the prefix through the ament index, then
    # the executable under lib/aac_ros; the installed code (not this checkout) must be used.
    probe = ("from ament_index_python.packages import get_package_prefix\n"
             "import os, aac_ros, aac_ros.paths\n"
             "print(get_package_prefix('aac_ros'))\n"
             "print(os.path.dirname(aac_ros.__file__))\n"
             "print(aac_ros.paths.config_dir())\n")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got_prefix, pkg_dir, cfg = out.stdout.split()
    assert Path(got_prefix) == prefix
    assert Path(pkg_dir).is_relative_to(site)
    assert Path(cfg) == prefix / "share" / "aac_ros" / "config"
    # the installed umbrella script runs
    r = subprocess.run([str(prefix / "lib" / "aac_ros" / "aac-ros"), "--help"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "run EXE" in r.stdout, r.stderr
    # a node executable from lib/aac_ros runs the installed node (a missing bag: one-line error)
    r = subprocess.run([str(prefix / "lib" / "aac_ros" / "replay"), "--ros-args", "-p",
                        f"bag_path:={tmp_path / 'no_such_bag'}"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no_such_bag" in r.stderr and "Traceback" not in r.stderr, r.stderr
