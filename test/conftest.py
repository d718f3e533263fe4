"""Test-wide set-up: ROS traffic stays on this machine, on a private domain, logs inside the work tree."""

import os
import random
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# a test-local domain (not the user's, not another test run's) and test-local logs
os.environ["ROS_DOMAIN_ID"] = os.environ.get("LAPNAV_TEST_DOMAIN_ID", str(random.Random(os.getpid()).randint(100, 200)))
os.environ["ROS_LOG_DIR"] = str(ROOT / ".ros" / "test-log")
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "lapnav_ros" / "fastdds_profile.xml"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

from helpers.scared import keyframe_dir, scared_pair  # noqa: E402,F401  (fixtures of the import tests)

SHARED_DATA = Path(os.environ.get("LAPNAV_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data, or skip (with a message) where it is absent, as on a user's machine."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA} (set LAPNAV_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sim_bag(tmp_path_factory) -> Path:
    """A short simulated sequence (rendered once per test session)."""
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    out = tmp_path_factory.mktemp("sim") / "seq"
    seq = simulate(SimConfig(width=320, height=256, frames=24, motion="follow", seed=3))
    write_sequence_bag(out, seq.camera, seq.frames, seq.gt_points)
    return out


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module (restored after): on the 2-core CI machine thread
    oversubscription makes the network tests several times slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
