#!/usr/bin/env bash
# A private Docker engine inside a network namespace of its own: its bridge networks, containers
# and published ports exist only in that namespace, and no traffic leaves it.
#
#   sudo deploy/offline/dockerd-netns.sh start DIR [NAME]   # prints: export DOCKER_HOST=unix://DIR/docker.sock
#   sudo deploy/offline/dockerd-netns.sh stop DIR [NAME]    # stops the engine, deletes the namespace
#   sudo deploy/offline/dockerd-netns.sh exec DIR [NAME] -- CMD...   # CMD in that namespace
#
# DIR holds the engine's data root, exec root, socket, pid file and log (keep its path short:
# Unix socket paths are limited to about 107 bytes). NAME defaults to apex-pong-docker.
# The engine runs with --iptables=false --ip-masq=false, so it changes nothing on the host.
# It is started with `nsenter --net=...` rather than `ip netns exec`, which also remounts /sys
# and so hides the cgroup mounts dockerd needs.
set -euo pipefail
cmd="${1:-}"
dir="${2:-}"
name="${3:-apex-pong-docker}"
if [ -z "$cmd" ] || [ -z "$dir" ]; then
    echo "usage: dockerd-netns.sh start|stop|exec DIR [NAME] [-- CMD...]" >&2
    exit 2
fi
case "$name" in --) name="apex-pong-docker" ;; esac
ns="/var/run/netns/$name"
sock="$dir/docker.sock"
pidfile="$dir/dockerd.pid"

case "$cmd" in
start)
    command -v dockerd >/dev/null || { echo "dockerd-netns.sh: no dockerd: apt-get install -y docker.io" >&2; exit 2; }
    mkdir -p "$dir/data" "$dir/exec"
    if [ ! -e "$ns" ]; then
        ip netns add "$name"
    fi
    ip -n "$name" link set lo up
    nsenter --net="$ns" dockerd \
        --data-root "$dir/data" --exec-root "$dir/exec" --pidfile "$pidfile" \
        -H "unix://$sock" --iptables=false --ip-masq=false \
        >"$dir/dockerd.log" 2>&1 &
    for _ in $(seq 1 120); do
        if DOCKER_HOST="unix://$sock" docker version >/dev/null 2>&1; then
            echo "export DOCKER_HOST=unix://$sock"
            exit 0
        fi
        sleep 0.5
    done
    echo "dockerd-netns.sh: the engine did not answer within 60 s; see $dir/dockerd.log" >&2
    tail -n 20 "$dir/dockerd.log" >&2 || true
    exit 1
    ;;
stop)
    if [ -s "$pidfile" ]; then
        pid="$(cat "$pidfile")"
        kill -TERM "$pid" 2>/dev/null || true
        for _ in $(seq 1 60); do
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.5
        done
        kill -KILL "$pid" 2>/dev/null || true
    fi
    # Anything still in the namespace (a container's process, a shim) goes with it.
    if [ -e "$ns" ]; then
        for pid in $(ip netns pids "$name" 2>/dev/null); do kill -KILL "$pid" 2>/dev/null || true; done
        ip netns del "$name" || true
    fi
    # Mounts the engine left under its roots (overlay layers, shm) block removing DIR.
    grep -o " $dir/[^ ]*" /proc/mounts | sort -r | while read -r m; do umount -l "$m" 2>/dev/null || true; done
    ;;
exec)
    shift 2
    if [ $# -gt 0 ] && [ "$1" != "--" ]; then shift; fi  # NAME
    if [ "${1:-}" = "--" ]; then shift; fi
    exec nsenter --net="$ns" env DOCKER_HOST="unix://$sock" "$@"
    ;;
*)
    echo "dockerd-netns.sh: unknown command $cmd (allowed: start, stop, exec)" >&2
    exit 2
    ;;
esac
