"""Honest parameters over ROS: descriptors carry the documented text (the params file), ranges and read-only
flags; set_parameters is validated by the config (min_depth = -5 refused with the reason), read-only parameters
(backend) are refused, and a live parameter changes the running node's output."""
from __future__ import annotations

import numpy as np
import pytest

from rosutil import RosTestNode, log_text, node_process
from test_nodes import _camera, _textured_pair

pytestmark = pytest.mark.timeout(200)


def test_descriptors_document_every_parameter():
    """Every declared parameter of every node has its params-file text (not just its name)."""
    import dataclasses
    from lapnav.config import default_params_dir, params_docs
    from lapnav.fusion import FusionConfig
    from lapnav.localization import LocalizationConfig
    from lapnav.node_params import NODE_PARAMS, PARAMS_FILES
    from lapnav.stereo.config import DepthConfig
    from lapnav.stereo.rectify import RectifyConfig
    stage = {"rectify_node": RectifyConfig, "depth_node": DepthConfig, "fusion_node": FusionConfig,
             "localization_node": LocalizationConfig}
    for node, f in PARAMS_FILES.items():
        docs = params_docs(default_params_dir() / f, node)
        names = {x.name for c in (stage[node], NODE_PARAMS[node]) for x in dataclasses.fields(c)}
        missing = {n for n in names if len(docs.get(n, "")) < 8}
        assert not missing, f"{node}: undocumented in {f}: {sorted(missing)}"


def test_set_parameters_over_ros(tmp_path):
    import msg_adapters as ma
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
    from sensor_msgs.msg import CameraInfo, Image
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS

    ros = RosTestNode("param_client")
    got = []
    ros.node.create_subscription(Image, "/stereo/depth", got.append, SENSOR_QOS)
    pub = {k: ros.node.create_publisher(t, f"/stereo/{k}", q) for k, t, q in (
        ("left/image_rect", Image, SENSOR_QOS), ("right/image_rect", Image, SENSOR_QOS),
        ("left/camera_info", CameraInfo, RELIABLE_QOS), ("right/camera_info", CameraInfo, RELIABLE_QOS))}
    set_cli = ros.node.create_client(SetParameters, "/depth_node/set_parameters")
    get_cli = ros.node.create_client(GetParameters, "/depth_node/get_parameters")
    desc_cli = ros.node.create_client(DescribeParameters, "/depth_node/describe_parameters")

    def dbl(name, v):
        return Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v))

    def set_(*params):
        return ros.call(set_cli, SetParameters.Request(parameters=list(params))).results

    cam = _camera()
    left, right = _textured_pair()          # 12 px disparity everywhere: z = fx * B / 12 = 50 mm
    z_true = cam.fx * cam.baseline / 12

    def depth_at(stamp):
        n = len(got)
        for s in (stamp, stamp + 0.5):
            pub["left/camera_info"].publish(ma.model_to_camera_info(cam.left, s))
            pub["right/camera_info"].publish(ma.model_to_camera_info(cam.right, s))
            ros.spin_until(lambda: False, 0.2)
            pub["left/image_rect"].publish(ma.array_to_image(left, "rgb8", s, "l"))
            pub["right/image_rect"].publish(ma.array_to_image(right, "rgb8", s, "r"))
            if ros.spin_until(lambda: len(got) > n, 15):
                break
        assert len(got) > n, "no depth\n" + log_text(tmp_path, "depth")
        return ma.image_to_array(got[-1])[:, 30:-10]

    try:
        with node_process(["depth_node"], tmp_path, "depth") as proc:
            assert ros.spin_until(lambda: set_cli.service_is_ready() and
                                  pub["left/image_rect"].get_subscription_count() > 0, 120, proc)
            d = ros.call(desc_cli, DescribeParameters.Request(names=["min_depth", "backend", "sgbm_block_size"]))
            by = {x.name: x for x in d.descriptors}
            assert "nearest depth" in by["min_depth"].description and not by["min_depth"].read_only
            assert "backend" in by["backend"].description and "sgbm" in by["backend"].description
            assert by["backend"].read_only and by["sgbm_block_size"].read_only
            # a value the config rejects: refused with its reason, nothing changes
            r = set_(dbl("min_depth", -5.0))
            assert not r[0].successful and "min_depth" in r[0].reason and "0 <" in r[0].reason
            r = set_(Parameter(name="backend", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                    string_value="no_such_backend")))
            assert not r[0].successful and "read-only" in r[0].reason
            g = ros.call(get_cli, GetParameters.Request(names=["min_depth", "backend"])).values
            assert g[0].double_value == pytest.approx(0.02) and g[1].string_value == "sgbm"
            assert np.nanmedian(depth_at(10.0)) == pytest.approx(z_true, rel=0.05)
            # a live change: the depth range shrinks below the scene (40 mm): the next output has no 50 mm depth
            r = set_(dbl("max_depth", 0.04))
            assert r[0].successful, r[0].reason
            d2 = depth_at(20.0)
            assert not np.any(np.abs(d2[np.isfinite(d2)] - z_true) < 0.05 * z_true)
            r = set_(dbl("max_depth", 0.20))
            assert r[0].successful
            assert np.nanmedian(depth_at(30.0)) == pytest.approx(z_true, rel=0.05)
            assert proc.poll() is None
    finally:
        ros.close()
    assert "parameters applied live: max_depth=0.04" in log_text(tmp_path, "depth")
