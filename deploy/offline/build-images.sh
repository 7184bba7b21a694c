#!/usr/bin/env bash
# Build apex-pong's cluster images without an image registry, from Debian's packages and the
# Python packages this machine's pip can already reach (e.g. a local wheel cache).
#
#   sudo deploy/offline/build-images.sh [--cache DIR] [--tag TAG]
#   docker-compose -f docker-compose.yml -f deploy/offline/compose.offline.yml up
#
# What it makes (DOCKER_HOST picks the engine, as for `docker` itself):
#   apex-pong-debian:TAG   Debian bookworm (minbase) with redis-server, prometheus, python3,
#                          tini, wget: the redis and prometheus services run Debian's packages.
#   apex-pong-offline:TAG  the same root plus /venv with apex-pong, torch (CPU) and ray[default],
#                          installed from a wheelhouse that the host's pip filled, and the
#                          entrypoint scripts under /app/deploy/entrypoints (user apex, uid 1000).
#
# Steps, each cached under --cache (default ~/.cache/apex-pong/offline-images) so that a second
# run only re-imports: debootstrap the root; `pip download` the wheelhouse with the host's pip
# (its Python must be the image's, 3.11 on bookworm, so the cp311 wheels fit); chroot pip
# install --no-index from it; `docker import` each root. Needs root (debootstrap, chroot).
#
# Settings (environment):
#   DEBIAN_MIRROR   the mirror debootstrap uses (default: the first of this machine's apt sources)
#   DEBIAN_SUITE    bookworm
#   TORCH_VERSION   2.13.0 (the CPU wheel); PYTHON: the host Python whose pip fills the wheelhouse
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
cache="${HOME:-/root}/.cache/apex-pong/offline-images"
tag="latest"
while [ $# -gt 0 ]; do
    case "$1" in
        --cache) cache="$2"; shift 2 ;;
        --tag) tag="$2"; shift 2 ;;
        -h|--help) sed -n '2,25p' "$0"; exit 0 ;;
        *) echo "build-images.sh: unknown argument $1 (allowed: --cache DIR, --tag TAG)" >&2; exit 2 ;;
    esac
done

log() { printf '%s build-images: %s\n' "$(date -u +%H:%M:%S)" "$*" >&2; }
need() {
    command -v "$1" >/dev/null 2>&1 || { echo "build-images.sh: '$1' is missing: apt-get install -y $2" >&2; exit 2; }
}
need debootstrap debootstrap
need docker docker.io
need chroot coreutils
[ "$(id -u)" = 0 ] || { echo "build-images.sh: run as root (debootstrap and chroot need it)" >&2; exit 2; }

SUITE="${DEBIAN_SUITE:-bookworm}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"
PYTHON="${PYTHON:-$(command -v python3)}"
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

mkdir -p "$cache"
base="$cache/root-base"
apex="$cache/root-apex"
wheels="$cache/wheelhouse"
packages="python3,python3-venv,ca-certificates,procps,iproute2,tini,wget,redis-server,prometheus"

# 1. The Debian root (redis and prometheus from Debian's packages).
if [ ! -e "$base/.apex-pong-complete" ]; then
    rm -rf "$base"
    log "debootstrap $SUITE from $DEBIAN_MIRROR into $base"
    debootstrap --variant=minbase --include="$packages" "$SUITE" "$base" "$DEBIAN_MIRROR" >"$cache/debootstrap.log" 2>&1 \
        || { tail -n 20 "$cache/debootstrap.log" >&2; exit 1; }
    chroot "$base" apt-get clean
    rm -rf "$base/var/lib/apt/lists/"*
    chroot "$base" useradd --create-home --uid 1000 apex
    touch "$base/.apex-pong-complete"
fi

# 2. The project's wheel (every time: a code edit needs no reinstall of the rest) and the
#    wheelhouse of its dependencies, filled by the host's pip (local wheels first, as pip is set
#    up on this machine), kept until pyproject.toml or the torch version changes.
project="$cache/project"
rm -rf "$project" "$cache/src"
mkdir -p "$project" "$cache/src"
# Built from a copy, so that the checkout gets no build/ or egg-info.
cp -r "$repo/pyproject.toml" "$repo/README.md" "$repo/apex_pong" "$cache/src/"
"$PYTHON" -m pip wheel -q --no-deps -w "$project" "$cache/src" >"$cache/pip.log" 2>&1 \
    || { tail -n 20 "$cache/pip.log" >&2; exit 1; }
