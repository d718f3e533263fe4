"""lapnav_ros/blas_threads.py: a process that starts with lapnav_ros (every node, the CLI) runs NumPy's OpenBLAS
on one thread, so that no BLAS worker pool sits beside the node's own threads; a user's OPENBLAS_NUM_THREADS is
kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# the products a node makes (an (N, 3) point set times a rotation, a 500x500 product), then the process's threads
SNIPPET = """
import json, os
{first}
import numpy as np
a = np.random.default_rng(0).random((200000, 3)).astype(np.float32)
R = np.eye(3, dtype=np.float32)
for _ in range(3):
    b = a @ R.T
c = np.ones((500, 500)) @ np.ones((500, 500))
print(json.dumps({{"threads": len(os.listdir("/proc/self/task")), "env": os.environ.get("OPENBLAS_NUM_THREADS")}}))
"""


def _run(first: str, env_value: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if env_value is not None:
        env["OPENBLAS_NUM_THREADS"] = env_value
    out = subprocess.run(
        [sys.executable, "-c", SNIPPET.format(first=first)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc to count threads")
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS starts no pool on one core: nothing to limit")
def test_lapnav_ros_first_runs_blas_on_one_thread():
    plain = _run("", None)
    assert plain["threads"] >= 2, plain  # NumPy alone starts OpenBLAS's pool here: the test can tell
    ours = _run("import lapnav_ros", None)
    assert ours == {"threads": 1, "env": "1"}, ours


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc to count threads")
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS starts no pool on one core")
def test_a_users_own_setting_is_kept():
    res = _run("import lapnav_ros", "2")
    assert res["env"] == "2" and res["threads"] >= 2, res
