#!/usr/bin/env bash
# A local Debian bookworm base image for the Dockerfile's BASE_IMAGE, made without Docker Hub:
#   deploy/docker/debian-base.sh [TAG]        (root; needs debootstrap and a running dockerd)
#   docker build --build-arg BASE_IMAGE=llmi3d-base:bookworm ...
# It holds python3 + python3-venv (Python 3.11) and this machine's CA bundle, which pip inside the
# build needs where TLS is intercepted. Built once: an existing TAG is reused.
set -euo pipefail
tag=${1:-llmi3d-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
ca_bundle=${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}

if docker image inspect "$tag" >/dev/null 2>&1; then
  echo "base image $tag exists: reused"
  exit 0
fi
root=$(mktemp -d /var/tmp/llmi3d-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv bookworm "$root" "$mirror"
install -D -m 0644 "$ca_bundle" "$root/etc/ssl/certs/ca-certificates.crt"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar --numeric-owner -C "$root" -c . | docker import \
  --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt' \
  --change 'CMD ["/bin/bash"]' - "$tag"
echo "base image $tag built"
