#!/usr/bin/env bash
# Start lapnav's four nodes with params/*.yaml; stop them all cleanly on SIGINT/SIGTERM/SIGHUP. A node that dies
# is started again (the others keep running; fusion_node continues its map), at most --max-restarts times each.
# Uses `ros2 run lapnav_ros <node>` where ros2 exists, the console scripts otherwise.
#   scripts/run_graph.sh [--params DIR] [--map-dir DIR] [--log-dir DIR] [--nodes "rectify_node depth_node ..."]
#                        [--namespace NS]   (the graph under /NS: /NS/stereo/..., /NS/lapnav/..., /NS/localize)
#                        [--params-file FILE ...]  (ROS 2 params file(s) for every node, after DIR's: overrides)
#                        [--max-restarts N]  (respawns per node, default 5; 0 = stop the graph when one dies)
#                        [--parent-pid PID]  (stop the graph when process PID is gone: a driver killed outright)
#                        [--view] [--view-args "ARGS"]  (viewer_node beside the graph: the web viewer, address in
#                                  its log; ARGS: more of its ROS args, e.g. "-p save:=view.rrd -p web_port:=8080")
set -uo pipefail
# A shell started in the background by a non-interactive shell (`run_graph.sh &` in a script, nohup, CI) begins
# with SIGINT ignored, and bash cannot trap a signal ignored at entry: start again with the default disposition
# so that SIGINT stops the graph cleanly however this script was started.
if [ -z "${LAPNAV_RUN_GRAPH_SIGNALS:-}" ] && env --default-signal=INT,TERM true 2>/dev/null; then
  export LAPNAV_RUN_GRAPH_SIGNALS=1
  exec env --default-signal=INT,TERM "$0" "$@"
fi
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
PARAMS="$ROOT/params"; MAP_DIR="map"; LOG_DIR=""; NS=""; EXTRA=(); NODES="rectify_node depth_node fusion_node localization_node"
MAX_RESTARTS=5; PARENT_PID=""; VIEW=0; VIEW_ARGS=""
while [ $# -gt 0 ]; do
  case "$1" in
    --params) PARAMS="$2"; shift 2 ;;
    --map-dir) MAP_DIR="$2"; shift 2 ;;
    --log-dir) LOG_DIR="$2"; shift 2 ;;
    --nodes) NODES="$2"; shift 2 ;;
    --namespace) NS="${2#/}"; shift 2 ;;
    --params-file) EXTRA+=("$2"); shift 2 ;;
    --max-restarts) MAX_RESTARTS="$2"; shift 2 ;;
    --parent-pid) PARENT_PID="$2"; shift 2 ;;
    --view) VIEW=1; shift ;;
    --view-args) VIEW=1; VIEW_ARGS="$2"; shift 2 ;;
    -h|--help) sed -n 2,11p "$0"; exit 0 ;;
    *) echo "run_graph.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
if [ -z "${VIRTUAL_ENV:-}" ] && [ -f "$ROOT/.venv/lapnav-env.sh" ]; then . "$ROOT/.venv/lapnav-env.sh"; fi
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# the Fast DDS profile that fits the discovery range (lapnav_ros/discovery.py): UDP on loopback only for
# LOCALHOST, on every interface for SUBNET / static peers; a profile of the user's own is left alone
for v in FASTDDS_DEFAULT_PROFILES_FILE FASTRTPS_DEFAULT_PROFILES_FILE; do
  case "${!v:-}" in ""|*/lapnav_ros/fastdds_profile.xml|*/lapnav_ros/fastdds_profile_net.xml)
    case "${ROS_AUTOMATIC_DISCOVERY_RANGE}:${ROS_STATIC_PEERS:-}" in
      LOCALHOST:|OFF:) export "$v=$ROOT/lapnav_ros/fastdds_profile.xml" ;;
      *) export "$v=$ROOT/lapnav_ros/fastdds_profile_net.xml" ;;
    esac ;;
  esac
done
[ -d "$PARAMS" ] || { echo "run_graph.sh: params directory $PARAMS not found" >&2; exit 2; }
for f in ${EXTRA[@]+"${EXTRA[@]}"}; do [ -f "$f" ] || { echo "run_graph.sh: params file $f not found" >&2; exit 2; }; done
[ -n "$LOG_DIR" ] && mkdir -p "$LOG_DIR"
case "$MAX_RESTARTS" in ''|*[!0-9]*) echo "run_graph.sh: --max-restarts must be a whole number, got $MAX_RESTARTS" >&2; exit 2 ;; esac

PIDS=()
stop() {
  trap - INT TERM
  for p in "${PIDS[@]}"; do kill -INT "$p" 2>/dev/null; done
  for _ in $(seq 50); do
    alive=0; for p in "${PIDS[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && break; sleep 0.2
  done
  for p in "${PIDS[@]}"; do kill -KILL "$p" 2>/dev/null; done
  wait 2>/dev/null
  echo "run_graph.sh: stopped"
}
# a signal only sets a flag; the loop below stops the graph. A node that stopped on the same signal (a Ctrl-C or
# kill to the whole process group reaches the nodes too) is then a clean stop, not "a node exited".
STOP_REQUESTED=0
trap 'STOP_REQUESTED=1' INT TERM HUP