wheel="$(ls "$project"/apex_pong-*.whl | head -n1)"
image_python="$(chroot "$base" python3 -c 'import platform; print(platform.python_version())')"
stamp="$(sha256sum "$repo/pyproject.toml" | cut -c1-16)-$TORCH_VERSION-$image_python"
if [ ! -e "$wheels/.stamp-$stamp" ]; then
    rm -rf "$wheels"
    mkdir -p "$wheels"
    log "wheelhouse in $wheels (pip download with $PYTHON)"
    # Resolved for the image's own Python (markers such as python_full_version < "3.11.3").
    "$PYTHON" -m pip download -q -d "$wheels" --only-binary=:all: --python-version "$image_python" \
        "torch==$TORCH_VERSION" "$wheel" >>"$cache/pip.log" 2>&1 \
        || { tail -n 20 "$cache/pip.log" >&2; exit 1; }
    rm -f "$wheels"/apex_pong-*.whl
    touch "$wheels/.stamp-$stamp"
fi

# 3. The apex-pong root: the base plus a venv (dependencies from the wheelhouse), the project
#    and its entrypoints.
if [ ! -e "$apex/.stamp-$stamp" ] || [ "$apex/.stamp-$stamp" -ot "$base/.apex-pong-complete" ]; then
    rm -rf "$apex"
    cp -a "$base" "$apex"
    log "installing torch $TORCH_VERSION, ray and the other dependencies into $apex/venv"
    chroot "$apex" python3 -m venv /venv
    mkdir -p "$apex/tmp/wheelhouse"
    cp "$wheels"/*.whl "$wheel" "$apex/tmp/wheelhouse/"
    # The host's pip evaluated the markers with its own Python (e.g. python_full_version <
    # "3.11.3"), so a requirement only the image's Python needs may be missing: fetch each one
    # the image's pip names with the host's pip, and try again.
    for attempt in 1 2 3 4 5 6; do
        if chroot "$apex" /venv/bin/pip install -q --no-index --no-cache-dir --find-links /tmp/wheelhouse \
            "torch==$TORCH_VERSION" "/tmp/wheelhouse/$(basename "$wheel")" >"$cache/chroot-pip.log" 2>&1; then
            break
        fi
        missing="$(sed -n 's/^ERROR: No matching distribution found for \([^;]*\).*/\1/p' "$cache/chroot-pip.log" | head -n1)"
        if [ -z "$missing" ] || [ "$attempt" = 6 ]; then tail -n 20 "$cache/chroot-pip.log" >&2; exit 1; fi
        log "the image's Python also needs $missing: fetching it"
        "$PYTHON" -m pip download -q -d "$wheels" --only-binary=:all: --python-version "$image_python" \
            "$missing" >>"$cache/pip.log" 2>&1 || { tail -n 20 "$cache/pip.log" >&2; exit 1; }
        cp "$wheels"/*.whl "$apex/tmp/wheelhouse/"
    done
    rm -rf "$apex/tmp/wheelhouse"
    touch "$apex/.stamp-$stamp"
fi
mkdir -p "$apex/tmp/project"
cp "$wheel" "$apex/tmp/project/"
chroot "$apex" /venv/bin/pip install -q --no-index --no-deps --force-reinstall --no-cache-dir \
    "/tmp/project/$(basename "$wheel")" >"$cache/chroot-pip.log" 2>&1 \
    || { tail -n 20 "$cache/chroot-pip.log" >&2; exit 1; }
rm -rf "$apex/tmp/project" "$apex/app/deploy"
mkdir -p "$apex/app/deploy" "$apex/app/runs" "$apex/tmp/ray"
cp -r "$repo/deploy/entrypoints" "$apex/app/deploy/entrypoints"
chmod +x "$apex/app/deploy/entrypoints/"*.sh
chown -R 1000:1000 "$apex/app/runs" "$apex/tmp/ray"

# 4. Import both roots as images.
path_env="PATH=/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
import_root() {  # import_root ROOT IMAGE CHANGES...
    local root="$1" image="$2"
    shift 2
    log "docker import $image"
    tar --numeric-owner --exclude=./proc --exclude=./sys --exclude=./dev -C "$root" -c . \
        | docker import "$@" - "$image" >/dev/null
}
import_root "$base" "apex-pong-debian:$tag" --change "ENV $path_env" --change "WORKDIR /data"
import_root "$apex" "apex-pong-offline:$tag" \
    --change "ENV $path_env" --change "ENV PYTHONUNBUFFERED=1" --change "ENV PYTHONDONTWRITEBYTECODE=1" \
    --change "WORKDIR /app" --change "USER apex" \
    --change 'ENTRYPOINT ["/usr/bin/tini", "--"]' --change 'CMD ["/app/deploy/entrypoints/ray-head.sh"]'
log "done: apex-pong-debian:$tag, apex-pong-offline:$tag"
