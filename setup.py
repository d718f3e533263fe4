"""lapnav_ros: ament_python package (colcon) that pip can install as well."""

import sys
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lapnav_ros"
# pip builds a wheel (its console script `lapnav` lands in <venv>/bin); colcon runs setup.py develop/install,
# where console scripts go to lib/lapnav_ros (setup.cfg, for `ros2 run`), so `lapnav` is also installed to bin/,
# which colcon's setup files put on PATH.
BUILT_BY_PIP = any(a in ("bdist_wheel", "editable_wheel", "dist_info", "sdist") for a in sys.argv)

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["lapnav", "lapnav.*", "lapnav_ros", "lapnav_ros.*", "msg_adapters", "msg_adapters.*"]
    ),
    package_data={"lapnav": ["weights/*.pt", "weights/*.json"], "lapnav_ros": ["fastdds_profile*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml")),
        (f"share/{PACKAGE}/scripts", glob("scripts/run_graph.sh")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
        (f"share/{PACKAGE}/foxglove", glob("foxglove/*.json")),
    ]
    + ([] if BUILT_BY_PIP else [("bin", ["scripts/lapnav"])]),
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="lapnav developers",
    maintainer_email="lapnav@example.org",
    description="Stereo laparoscope dense reconstruction and image-based localization (ROS 2)",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "rectify_node = lapnav_ros.nodes.rectify_node:main",
            "depth_node = lapnav_ros.nodes.depth_node:main",
            "fusion_node = lapnav_ros.nodes.fusion_node:main",
            "localization_node = lapnav_ros.nodes.localization_node:main",
            "viewer_node = lapnav_ros.nodes.viewer_node:main",
            "lapnav = lapnav_ros.cli.main:main",
        ],
    },
)
