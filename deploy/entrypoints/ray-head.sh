#!/usr/bin/env bash
# Start a Ray head node; then, unless APEX_TRAIN=0, run the trainer on it (train.sh): replay and
# learner stay on the head, actors spread over the workers. With APEX_TRAIN=0 the head keeps
# running in the foreground until stopped (SIGTERM/SIGINT stop Ray cleanly).
#
# Environment (defaults for localhost):
#   RAY_NODE_IP=127.0.0.1        address of this node ("auto": the container's address)
#   RAY_PORT=6379                GCS port the workers join
#   RAY_DASHBOARD_HOST=127.0.0.1 Ray dashboard bind address (port RAY_DASHBOARD_PORT=8265)
#   RAY_METRICS_EXPORT_PORT=8080 this node's Prometheus endpoint
#   RAY_TEMP_DIR=/tmp/ray        Ray's temp dir; Prometheus reads
#                                $RAY_TEMP_DIR/prom_metrics_service_discovery.json
#   RAY_HEAD_ARGS  more flags for `ray start`, word-split
#   RAY_NUM_CPUS                 CPUs the head offers (unset: all)
#   RAY_AUTH_MODE, RAY_AUTH_TOKEN  token authentication (see common.sh)
#   APEX_TRAIN=1                 0: only the head, no training
#   RAY_WAIT_S=120               how long to wait for the head to answer
#   RAY_JOIN_TRIES=3             how many times `ray start --head` is tried
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=common.sh
. "$here/common.sh"
ensure_token head
write_metrics_token

RAY_DASHBOARD_HOST="${RAY_DASHBOARD_HOST:-127.0.0.1}"
RAY_DASHBOARD_PORT="${RAY_DASHBOARD_PORT:-8265}"
APEX_TRAIN="${APEX_TRAIN:-1}"

ray_pid=""
child=""
cleanup() {
    # Stop only this script's Ray node (`ray stop` would stop every Ray on the machine).
    if [ -n "$ray_pid" ] && kill -0 "$ray_pid" 2>/dev/null; then
        log "stopping the Ray head"
        kill -TERM "$ray_pid" 2>/dev/null || true
        wait "$ray_pid" 2>/dev/null || true
    fi
}
forward() {
    # Pass SIGTERM/SIGINT on to the trainer (it checkpoints and exits); bash would otherwise
    # hold the signal until its foreground child ends.
    if [ -n "$child" ]; then kill -TERM "$child" 2>/dev/null || true; else exit 143; fi
}
trap cleanup EXIT
trap forward TERM INT

# `ray start` gives its raylet a fixed 30 s to register with the GCS (ray/_private/node.py) and,
# when that runs out on a busy machine, stops what it started and exits 1 (the SIGTERM seen in
# its processes' logs). So: try again (RAY_JOIN_TRIES), and count the head as up only once its
# node is registered (a GCS that answers `ray health-check` is not enough).
start_head() {
    log "starting Ray head on $RAY_NODE_IP:$RAY_PORT (temp dir $RAY_TEMP_DIR)"
    # shellcheck disable=SC2046,SC2086
    "$RAY_BIN" start --head --block \
        --node-ip-address="$RAY_NODE_IP" \
        --port="$RAY_PORT" \
        --dashboard-host="$RAY_DASHBOARD_HOST" \
        --dashboard-port="$RAY_DASHBOARD_PORT" \
        --metrics-export-port="$RAY_METRICS_EXPORT_PORT" \
        --temp-dir="$RAY_TEMP_DIR" \
        --disable-usage-stats \
        $(num_cpus_flag) ${RAY_HEAD_ARGS:-} &
    ray_pid=$!
}
python_bin="$(dirname "$RAY_BIN")/python"
[ -x "$python_bin" ] || python_bin="$(command -v python3)"
head_registered() {
    "$python_bin" -m apex_pong.apex.session wait-nodes "$RAY_NODE_IP:$RAY_PORT" 1 --timeout 5 >/dev/null 2>&1
}
tries=1
start_head
deadline=$(( $(date +%s) + ${RAY_WAIT_S:-120} ))
until head_registered; do
    if ! kill -0 "$ray_pid" 2>/dev/null; then
        wait "$ray_pid" 2>/dev/null || true
        if [ "$tries" -ge "${RAY_JOIN_TRIES:-3}" ]; then
            log "ray start exited before the head node registered ($tries tries)"
            exit 1
        fi
        tries=$((tries + 1))
        log "ray start exited before the head node registered; trying again ($tries of ${RAY_JOIN_TRIES:-3})"
        start_head
        deadline=$(( $(date +%s) + ${RAY_WAIT_S:-120} ))
        continue
    fi
    if [ "$(date +%s)" -ge "$deadline" ]; then
        log "the Ray head did not come up within ${RAY_WAIT_S:-120}s"
        exit 1
    fi
done

if [ "$APEX_TRAIN" = "1" ]; then
    RAY_ADDRESS="$RAY_NODE_IP:$RAY_PORT" "$here/train.sh" "$@" &
    child=$!
else
    log "head is up; APEX_TRAIN=0, not training. Waiting until stopped."
    child=$ray_pid
fi
# Wait for the first of the two to end: the trainer (its status is ours) or the Ray head. A head
# that dies under the trainer (or under its wait for the workers) fails the container at once,
# rather than leaving the trainer to wait out its timeouts.
status=0
while :; do
    wait -n "$ray_pid" "$child" 2>/dev/null || true  # also returns when a trapped signal arrives
    if ! kill -0 "$child" 2>/dev/null; then
        wait "$child" 2>/dev/null || status=$?
        break
    fi
    if ! kill -0 "$ray_pid" 2>/dev/null; then
        ray_status=0
        wait "$ray_pid" 2>/dev/null || ray_status=$?
        ray_pid=""
        log "the Ray head exited (status $ray_status) while the trainer ran; stopping it" \
            "(Ray's logs: $RAY_TEMP_DIR/session_latest/logs)"
        kill -TERM "$child" 2>/dev/null || true
        wait "$child" 2>/dev/null || true
        exit 1
    fi
done
exit "$status"