use_ros2=0
if command -v ros2 >/dev/null 2>&1 && ros2 pkg prefix lapnav_ros >/dev/null 2>&1; then use_ros2=1; fi
NAMES=(); CMDS=(); RESTARTS=()
for node in $NODES; do
  args=(--ros-args)
  [ -n "$NS" ] && args+=(-r "__ns:=/$NS")
  f="$PARAMS/${node%_node}.yaml"   # the node table: lapnav_ros/node_params.py (params_files)
  [ -f "$f" ] && args+=(--params-file "$f")
  for f in ${EXTRA[@]+"${EXTRA[@]}"}; do args+=(--params-file "$f"); done
  case "$node" in fusion_node|localization_node) args+=(-p "map_dir:=$MAP_DIR") ;; esac
  if [ $use_ros2 = 1 ]; then cmd=(ros2 run lapnav_ros "$node" "${args[@]}"); else cmd=("$node" "${args[@]}"); fi
  NAMES+=("$node"); CMDS+=("$(printf '%q ' "${cmd[@]}")"); RESTARTS+=(0)
done
if [ "$VIEW" = 1 ]; then  # the live viewer (docs/viewer.md): supervised as a node, but the graph never stops for it
  args=(--ros-args)
  [ -n "$NS" ] && args+=(-r "__ns:=/$NS")
  args+=(-p "web:=true")
  read -r -a more <<< "$VIEW_ARGS"; args+=(${more[@]+"${more[@]}"})
  if [ $use_ros2 = 1 ]; then cmd=(ros2 run lapnav_ros viewer_node "${args[@]}"); else cmd=(viewer_node "${args[@]}"); fi
  NAMES+=(viewer_node); CMDS+=("$(printf '%q ' "${cmd[@]}")"); RESTARTS+=(0)
fi
start_node() {  # index; a respawn appends to the node's log
  local i=$1 node="${NAMES[$1]}"
  if [ -n "$LOG_DIR" ]; then eval "exec ${CMDS[$i]}" >> "$LOG_DIR/$node.log" 2>&1 & else eval "exec ${CMDS[$i]}" & fi
  PIDS[$i]=$!
}
for i in "${!NAMES[@]}"; do
  [ -n "$LOG_DIR" ] && : > "$LOG_DIR/${NAMES[$i]}.log"
  start_node "$i"
  echo "run_graph.sh: started ${NAMES[$i]} (pid ${PIDS[$i]})"
done
# stay up until signalled; a node that exits is started again (bounded), the others keep running
while :; do
  if [ "$STOP_REQUESTED" = 1 ]; then stop; exit 0; fi
  if [ -n "$PARENT_PID" ] && ! kill -0 "$PARENT_PID" 2>/dev/null; then
    echo "run_graph.sh: parent process $PARENT_PID is gone: stopping the graph" >&2; stop; exit 1
  fi
  for i in "${!NAMES[@]}"; do
    p="${PIDS[$i]}"
    [ -z "$p" ] && continue  # given up on (the viewer only)
    if ! kill -0 "$p" 2>/dev/null; then
      wait "$p" 2>/dev/null; rc=$?
      sleep 0.2  # a signal that stopped the node too is handled first
      if [ "$STOP_REQUESTED" = 1 ]; then stop; exit 0; fi
      if [ "${NAMES[$i]}" = viewer_node ] && { [ "$rc" = 2 ] || [ "${RESTARTS[$i]}" -ge "$MAX_RESTARTS" ]; }; then
        echo "run_graph.sh: viewer_node (pid $p) exited (status $rc, see its log): the graph goes on without it" >&2
        PIDS[$i]=""; continue
      fi
      if [ "$rc" = 2 ]; then  # a node's configuration error (bad parameter, params file): it would fail again
        echo "run_graph.sh: ${NAMES[$i]} (pid $p) exited (status 2: bad configuration, see its log): stopping the graph" >&2
        stop; exit 1
      fi
      if [ "${RESTARTS[$i]}" -ge "$MAX_RESTARTS" ]; then
        echo "run_graph.sh: ${NAMES[$i]} (pid $p) exited (status $rc) after ${RESTARTS[$i]} restarts: stopping the graph" >&2
        stop; exit 1
      fi
      RESTARTS[$i]=$((RESTARTS[$i] + 1))
      start_node "$i"
      echo "run_graph.sh: ${NAMES[$i]} (pid $p) exited (status $rc): restarted as pid ${PIDS[$i]} (restart ${RESTARTS[$i]} of at most $MAX_RESTARTS)" >&2
    fi
  done
  sleep 0.5 & wait $!
done
