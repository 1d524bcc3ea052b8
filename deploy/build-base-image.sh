#!/usr/bin/env bash
# Build a base image for deploy/Dockerfile on a Docker host that cannot pull from any
# registry. Prints the tag to use as BASE_IMAGE on the last line of stdout (progress
# goes to stderr), so callers can write BASE_IMAGE=$(deploy/build-base-image.sh).
#
# Two images, each built only when missing:
#   pathfarm/os:bookworm-HASH  Debian bookworm minbase made with debootstrap, its updates
#                              and security fixes applied, and `docker import`: python3,
#                              libllvm19, libatomic1, libtbb12, redis. HASH covers
#                              OS_PACKAGES and the update sources: a package added here
#                              makes a new image, where a fixed tag kept the old one without
#                              it. Fixes published later: `docker rmi` the image, and the
#                              next build makes it anew with them.
#   pathfarm/base:deps-HASH    that plus /opt/venv holding the project's dependencies,
#                              installed with --no-index from a wheelhouse. HASH covers
#                              the dependency lists and the OS image, so a new dependency
#                              makes a new image and every other edit reuses the old one.
# Containers built on it never reach a package registry.
set -euo pipefail
cd "$(dirname "$0")/.."

MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
SECURITY_MIRROR=${DEBIAN_SECURITY_MIRROR:-http://deb.debian.org/debian-security}
# debootstrap installs bookworm as released; its point-release and security fixes come
# from these suites, applied once when the OS image is built.
UPDATE_SOURCES="deb $MIRROR bookworm main
deb $MIRROR bookworm-updates main
deb $SECURITY_MIRROR bookworm-security main"
# What the stages need at run time: Dr.Jit aborts inside LLVM 14/15 and needs
# libatomic; libtbb12 is numba's TBB threading layer (the filter runs two components
# at once); redis-server serves the compose file's redis from this same image.
OS_PACKAGES=python3,python3-venv,libatomic1,libllvm19,libtbb12,ca-certificates,redis-server
OS_IMAGE=pathfarm/os:bookworm-$(printf '%s\n%s' "$OS_PACKAGES" "$UPDATE_SOURCES" | sha1sum | cut -c1-8)
WHEELHOUSE=deploy/wheelhouse
HOST_PYTHON=${HOST_PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}

log() { echo "build-base-image: $*" >&2; }

# The runtime dependencies, the build backend that `pip install .` needs (the image
# installs the project without an index) and what only the image needs (flower, for
# the compose file's optional profile).
requirements() {
  "$HOST_PYTHON" -c '
import tomllib
project = tomllib.load(open("pyproject.toml", "rb"))
image_only = [line.strip() for line in open("deploy/image-requirements.txt") if line.strip()]
print("\n".join(sorted(project["project"]["dependencies"]) + sorted(project["build-system"]["requires"])
                + ["wheel"] + image_only))'
}

deps_hash=$( (requirements; cat constraints.txt; echo "$OS_IMAGE") | sha1sum | cut -c1-12)
BASE_IMAGE=pathfarm/base:deps-$deps_hash

if docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  echo "$BASE_IMAGE"
  exit 0
fi

if ! docker image inspect "$OS_IMAGE" >/dev/null 2>&1; then
  command -v debootstrap >/dev/null || { log "debootstrap is missing (make setup installs it)"; exit 1; }
  [ "$(id -u)" = 0 ] || { log "debootstrap makes a root file system and needs root: run this (or compose.sh) as root or with sudo"; exit 1; }
  root=$(mktemp -d /var/tmp/pathfarm-rootfs.XXXXXX)
  trap 'rm -rf "$root"' EXIT
  log "debootstrap bookworm into $root"
  debootstrap --variant=minbase --include="$OS_PACKAGES" bookworm "$root" "$MIRROR" >&2
  log "applying bookworm-updates and bookworm-security"
  echo "$UPDATE_SOURCES" > "$root/etc/apt/sources.list"
  mount -t proc proc "$root/proc"
  trap 'umount -l "$root/proc" 2>/dev/null; rm -rf --one-file-system "$root"' EXIT
  chroot "$root" apt-get -q update >&2
  chroot "$root" env DEBIAN_FRONTEND=noninteractive apt-get -q -y upgrade >&2
  chroot "$root" apt-get clean
  umount "$root/proc"
  # An image needs no apt lists, package caches or docs.
  rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb \
         "$root"/usr/share/doc/* "$root"/usr/share/man/*
  log "docker import $OS_IMAGE"
  tar -C "$root" -c . | docker import \
      --change 'ENV LANG=C.UTF-8' \
      --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      --change 'CMD ["/bin/bash"]' \
      - "$OS_IMAGE" >&2
  rm -rf "$root"
  trap - EXIT
fi

# Wheels resolved by the image's own interpreter, not the host's: environment markers
# (python_full_version < "3.11.3", say) must be judged for bookworm's CPython 3.11.2,
# which `pip download --python-version` does not do. That throwaway container uses the
# host's network and the host's CA bundle (mounted, never copied into an image); the
# versions are those of constraints.txt, which `make setup` installs too. pip keeps the
# files it already has, so a second run downloads only what changed.
log "downloading wheels into $WHEELHOUSE"
mkdir -p "$WHEELHOUSE"
requirements > "$WHEELHOUSE/requirements.txt"
grep -v '^#' constraints.txt > "$WHEELHOUSE/constraints.txt"
docker run --rm --network host \
  -v "$PWD/$WHEELHOUSE:/wheelhouse" \
  -v "${HOST_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}:/etc/ssl/certs/host-ca.crt:ro" \
  -e PIP_CERT=/etc/ssl/certs/host-ca.crt -e PIP_DISABLE_PIP_VERSION_CHECK=1 \
  "$OS_IMAGE" sh -c 'python3 -m venv /tmp/venv && /tmp/venv/bin/pip download -q --dest /wheelhouse \
      --only-binary=:all: -r /wheelhouse/requirements.txt -c /wheelhouse/constraints.txt' >&2

# Installed in a container with no network at all, which proves the image needs no
# index; `docker commit` rather than a Dockerfile so the wheels never become a layer.
log "installing the dependencies into $BASE_IMAGE"
builder=pathfarm-base-build-$$
trap 'docker rm -f "$builder" >/dev/null 2>&1 || true' EXIT
docker run --name "$builder" --network none -v "$PWD/$WHEELHOUSE:/wheelhouse:ro" "$OS_IMAGE" \
  sh -c 'python3 -m venv /opt/venv && /opt/venv/bin/pip install -q --no-cache-dir --no-index \
      --find-links /wheelhouse -r /wheelhouse/requirements.txt -c /wheelhouse/constraints.txt' >&2
docker commit \
  --change 'ENV VIRTUAL_ENV=/opt/venv' \
  --change 'ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/bash"]' \
  "$builder" "$BASE_IMAGE" >&2
docker rm "$builder" >/dev/null
trap - EXIT
# Base and OS images of older lists are superseded (one still in use stays).
for old in $( (docker images --format '{{.Repository}}:{{.Tag}}' pathfarm/base
              docker images --format '{{.Repository}}:{{.Tag}}' pathfarm/os) | grep -v -x -F -e "$BASE_IMAGE" -e "$OS_IMAGE"); do
  docker rmi "$old" >/dev/null 2>&1 || true
done
echo "$BASE_IMAGE"
