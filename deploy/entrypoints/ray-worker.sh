#!/usr/bin/env bash
# Join a Ray cluster as a worker node (actors run here) and stay in the foreground.
# Scale with `docker compose up --scale ray-worker=N`.
#
# Environment:
#   RAY_HEAD_ADDRESS=127.0.0.1:6379  the head's GCS address (compose: ray-head:6379)
#   RAY_NODE_IP=127.0.0.1            this node's address ("auto": the container's address)
#   RAY_WAIT_S=120                   how long to wait for the head
#   RAY_WORKER_ARGS                  more flags for `ray start`, word-split
#   RAY_NUM_CPUS, RAY_METRICS_EXPORT_PORT, RAY_TEMP_DIR, RAY_AUTH_MODE, RAY_AUTH_TOKEN: see common.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# shellcheck source=common.sh
. "$here/common.sh"
ensure_token worker

RAY_HEAD_ADDRESS="${RAY_HEAD_ADDRESS:-127.0.0.1:$RAY_PORT}"
RAY_WAIT_S="${RAY_WAIT_S:-120}"

deadline=$(( $(date +%s) + RAY_WAIT_S ))
until "$RAY_BIN" health-check --address "$RAY_HEAD_ADDRESS" >/dev/null 2>&1; do
    if [ "$(date +%s)" -ge "$deadline" ]; then
        log "no Ray head answered at $RAY_HEAD_ADDRESS within ${RAY_WAIT_S}s"
        exit 2
    fi
    sleep 2
done

log "joining $RAY_HEAD_ADDRESS as $RAY_NODE_IP"
# shellcheck disable=SC2046,SC2086
exec "$RAY_BIN" start \
    --address="$RAY_HEAD_ADDRESS" \
    --node-ip-address="$RAY_NODE_IP" \
    --metrics-export-port="$RAY_METRICS_EXPORT_PORT" \
    --temp-dir="$RAY_TEMP_DIR" \
    --disable-usage-stats \
    --block \
    $(num_cpus_flag) ${RAY_WORKER_ARGS:-}
