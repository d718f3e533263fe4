"""Launch lapnav's four nodes with the shipped params files (ROS 2 installations with `launch`; the pip install
has no launch: use scripts/run_graph.sh there).

    ros2 launch lapnav_ros lapnav.launch.py [namespace:=cam1] [map_dir:=map] [params_dir:=DIR]
                                            [nodes:="rectify_node depth_node fusion_node localization_node"]
                                            [max_restarts:=5]

A node that dies is started again after 1 s, at most max_restarts times (as scripts/run_graph.sh does); the others
keep running, and a restarted fusion_node continues the map in map_dir (continue_map).

Every node name is relative: with namespace:=cam1 the graph lives under /cam1 (/cam1/stereo/..., /cam1/lapnav/
pose, /cam1/localize); /tf, /tf_static and /diagnostics stay global. The params files are keyed /**/<node>, so
they apply in any namespace.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

PARAMS = {
    "rectify_node": "rectify.yaml",
    "depth_node": "depth.yaml",
    "fusion_node": "fusion.yaml",
    "localization_node": "localization.yaml",
}


def _nodes(context):
    ns = LaunchConfiguration("namespace").perform(context)
    map_dir = LaunchConfiguration("map_dir").perform(context)
    params_dir = LaunchConfiguration("params_dir").perform(context) or os.path.join(
        get_package_share_directory("lapnav_ros"), "params"
    )
    restarts = int(LaunchConfiguration("max_restarts").perform(context))
    out = []
    for name in LaunchConfiguration("nodes").perform(context).split():
        params = [os.path.join(params_dir, PARAMS[name])]
        if name in ("fusion_node", "localization_node"):
            params.append({"map_dir": map_dir})
        out.append(
            Node(
                package="lapnav_ros",
                executable=name,
                name=name,
                namespace=ns,
                parameters=params,
                output="screen",
                emulate_tty=True,
                sigterm_timeout="15",
                respawn=restarts > 0,
                respawn_delay=1.0,
                respawn_max_retries=restarts,
            )
        )
    return out


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument("namespace", default_value="", description="namespace of the graph (e.g. cam1)"),
            DeclareLaunchArgument("map_dir", default_value="map", description="map directory (fusion, localization)"),
            DeclareLaunchArgument("params_dir", default_value="", description="params/*.yaml (default: the installed)"),
            DeclareLaunchArgument("nodes", default_value=" ".join(PARAMS), description="which nodes to start"),
            DeclareLaunchArgument("max_restarts", default_value="5", description="respawns per node that dies"),
            OpaqueFunction(function=_nodes),
        ]
    )
