#!/usr/bin/env bash
# Build apex-pong's cluster image without an image registry, from Debian's packages and the
# Python packages this machine's pip can already reach (e.g. a local wheel cache).
#
#   sudo deploy/offline/build-images.sh [--cache DIR] [--tag TAG] [--root-only]
#   docker-compose -f docker-compose.yml -f deploy/offline/compose.offline.yml up
#
# What it makes (DOCKER_HOST picks the engine, as for `docker` itself): one image for every
# service, apex-pong-offline:TAG: Debian bookworm (minbase) with redis-server, prometheus,
# python3, tini and wget from Debian's packages, plus /venv with apex-pong and what training
# needs (torch CPU, ray[default], ...), installed from a wheelhouse that the host's pip filled,
# and the entrypoint scripts under /app/deploy/entrypoints (user apex, uid 1000).
#
# Steps, each cached under --cache (default ~/.cache/apex-pong/offline-images), so that a second
# run only reinstalls the project's wheel and re-imports:
#   1. debootstrap the root            } run in parallel
#   2. `pip download` the wheelhouse   } (the host's pip; its Python must be the image's minor
#      version, 3.11 on bookworm, so that the cp311 wheels fit)
#   3. chroot pip install --no-index from it, without compiling every module: a warm-up import
#      writes the bytecode of just the modules a node loads
#   4. `docker import` the root (docs, man pages and translations left out).
# --root-only stops after step 3 (no Docker engine needed): the suite runs it in the background
# while its other tests run, and the compose test's own build then only imports the root.
# Only the runtime dependencies are installed: pyproject's list less the ones used only by the
# experiments' plots and statistics (EXCLUDE), and torch without its compiler-only ones
# (networkx, jinja2: torch.compile is not used). Needs root (debootstrap, chroot).
#
# Settings (environment):
#   DEBIAN_MIRROR   the mirror debootstrap uses (default: the first of this machine's apt sources)
#   DEBIAN_SUITE    bookworm
#   TORCH_VERSION   2.13.0 (the CPU wheel); PYTHON: the host Python whose pip fills the wheelhouse
#   EXCLUDE         "matplotlib rliable pandas": pyproject dependencies the image leaves out
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
cache="${HOME:-/root}/.cache/apex-pong/offline-images"
tag="latest"
root_only=""
while [ $# -gt 0 ]; do
    case "$1" in
        --cache) cache="$2"; shift 2 ;;
        --tag) tag="$2"; shift 2 ;;
        --root-only) root_only=1; shift ;;
        -h|--help) sed -n '2,34p' "$0"; exit 0 ;;
        *) echo "build-images.sh: unknown argument $1 (allowed: --cache DIR, --tag TAG, --root-only)" >&2; exit 2 ;;
    esac
done

t_start=$(date +%s)
log() { printf '%s build-images: [%4ss] %s\n' "$(date -u +%H:%M:%S)" "$(( $(date +%s) - t_start ))" "$*" >&2; }
need() {
    command -v "$1" >/dev/null 2>&1 || { echo "build-images.sh: '$1' is missing: apt-get install -y $2" >&2; exit 2; }
}
need debootstrap debootstrap
[ -n "$root_only" ] || need docker docker.io
need chroot coreutils
[ "$(id -u)" = 0 ] || { echo "build-images.sh: run as root (debootstrap and chroot need it)" >&2; exit 2; }

SUITE="${DEBIAN_SUITE:-bookworm}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
PYTHON="${PYTHON:-$(command -v python3)}"
EXCLUDE="${EXCLUDE:-matplotlib rliable pandas}"
if [ -z "${DEBIAN_MIRROR:-}" ]; then
    DEBIAN_MIRROR="$(grep -hs '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}' | grep -v security | head -n1 || true)"
    [ -n "$DEBIAN_MIRROR" ] || DEBIAN_MIRROR="$(grep -hs '^deb ' /etc/apt/sources.list | awk '{print $2}' | head -n1 || true)"
    [ -n "$DEBIAN_MIRROR" ] || DEBIAN_MIRROR="http://deb.debian.org/debian"
fi
py_minor="$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [ "$SUITE" = "bookworm" ] && [ "$py_minor" != "3.11" ]; then
    echo "build-images.sh: $PYTHON is Python $py_minor; bookworm's is 3.11 (set PYTHON to a 3.11)" >&2
    exit 2
fi
# bookworm's python3 (3.11.2); markers such as python_full_version < "3.11.3" are resolved for it.
IMAGE_PYTHON="${IMAGE_PYTHON:-3.11.2}"

mkdir -p "$cache"
base="$cache/root-base"
root="$cache/root"
wheels="$cache/wheelhouse"
packages="python3,python3-venv,ca-certificates,procps,iproute2,tini,wget,redis-server,prometheus"

