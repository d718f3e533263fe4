#!/usr/bin/env bash
# Idempotent set-up from nothing: .venv with pinned dependencies, lapnav_interfaces (Localize.srv) and, where
# missing, tf2_msgs (third_party/tf2_msgs) built with cmake into the venv, lapnav_ros installed (editable), and .venv/lapnav-env.sh written.
# Usage: scripts/setup.sh        (re-running it only redoes what is missing or out of date)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"
cd "$ROOT"

stamp_of() { cat "$@" 2>/dev/null | sha256sum | cut -c1-16; }

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"

REQ_STAMP="$(stamp_of requirements.txt constraints.txt)"
if [ "$(cat "$VENV/.lapnav-req" 2>/dev/null)" != "$REQ_STAMP" ]; then
  echo "[setup] installing pinned dependencies (requirements.txt, constraints.txt)"
  python -m pip install -q --disable-pip-version-check --upgrade "pip==25.3"
  python -m pip install -q --disable-pip-version-check -r requirements.txt -c constraints.txt
  echo "$REQ_STAMP" > "$VENV/.lapnav-req"
fi

# Workaround 1 (ROS2_ON_PIP.md): the wheels' CMake configs carry their build machine's paths.
PYINC="$(python -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
NPINC="$(python -c 'import numpy; print(numpy.get_include())')"
{ grep -rl --include='*.cmake' -e '/opt/python/cp311-cp311' "$VENV/share" 2>/dev/null || true; } | while read -r f; do
  sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#$PYINC#g" \
         -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$NPINC#g" "$f"
done

# Interface packages built with plain cmake into the venv (Workaround 2: AMENT/CMAKE prefix = venv).
build_interfaces() {   # NAME SOURCE_DIR STAMP_FILE STAMP
  echo "[setup] building $1 (cmake, $2)"
  local build="$ROOT/build/$1"
  rm -rf "$build"; mkdir -p "$build"
  ( cd "$build" && \
    AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" \
    cmake "$ROOT/$2" -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$VENV/bin/python" \
          -DBUILD_TESTING=OFF > cmake.log 2>&1 && \
    AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" make -j2 > make.log 2>&1 && make install > install.log 2>&1 ) \
    || { echo "[setup] $1 build failed, see $build/*.log" >&2; tail -20 "$build"/*.log >&2; exit 1; }
  echo "$4" > "$VENV/$3"
}

# lapnav_interfaces (Localize.srv)
IF_STAMP="$(stamp_of lapnav_interfaces/CMakeLists.txt lapnav_interfaces/package.xml lapnav_interfaces/srv/*.srv)"
if [ "$(cat "$VENV/.lapnav-if" 2>/dev/null)" != "$IF_STAMP" ] || \
   ! AMENT_PREFIX_PATH="$VENV" python -c 'import lapnav_interfaces.srv' 2>/dev/null; then
  build_interfaces lapnav_interfaces lapnav_interfaces .lapnav-if "$IF_STAMP"
fi

# tf2_msgs (TFMessage for /tf, /tf_static): not among the wheels. Built the same way from third_party/tf2_msgs
# (identical definition, so the identical type) unless an importable tf2_msgs comes from elsewhere.
TF_STAMP="$(stamp_of third_party/tf2_msgs/CMakeLists.txt third_party/tf2_msgs/package.xml third_party/tf2_msgs/msg/*.msg)"
if ! AMENT_PREFIX_PATH="$VENV" python -c 'import tf2_msgs.msg' 2>/dev/null || \
   { [ -f "$VENV/.lapnav-tf2" ] && [ "$(cat "$VENV/.lapnav-tf2")" != "$TF_STAMP" ]; }; then
  build_interfaces tf2_msgs third_party/tf2_msgs .lapnav-tf2 "$TF_STAMP"
fi

PKG_STAMP="$(stamp_of setup.py setup.cfg package.xml)"
if [ "$(cat "$VENV/.lapnav-pkg" 2>/dev/null)" != "$PKG_STAMP" ] || ! (cd / && python -c "import lapnav, lapnav_ros, msg_adapters" 2>/dev/null); then
  echo "[setup] installing lapnav_ros (editable)"
  python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
  echo "$PKG_STAMP" > "$VENV/.lapnav-pkg"
fi

# numba kernels: compile once into numba's on-disk cache (otherwise the first frame of a node pays it)
JIT_STAMP="$(stamp_of $(grep -rl --include='*.py' 'numba' "$ROOT/lapnav" | sort) "$ROOT/requirements.txt")"
if [ "$(cat "$VENV/.lapnav-jit" 2>/dev/null)" != "$JIT_STAMP" ]; then
  (cd "$ROOT" && python -m lapnav.warmup) && echo "$JIT_STAMP" > "$VENV/.lapnav-jit"
fi

cat > "$VENV/lapnav-env.sh" <<ENV
# Written by scripts/setup.sh: source it before running lapnav's nodes or tools.
. "$VENV/bin/activate"
export AMENT_PREFIX_PATH="$VENV\${AMENT_PREFIX_PATH:+:\$AMENT_PREFIX_PATH}"
export LD_LIBRARY_PATH="$VENV/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="\${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="\${ROS_DOMAIN_ID:-42}"
export ROS_LOG_DIR="\${ROS_LOG_DIR:-$ROOT/.ros/log}"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
# UDP on loopback only for LOCALHOST discovery; on every interface for SUBNET or static peers (two hosts)
case "\${ROS_AUTOMATIC_DISCOVERY_RANGE}:\${ROS_STATIC_PEERS:-}" in
  LOCALHOST:|OFF:) _lapnav_profile="$ROOT/lapnav_ros/fastdds_profile.xml" ;;
  *) _lapnav_profile="$ROOT/lapnav_ros/fastdds_profile_net.xml" ;;
esac
export FASTRTPS_DEFAULT_PROFILES_FILE="\$_lapnav_profile"
export FASTDDS_DEFAULT_PROFILES_FILE="\$_lapnav_profile"
unset _lapnav_profile
export RERUN_STRICT=0
ENV
# headless Chromium (Debian's package) for the web viewer's browser test, test/test_viewer_web.py (docs/viewer.md);
# where it cannot be installed (not root, no apt) that test skips and says so; .ci/run requires it
if ! command -v chromium >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "[setup] installing chromium (the web viewer's browser test)"
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } ||
    echo "[setup] chromium could not be installed: test/test_viewer_web.py will skip" >&2
fi
echo "[setup] ok: . $VENV/lapnav-env.sh"
