# Shared by the entrypoints (sourced, not run). Settings come from the environment so that the
# same scripts serve docker-compose.yml and a shell on localhost; every default binds 127.0.0.1.

# Ray's token authentication (Ray 2.60 turns it on by default): every node and client of one
# cluster must present the same token. Pass it as RAY_AUTH_TOKEN (compose does, from your shell
# or .env) or as a file in RAY_AUTH_TOKEN_PATH; otherwise Ray's own ~/.ray/auth_token is used.
# With none of these, the head writes a fresh token to $RAY_TEMP_DIR/auth_token (mode 600) and
# a worker on the same machine picks it up from there: a cluster on localhost needs no setup,
# and nothing is written into ~/.ray.
export RAY_AUTH_MODE="${RAY_AUTH_MODE:-token}"
RAY_TEMP_DIR="${RAY_TEMP_DIR:-/tmp/ray}"
LOCAL_TOKEN_FILE="$RAY_TEMP_DIR/auth_token"

have_token() {
    [ -n "${RAY_AUTH_TOKEN:-}" ] && return 0
    [ -n "${RAY_AUTH_TOKEN_PATH:-}" ] && [ -s "$RAY_AUTH_TOKEN_PATH" ] && return 0
    [ -s "$HOME/.ray/auth_token" ] && return 0
    return 1
}

# ensure_token head|worker
ensure_token() {
    [ "$RAY_AUTH_MODE" = "token" ] || return 0
    if have_token; then
        [ -n "${RAY_AUTH_TOKEN:-}" ] && export RAY_AUTH_TOKEN
        return 0
    fi
    if [ ! -s "$LOCAL_TOKEN_FILE" ]; then
        if [ "$1" != "head" ]; then
            log "token authentication is on but no token: set RAY_AUTH_TOKEN to the head's token"
            exit 2
        fi
        mkdir -p "$RAY_TEMP_DIR"
        (umask 077 && od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$LOCAL_TOKEN_FILE")
        log "generated a Ray auth token in $LOCAL_TOKEN_FILE"
    fi
    export RAY_AUTH_TOKEN_PATH="$LOCAL_TOKEN_FILE"
}

# Token auth covers Ray's metrics endpoints too: a scrape without the token gets 401. The head
# copies the cluster's token to $RAY_TEMP_DIR/metrics_token for Prometheus, which sends it as a
# Bearer token (deploy/prometheus/prometheus.yml; compose mounts the temp dir into Prometheus
# read-only). The file is readable by this user and its group only (compose adds Prometheus to
# that group), and written under another name first, then renamed.
write_metrics_token() {
    [ "$RAY_AUTH_MODE" = "token" ] || return 0
    local out="$RAY_TEMP_DIR/metrics_token" tmp
    tmp="$RAY_TEMP_DIR/.metrics_token.$$"
    mkdir -p "$RAY_TEMP_DIR"
    (
        umask 037
        if [ -n "${RAY_AUTH_TOKEN:-}" ]; then
            printf '%s' "$RAY_AUTH_TOKEN"
        elif [ -n "${RAY_AUTH_TOKEN_PATH:-}" ]; then
            tr -d ' \n' < "$RAY_AUTH_TOKEN_PATH"
        else
            tr -d ' \n' < "$HOME/.ray/auth_token"
        fi > "$tmp"
    )
    chmod 640 "$tmp"
    mv -f "$tmp" "$out"
}

# Where this node's Ray listens and how others reach it. On localhost both are 127.0.0.1; in a
# container RAY_NODE_IP is the container's address on the compose network.
RAY_NODE_IP="${RAY_NODE_IP:-127.0.0.1}"
if [ "$RAY_NODE_IP" = "auto" ]; then
    RAY_NODE_IP="$(hostname -i | awk '{print $1}')"
fi
if [ "$RAY_NODE_IP" = "127.0.0.1" ]; then
    # Ray 2.60 maps a loopback node address to the host's routable one (and listens there)
    # unless this is 0: on localhost every Ray server stays on 127.0.0.1.
    export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
fi
RAY_PORT="${RAY_PORT:-6379}"
# A fixed port for the node's Prometheus endpoint, listed in Ray's service-discovery file.
RAY_METRICS_EXPORT_PORT="${RAY_METRICS_EXPORT_PORT:-8080}"

log() { printf '%s %s: %s\n' "$(date -u +%H:%M:%S)" "$(basename "$0")" "$*" >&2; }

# Run `ray` from the project's virtual environment when there is one (localhost), else PATH.
RAY_BIN="${RAY_BIN:-$(command -v ray || true)}"
if [ -z "$RAY_BIN" ]; then
    log "no 'ray' on PATH: pip install 'ray[default]' (or activate the project's venv)"
    exit 2
fi

num_cpus_flag() {
    # RAY_NUM_CPUS unset: let Ray count the cores.
    if [ -n "${RAY_NUM_CPUS:-}" ]; then
        printf -- '--num-cpus=%s' "$RAY_NUM_CPUS"
    fi
}
