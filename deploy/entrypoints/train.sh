#!/usr/bin/env bash
# Run `apex-pong train` against a running Ray cluster (or sequentially with APEX_NUM_ACTORS=0).
# Extra arguments are passed to `apex-pong train` after the ones built here, so they win.
#
# Environment:
#   RAY_ADDRESS=auto          Ray cluster to join (ignored when APEX_NUM_ACTORS=0)
#   APEX_NUM_ACTORS=2         Ape-X actors (0: sequential, no Ray)
#   APEX_ALGO=dqn             dqn or noisy
#   APEX_ENV_STEPS=1000000    budget in env steps
#   APEX_METRICS_PORT=8000    the exporter Prometheus scrapes
#   APEX_METRICS_HOST=127.0.0.1  its bind address (compose: 0.0.0.0 inside the container network)
#   APEX_RUN_DIR              run directory (unset: runs/<preset>__<algo>__<seed>__<time>)
#   APEX_REDIS_URL            keep the run's weights and episode stream there (compose: redis://redis:6379/0)
#   APEX_TRAIN_ARGS           more flags, word-split (e.g. "--obs state --env-preset changing")
#   APEX_WAIT_WORKERS=0       wait until this many worker nodes joined before training, so that
#                             the actors are placed on them (compose: the number of workers)
#   APEX_WAIT_S=300           how long to wait for them
set -euo pipefail

APEX_BIN="${APEX_BIN:-$(command -v apex-pong || true)}"
if [ -z "$APEX_BIN" ]; then
    echo "train.sh: no 'apex-pong' on PATH: pip install -e . (or activate the project's venv)" >&2
    exit 2
fi

num_actors="${APEX_NUM_ACTORS:-2}"
args=(train
    --algo "${APEX_ALGO:-dqn}"
    --num-actors "$num_actors"
    --env-steps "${APEX_ENV_STEPS:-1000000}"
    --metrics-port "${APEX_METRICS_PORT:-8000}"
    --metrics-host "${APEX_METRICS_HOST:-127.0.0.1}")
if [ "$num_actors" != "0" ]; then
    args+=(--ray-address "${RAY_ADDRESS:-auto}")
fi
if [ -n "${APEX_RUN_DIR:-}" ]; then
    args+=(--run-dir "$APEX_RUN_DIR")
fi
if [ -n "${APEX_REDIS_URL:-}" ]; then
    args+=(--redis-url "$APEX_REDIS_URL")
fi
if [ "$num_actors" != "0" ] && [ "${APEX_WAIT_WORKERS:-0}" != "0" ]; then
    python_bin="$(dirname "$APEX_BIN")/python"
    [ -x "$python_bin" ] || python_bin="$(command -v python3)"
    "$python_bin" -m apex_pong.apex.session wait-nodes "${RAY_ADDRESS:-auto}" \
        "$(( APEX_WAIT_WORKERS + 1 ))" --timeout "${APEX_WAIT_S:-300}"
fi
# shellcheck disable=SC2206
extra=(${APEX_TRAIN_ARGS:-})

# The command as run, but a password in a URL (redis://:PASSWORD@host) is shown as ***.
shown="$APEX_BIN ${args[*]} ${extra[*]} $*"
echo "train.sh: $(printf '%s' "$shown" | sed -E 's#(://[^:/@[:space:]]*):[^@[:space:]]*@#\1:***@#g')" >&2
exec "$APEX_BIN" "${args[@]}" "${extra[@]}" "$@"
