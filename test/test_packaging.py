"""package.xml declares what the code imports, with rosdep keys that exist (checked against ros/rosdistro
rosdep/python.yaml at commit 8468e88, 2026-08-22; ROS packages against jazzy/distribution.yaml); what has no key
is installed by the pip step the README documents; the launch file starts the nodes setup.py installs."""

from __future__ import annotations

import ast
import re
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# rosdep keys verified in ros/rosdistro (python.yaml) -> the Python module(s) they provide
ROSDEP_KEYS = {
    "python3-numpy": {"numpy"},
    "python3-scipy": {"scipy"},
    "python3-opencv": {"cv2"},
    "python3-yaml": {"yaml"},
    "python3-torch": {"torch"},
    "python3-numba": {"numba"},
    "python3-matplotlib": {"matplotlib"},
    "python3-plyfile-pip": {"plyfile"},
    "python3-rosbags-pip": {"rosbags"},
    "mcap-ros2-support": {"mcap", "mcap_ros2"},
    "python3-tqdm": {"tqdm"},
    "python3-pytest": {"pytest"},
    "python3-hypothesis": {"hypothesis"},
}
# module -> pip distribution: installed by the documented pip step (requirements.txt), not declared via rosdep
# (lz4 / zstandard: the MCAP chunk codecs lapnav_ros.bags checks CRCs with; their rosdep keys not verified here)
NOT_IN_ROSDEP = {"tifffile": "tifffile", "rerun": "rerun-sdk", "lz4": "lz4", "zstandard": "zstandard"}
ROS_PACKAGES = {
    "rclpy",
    "ament_index_python",
    "rcl_interfaces",
    "std_msgs",
    "std_srvs",
    "sensor_msgs",
    "geometry_msgs",
    "nav_msgs",
    "stereo_msgs",
    "diagnostic_msgs",
    "tf2_msgs",
    "builtin_interfaces",
    "lapnav_interfaces",
}
OWN = {"lapnav", "lapnav_ros", "msg_adapters"}


def _deps(kind: str) -> set[str]:
    return {e.text.strip() for e in ET.parse(ROOT / "package.xml").getroot().iter(kind)}


def _imports() -> set[str]:
    mods = set()
    for pkg in OWN:
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.Import):
                    mods |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods.add(node.module.split(".")[0])
    import sys

    return {m for m in mods if m not in sys.stdlib_module_names and m not in OWN}


def test_package_xml_keys_exist_and_cover_the_imports():
    deps = _deps("exec_depend")
    unknown = {d for d in deps | _deps("test_depend") if d not in ROSDEP_KEYS and d not in ROS_PACKAGES}
    assert not unknown, f"keys not verified to exist in rosdistro: {unknown}"
    provided = set().union(*(ROSDEP_KEYS[d] for d in deps if d in ROSDEP_KEYS)) | (deps & ROS_PACKAGES)
    missing = _imports() - provided - set(NOT_IN_ROSDEP)
    assert not missing, f"imported but not declared in package.xml: {missing}"


def test_pip_step_documented_with_pinned_versions():
    readme = (ROOT / "README.md").read_text()
    pins = dict(re.findall(r"^([A-Za-z0-9_.-]+)==([^\s#]+)", (ROOT / "requirements.txt").read_text(), re.M))
    for dist in NOT_IN_ROSDEP.values():
        assert f"{dist}=={pins[dist]}" in readme, f"README's pip step lacks {dist}=={pins[dist]}"


def test_launch_file_matches_the_installed_nodes():
    src = (ROOT / "launch" / "lapnav.launch.py").read_text()
    tree = ast.parse(src)
    params = next(
        ast.literal_eval(n.value)
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "PARAMS"
    )
    setup = (ROOT / "setup.py").read_text()
    for node, f in params.items():
        assert f"{node} = lapnav_ros.nodes.{node}:main" in setup
        assert (ROOT / "params" / f).is_file()
    assert "launch/*.launch.py" in setup and '("bin", ["scripts/lapnav"])' in setup
    assert (ROOT / "scripts" / "lapnav").stat().st_mode & 0o111


def test_rviz_config_shows_the_graph_topics():
    import yaml

    cfg = yaml.safe_load((ROOT / "rviz" / "lapnav.rviz").read_text())["Visualization Manager"]
    topics = {d["Topic"]["Value"] for d in cfg["Displays"] if "Topic" in d}
    assert topics == {"/lapnav/surfels", "/lapnav/path", "/lapnav/pose", "/stereo/left/image_rect", "/stereo/depth"}
    assert cfg["Global Options"]["Fixed Frame"] == "map"
    assert 'glob("rviz/*.rviz")' in (ROOT / "setup.py").read_text()