# The runtime requirements: pyproject's dependencies less EXCLUDE and torch (installed apart).
reqs="$cache/requirements.txt"
"$PYTHON" - "$repo/pyproject.toml" "$EXCLUDE" >"$reqs" <<'PY'
import re, sys, tomllib
deps = tomllib.load(open(sys.argv[1], "rb"))["project"]["dependencies"]
skip = set(sys.argv[2].split()) | {"torch"}
for dep in deps:
    name = re.match(r"[A-Za-z0-9_.-]+", dep).group(0).lower()
    if name not in skip:
        print(dep)
PY
# torch without networkx/jinja2/setuptools (only torch.compile and its tools use them); sympy
# (and its mpmath) stay: torch.optim's Optimizer imports torch._dynamo, which imports sympy, so a
# learner without it fails in its __init__ ("No module named 'sympy'").
torch_reqs="torch==$TORCH_VERSION filelock fsspec typing-extensions sympy mpmath"
stamp="$( { cat "$reqs"; echo "$torch_reqs"; } | sha256sum | cut -c1-16)-$TORCH_VERSION-$IMAGE_PYTHON"

# 1. The Debian root (redis and prometheus from Debian's packages), in the background.
debootstrap_pid=""
if [ ! -e "$base/.apex-pong-complete" ]; then
    rm -rf "$base"
    log "debootstrap $SUITE from $DEBIAN_MIRROR into $base"
    (
        debootstrap --variant=minbase --include="$packages" "$SUITE" "$base" "$DEBIAN_MIRROR" >"$cache/debootstrap.log" 2>&1 \
            || { tail -n 20 "$cache/debootstrap.log" >&2; exit 1; }
        chroot "$base" apt-get clean
        rm -rf "$base/var/lib/apt/lists/"*
        chroot "$base" useradd --create-home --uid 1000 apex
        touch "$base/.apex-pong-complete"
    ) &
    debootstrap_pid=$!
fi

# 2. The project's wheel (every time: a code edit needs no reinstall of the rest) and the
#    wheelhouse, filled by the host's pip (local wheels first, as pip is set up on this machine),
#    kept until the requirements or the torch version change.
project="$cache/project"
rm -rf "$project" "$cache/src"
mkdir -p "$project" "$cache/src"
# Built from a copy, so that the checkout gets no build/ or egg-info.
cp -r "$repo/pyproject.toml" "$repo/README.md" "$repo/apex_pong" "$cache/src/"
"$PYTHON" -m pip wheel -q --no-deps -w "$project" "$cache/src" >"$cache/pip.log" 2>&1 \
    || { tail -n 20 "$cache/pip.log" >&2; exit 1; }
wheel="$(ls "$project"/apex_pong-*.whl | head -n1)"
download() {  # download [pip download args...]
    "$PYTHON" -m pip download -q -d "$wheels" --only-binary=:all: --python-version "$IMAGE_PYTHON" "$@" \
        >>"$cache/pip.log" 2>&1 || { tail -n 20 "$cache/pip.log" >&2; return 1; }
}
if [ ! -e "$wheels/.stamp-$stamp" ]; then
    rm -rf "$wheels"
    mkdir -p "$wheels"
    log "wheelhouse in $wheels (pip download with $PYTHON)"
    # shellcheck disable=SC2086
    download --no-deps $torch_reqs & torch_pid=$!
    download -r "$reqs"
    wait "$torch_pid"
    touch "$wheels/.stamp-$stamp"
    log "wheelhouse ready ($(du -sh "$wheels" | cut -f1))"
fi
if [ -n "$debootstrap_pid" ]; then
    wait "$debootstrap_pid"
    log "debootstrap done"
fi

# 3. The image root: the base (hard links: nothing below changes a file of it in place) plus a
#    venv with the dependencies from the wheelhouse, the project and its entrypoints.
in_root() {  # in_root CMD...: CMD in the image root, without the host's environment (PIP_*, ...)
    chroot "$root" /usr/bin/env -i PATH=/venv/bin:/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LANG=C.UTF-8 "$@"
}
link_wheels() {  # the wheelhouse's wheels into the root (hard links where possible), new ones only
    local f
    for f in "$wheels"/*.whl; do
        [ -e "$root/tmp/wheelhouse/${f##*/}" ] || cp -l "$f" "$root/tmp/wheelhouse/" 2>/dev/null || cp "$f" "$root/tmp/wheelhouse/"
    done
}
pip_in() {  # pip_in ARGS...: the image's pip, from the wheelhouse, compiling nothing
    in_root /venv/bin/pip install -q --no-index --no-cache-dir --no-compile \
        --disable-pip-version-check --find-links /tmp/wheelhouse "$@"
}
if [ ! -e "$root/.stamp-$stamp" ] || [ "$root/.stamp-$stamp" -ot "$base/.apex-pong-complete" ]; then
    rm -rf "$root"
    cp -al "$base" "$root" 2>/dev/null || { rm -rf "$root"; cp -a "$base" "$root"; }
    log "installing torch $TORCH_VERSION, ray and the other dependencies into $root/venv"
    in_root /usr/bin/python3 -m venv /venv  # pip from the venv module's bundled wheel
    mkdir -p "$root/tmp/wheelhouse"
    link_wheels
    cp "$reqs" "$root/tmp/wheelhouse/requirements.txt"
    # shellcheck disable=SC2086
    pip_in --no-deps $torch_reqs >"$cache/chroot-pip.log" 2>&1 || { tail -n 20 "$cache/chroot-pip.log" >&2; exit 1; }
    # The host's pip evaluated some markers with its own Python, so a requirement only the
    # image's Python needs may be missing: fetch each one the image's pip names, and try again.
    for attempt in 1 2 3 4 5 6; do
        if pip_in -r /tmp/wheelhouse/requirements.txt >"$cache/chroot-pip.log" 2>&1; then
            break
        fi
        missing="$(sed -n 's/^ERROR: No matching distribution found for \([^;]*\).*/\1/p' "$cache/chroot-pip.log" | head -n1)"
        if [ -z "$missing" ] || [ "$attempt" = 6 ]; then tail -n 20 "$cache/chroot-pip.log" >&2; exit 1; fi
        log "the image's Python also needs $missing: fetching it"
        download "$missing" || exit 1
        link_wheels
    done
    rm -rf "$root/tmp/wheelhouse"
    touch "$root/.stamp-$stamp"
