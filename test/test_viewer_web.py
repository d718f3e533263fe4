"""The web viewer in a real browser (issue 32): ``scripts/run_graph.sh --view`` with the graph replaying the bundled
bag at its own rate; headless Chromium (Debian's package; WebGL from SwiftShader) opens the address viewer_node
prints, and its screenshot shows the rerun viewer with the graph's data in it, not a blank, loading or error page.

Skipped, saying so, where chromium is not installed (scripts/setup.sh and .ci/run install it)."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.request

import cv2
import numpy as np
import pytest

from helpers.ros import ROOT, RosTestNode, ros_env, stop_group

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(600)]

BAG = ROOT / "bags" / "sample_sim"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tissue_share(bgr: np.ndarray) -> float:
    """Share of the picture in the sim tissue's colours (red over green and blue): the camera image and the map;
    the viewer's own interface is grey, white, blue and a small orange label."""
    b, g, r = (bgr[..., i].astype(np.int32) for i in range(3))
    return float(((r > 90) & (r > g + 35) & (r > b + 35)).mean())


def test_web_viewer_in_headless_chromium_shows_the_live_graph(tmp_path):
    from std_srvs.srv import Trigger

    from lapnav.viewer.screenshot import chromium

    if chromium() is None:
        pytest.skip("chromium not installed (apt-get install -y chromium; scripts/setup.sh does it): no browser test")
    web, grpc = _free_port(), _free_port()
    logs = tmp_path / "logs"
    glog = open(tmp_path / "run_graph.log", "w")
    graph = subprocess.Popen(
        [str(ROOT / "scripts" / "run_graph.sh"), "--map-dir", str(tmp_path / "map"), "--log-dir", str(logs)]
        + ["--view-args", f"-p web_port:={web} -p grpc_port:={grpc}"],
        stdout=glog,
        stderr=subprocess.STDOUT,
        env=ros_env(tmp_path),
        start_new_session=True,
    )
    ros = RosTestNode()
    replay = None
    try:
        save = ros.node.create_client(Trigger, "/lapnav/save_map")
        assert ros.spin_until(save.service_is_ready, 120, graph), "graph not up"
        vlog = logs / "viewer_node.log"
        assert ros.spin_until(lambda: "web viewer: http" in vlog.read_text(), 60, graph), vlog.read_text()[-2000:]
        url = re.search(r"web viewer: (http\S+)", vlog.read_text()).group(1)
        assert f":{web}/" in url and str(grpc) in url
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(4096).lower()  # the page is served
        replay = subprocess.Popen(  # the camera at the bag's own rate, again and again
            [sys.executable, "-m", "lapnav_ros.cli.main", "replay", str(BAG), "--loop", "--quiet"]
            + ["--wait-subscribers", "1"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.STDOUT,
            env=ros_env(tmp_path),
            start_new_session=True,
        )
        time.sleep(8.0)
        out, meta = tmp_path / "viewer.png", tmp_path / "viewer.json"
        r = subprocess.run(
            [sys.executable, "-m", "lapnav.viewer.screenshot", url, str(out), "--wait", "30", "--json", str(meta)]
            + ["--size", "1280x720"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert graph.poll() is None, "the graph stopped"
    finally:
        if replay is not None:
            stop_group(replay)
        ros.close()
        stop_group(graph, 20)
        glog.close()
    info = json.loads(meta.read_text())
    print(r.stdout)
    assert info["title"] == "Rerun Viewer", info["title"]
    errors = [m for m in info["console"] if m.startswith("exception") or " ERROR " in f" {m} "]
    assert not errors, errors[:5]
    bgr = cv2.imread(str(out))
    assert bgr is not None and bgr.shape == (720, 1280, 3)
    assert bgr.std() > 15, "a blank page"
    if not info["webgl"]:
        pytest.skip("this Chromium gets no WebGL: page served and viewer loaded, nothing rendered to check")
    share = tissue_share(bgr)
    assert share > 0.02, f"the viewer shows no camera image or map ({share:.4f} of the picture)"
