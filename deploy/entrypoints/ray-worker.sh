#!/usr/bin/env bash
# Join a Ray cluster as a worker node (actors run here) and stay in the foreground.
# Scale with `docker compose up --scale ray-worker=N`.
#
# Environment:
#   RAY_HEAD_ADDRESS=127.0.0.1:6379  the head's GCS address (compose: ray-head:6379)
#   RAY_NODE_IP=127.0.0.1            this node's address ("auto": the container's address)
#   RAY_WAIT_S=120                   how long to wait for the head
#   RAY_WORKER_ARGS                  more flags for `ray start`, word-split
#   RAY_JOIN_TRIES=3                 how many times `ray start` is tried
#   RAY_NUM_CPUS, RAY_METRICS_EXPORT_PORT, RAY_TEMP_DIR, RAY_AUTH_MODE, RAY_AUTH_TOKEN: see common.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=common.sh
. "$here/common.sh"
ensure_token worker

RAY_HEAD_ADDRESS="${RAY_HEAD_ADDRESS:-127.0.0.1:$RAY_PORT}"
RAY_WAIT_S="${RAY_WAIT_S:-120}"

python_bin="$(dirname "$RAY_BIN")/python"
[ -x "$python_bin" ] || python_bin="$(command -v python3)"
# Wait for the head's node to be registered, not only for its GCS to answer: a head that misses
# its registration window is started again as a new cluster, and a worker that joined the first
# one would be refused by the second (WrongClusterID).
wait_for_head() {
    local deadline=$(( $(date +%s) + RAY_WAIT_S ))
    until "$python_bin" -m apex_pong.apex.session wait-nodes "$RAY_HEAD_ADDRESS" 1 --timeout 5 >/dev/null 2>&1; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            log "no registered Ray head at $RAY_HEAD_ADDRESS within ${RAY_WAIT_S}s"
            exit 2
        fi
        sleep 2
    done
}
wait_for_head

# On a busy machine the raylet may miss Ray's fixed 30 s registration window; try again a few
# times (RAY_JOIN_TRIES) before giving up. SIGTERM/SIGINT stop the node and end the loop.
ray_pid=""
stopping=0
stop() {
    stopping=1
    if [ -n "$ray_pid" ]; then kill -TERM "$ray_pid" 2>/dev/null || true; fi
}
trap stop TERM INT
tries=0
while :; do
    log "joining $RAY_HEAD_ADDRESS as $RAY_NODE_IP"
    # shellcheck disable=SC2046,SC2086
    "$RAY_BIN" start \
        --address="$RAY_HEAD_ADDRESS" \
        --node-ip-address="$RAY_NODE_IP" \
        --metrics-export-port="$RAY_METRICS_EXPORT_PORT" \
        --temp-dir="$RAY_TEMP_DIR" \
        --disable-usage-stats \
        --block \
        $(num_cpus_flag) ${RAY_WORKER_ARGS:-} &
    ray_pid=$!
    status=0
    wait "$ray_pid" || status=$?
    while kill -0 "$ray_pid" 2>/dev/null; do wait "$ray_pid" || status=$?; done
    tries=$((tries + 1))
    if [ "$stopping" = 1 ] || [ "$status" = 0 ] || [ "$tries" -ge "${RAY_JOIN_TRIES:-3}" ]; then
        exit "$status"
    fi
    log "ray start exited with $status; trying again ($tries of ${RAY_JOIN_TRIES:-3})"
    sleep 5
    wait_for_head  # the head may have been started again meanwhile
done