fi
# The project's sources as installed: a root that already holds these (an earlier run with the
# same code, e.g. --root-only) keeps its install, bytecode and checks.
src_stamp="$(cd "$cache/src" && find . -type f ! -path '*/__pycache__/*' -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -c1-16)"
if [ ! -e "$root/.project-$src_stamp" ]; then
rm -f "$root"/.project-*
mkdir -p "$root/tmp/project"
cp "$wheel" "$root/tmp/project/"
in_root /venv/bin/pip install -q --no-index --no-deps --force-reinstall --no-cache-dir --no-compile \
    "/tmp/project/$(basename "$wheel")" >"$cache/chroot-pip.log" 2>&1 \
    || { tail -n 20 "$cache/chroot-pip.log" >&2; exit 1; }
rm -rf "$root/tmp/project" "$root/app/deploy"
# Bytecode for what a node imports (Ray's processes, the trainer, the actors), written once here
# rather than compiled again by every process of every container; and a check that the image's
# packages import at all.
log "warm-up import (bytecode of the modules a node loads)"
in_root /venv/bin/python -c '
import ray, torch, numpy, gymnasium, redis, msgpack, prometheus_client
import ray.dashboard.dashboard, ray.dashboard.agent, ray._private.log_monitor
import ray.dashboard.modules.reporter.reporter_agent
import apex_pong.cli, apex_pong.apex.runner, apex_pong.apex.actor, apex_pong.apex.learner
import apex_pong.apex.replay_actor, apex_pong.apex.session, apex_pong.telemetry.panel_check
import apex_pong.store.redis_store
' >"$cache/warmup.log" 2>&1 || { tail -n 20 "$cache/warmup.log" >&2; exit 1; }
# And one real learner path (Adam, the fused update, noisy layers) in the image: a dependency that
# torch imports only when it trains is missed by the imports above.
log "check: learner updates in the image"
in_root /venv/bin/apex-pong bench learner --obs state --batch-size 32 --noisy --dueling --threads 1 \
    --seconds 0.2 --rounds 1 --json >>"$cache/warmup.log" 2>&1 || { tail -n 20 "$cache/warmup.log" >&2; exit 1; }
touch "$root/.project-$src_stamp"
else
    log "the root already holds this code (.project-$src_stamp): install, bytecode and checks kept"
fi
rm -rf "$root/app/deploy"
mkdir -p "$root/app/deploy" "$root/app/runs" "$root/tmp/ray" "$root/data" "$root/prometheus"
cp -r "$repo/deploy/entrypoints" "$root/app/deploy/entrypoints"
chmod +x "$root/app/deploy/entrypoints/"*.sh
# A fresh named volume takes its mount point's owner from the image: every service runs as apex.
chown 1000:1000 "$root/app/runs" "$root/tmp/ray" "$root/data" "$root/prometheus"

if [ -n "$root_only" ]; then
    log "done: the root in $root (--root-only: not imported)"
    exit 0
fi

# 4. Import the root as the image.
path_env="PATH=/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
log "docker import apex-pong-offline:$tag ($(du -sh "$root" | cut -f1))"
tar --numeric-owner --exclude=./proc --exclude=./sys --exclude=./dev --exclude=./.stamp-\* --exclude=./.project-\* \
    --exclude=./usr/share/doc --exclude=./usr/share/man --exclude=./usr/share/locale --exclude=./usr/share/info \
    -C "$root" -c . \
    | docker import \
        --change "ENV $path_env" --change "ENV PYTHONUNBUFFERED=1" --change "ENV PYTHONDONTWRITEBYTECODE=1" \
        --change "WORKDIR /app" --change "USER apex" \
        --change 'ENTRYPOINT ["/usr/bin/tini", "--"]' --change 'CMD ["/app/deploy/entrypoints/ray-head.sh"]' \
        - "apex-pong-offline:$tag" >/dev/null
log "done: apex-pong-offline:$tag"
