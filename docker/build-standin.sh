#!/usr/bin/env bash
# Build the dualcan image with podman where the registry's base image cannot be pulled.
#
# The Dockerfile's base is the official python:3.11-slim-bookworm. This script makes a
# local STAND-IN for it: a Debian bookworm root file system with Debian's python3.11 (the
# same Python minor version), pip, and `python` on PATH, made by mmdebstrap and imported
# into podman. It is not the official image (Debian's Python, not python.org's build), so
# use it to build and check the image on a machine without registry access, not to ship.
#
#   docker/build-standin.sh                  # base (once) + image dualcan:0.1.0
#   docker/build-standin.sh --rebuild-base   # make the base again
#
# pip inside the build reaches the package index with the host's trust store (a TLS-
# inspecting proxy needs it): --ca-dir (default /etc/ssl/certs) is mounted read-only into
# the build only, and pip is pointed at its ca-certificates.crt. Nothing of it is kept in
# the image. On a machine without systemd whose limits cannot be raised, point
# CONTAINERS_CONF at docker/podman/containers.conf first (see docker/README.md).
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
tag="dualcan:0.1.0"
base="localhost/dualcan-base:3.11-bookworm"
suite="bookworm"
python_minor="3.11"
ca_dir="/etc/ssl/certs"
rebuild_base=0
base_only=0

usage() {
    cat <<EOF
usage: $(basename "$0") [--tag TAG] [--base TAG] [--rebuild-base] [--base-only] [--ca-dir DIR]

Builds the stand-in base image $base (mmdebstrap, Debian $suite, python$python_minor)
if podman has none, then the dualcan image from docker/Dockerfile on it.

  --tag TAG        the image to build (default $tag)
  --base TAG       the stand-in base image (default $base)
  --rebuild-base   make the base again even if podman has it
  --base-only      make the base, build no image
  --ca-dir DIR     the host's CA directory for pip in the build (default $ca_dir;
                   its ca-certificates.crt is used; skipped if absent)
EOF
}

die() {
    echo "build-standin.sh: $*" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
        --tag) [ $# -ge 2 ] || die "--tag needs a value"; tag="$2"; shift 2 ;;
        --base) [ $# -ge 2 ] || die "--base needs a value"; base="$2"; shift 2 ;;
        --ca-dir) [ $# -ge 2 ] || die "--ca-dir needs a value"; ca_dir="$2"; shift 2 ;;
        --rebuild-base) rebuild_base=1; shift ;;
        --base-only) base_only=1; shift ;;
        -h | --help) usage; exit 0 ;;
        *) usage >&2; die "unknown argument: $1" ;;
    esac
done

command -v podman >/dev/null 2>&1 || die "podman not found (apt-get install podman)"

make_base() {
    command -v mmdebstrap >/dev/null 2>&1 || die "mmdebstrap not found (apt-get install mmdebstrap)"
    echo "build-standin.sh: making the stand-in base $base (Debian $suite, python$python_minor)"
    # Like the official image: `python` and `pip` on PATH, pip free to install system-wide
    # (Debian marks its Python externally managed; the official image's is not).
    # The hooks' "$1" is the new root, expanded by mmdebstrap, not here.
    # shellcheck disable=SC2016
    mmdebstrap --quiet --variant=minbase \
        --include=python3,python3-pip,python-is-python3 \
        --customize-hook="test -x \"\$1/usr/bin/python$python_minor\"" \
        --customize-hook='rm -f "$1"/usr/lib/python3*/EXTERNALLY-MANAGED' \
        --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*' \
        "$suite" - |
        podman import \
            --change 'CMD ["python3"]' \
            --change "LABEL org.opencontainers.image.description=\"local stand-in for python:$python_minor-slim-$suite (Debian's python$python_minor, mmdebstrap)\"" \
            - "$base" >/dev/null
}

if [ "$rebuild_base" = 1 ] || ! podman image exists "$base"; then
    make_base
fi
[ "$base_only" = 1 ] && exit 0

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
mounts=()
if [ -f "$ca_dir/ca-certificates.crt" ]; then
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$work/pip.conf"
    mounts=(--volume "$ca_dir:/etc/ssl/certs:ro" --volume "$work/pip.conf:/etc/pip.conf:ro")
fi

previous="$(podman image inspect --format '{{.Id}}' "$tag" 2>/dev/null || true)"
# --format docker keeps the HEALTHCHECK (OCI images have none); chroot isolation and the
# host network are what builds inside a VM or a container need.
podman build --format docker --isolation chroot --network host \
    --build-arg "BASE_IMAGE=$base" "${mounts[@]}" \
    --file "$here/Dockerfile" --tag "$tag" "$root"
# The image the tag named before is left without a name: remove it (if nothing uses it).
current="$(podman image inspect --format '{{.Id}}' "$tag")"
if [ -n "$previous" ] && [ "$previous" != "$current" ]; then
    if [ -z "$(podman image inspect --format '{{join .RepoTags ""}}' "$previous" 2>/dev/null)" ]; then
        podman rmi "$previous" >/dev/null 2>&1 || true
    fi
fi
