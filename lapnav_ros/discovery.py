"""Which hosts a lapnav process talks to: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (LOCALHOST unless the user set it)
and the Fast DDS profile that goes with it.

- LOCALHOST (the default, what the tests and ``run-bag --live`` use) or OFF without static peers:
  ``fastdds_profile.xml`` — 32 MiB shared memory + UDP on 127.0.0.1 only: nothing leaves this machine.
- SUBNET / SYSTEM_DEFAULT, or ``ROS_STATIC_PEERS`` set (unicast discovery of the listed hosts, also with
  LOCALHOST): ``fastdds_profile_net.xml`` — the same shared memory (processes on one host) + UDP on every
  interface (the other host).

A profile the user chose (``FASTDDS_DEFAULT_PROFILES_FILE`` pointing at any other file) is left alone. The same
rule is applied by ``.venv/lapnav-env.sh`` and ``scripts/run_graph.sh`` (shell) and by every node and ROS command
before ``rclpy.init`` (``apply``), so exporting the range after sourcing the env script still takes effect.
"""

from __future__ import annotations

import os
from pathlib import Path

HERE = Path(__file__).resolve().parent
LOOPBACK_PROFILE = HERE / "fastdds_profile.xml"
NET_PROFILE = HERE / "fastdds_profile_net.xml"
PROFILE_VARS = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")
RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")


def crosses_hosts(env) -> bool:
    """Whether the discovery settings in ``env`` reach other hosts (so UDP must not be confined to loopback)."""
    rng = (env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") or "LOCALHOST").strip().upper()
    return rng in ("SUBNET", "SYSTEM_DEFAULT") or bool((env.get("ROS_STATIC_PEERS") or "").strip())


def profile_for(env) -> Path:
    return NET_PROFILE if crosses_hosts(env) else LOOPBACK_PROFILE


def _is_lapnav_profile(value: str) -> bool:
    """One of lapnav's two profiles (of this or another checkout: the env script may point at the main one)."""
    return Path(value).name in (LOOPBACK_PROFILE.name, NET_PROFILE.name) and Path(value).parent.name == HERE.name


def apply(env=None) -> dict:
    """Set the discovery range default (LOCALHOST) and the matching lapnav profile in ``env`` (default:
    ``os.environ``, before ``rclpy.init``); returns ``env``."""
    env = os.environ if env is None else env
    if not (env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") or "").strip():
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    current = [env.get(v) for v in PROFILE_VARS if env.get(v)]
    if all(_is_lapnav_profile(c) for c in current):  # unset or ours: the one that fits the range
        profile = profile_for(env)
        sibling = Path(current[0]).parent / profile.name if current else profile
        if sibling.is_file():  # keep the checkout the env script chose
            profile = sibling
        for v in PROFILE_VARS:
            env[v] = str(profile)
    return env
