#!/usr/bin/env bash
# Make docker.io/library/python:3.11-slim resolvable locally when no registry can be reached:
# debootstrap a minimal bookworm, import it, build the python stand-in on it and tag it.
# Does nothing when the image already exists (pulled or made before).
set -euo pipefail
ENGINE=${ENGINE:-podman}
TARGET=docker.io/library/python:3.11-slim
here=$(cd "$(dirname "$0")" && pwd)
if $ENGINE image exists "$TARGET" 2>/dev/null; then exit 0; fi
if $ENGINE pull -q "$TARGET" >/dev/null 2>&1; then exit 0; fi
echo "standin_base: $TARGET cannot be pulled; building a local stand-in"
if ! $ENGINE image exists localhost/debian:bookworm-slim; then
  rootfs=$(mktemp -d /var/tmp/gacgn-rootfs.XXXXXX)
  mirror=$(grep -h -o 'http[s]*://[^ ]*debian/*$' /etc/apt/sources.list /etc/apt/sources.list.d/*.sources 2>/dev/null | head -1 || true)
  debootstrap --variant=minbase bookworm "$rootfs" "${mirror:-http://deb.debian.org/debian}" >/dev/null
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb
  mkdir -p "$rootfs"/usr/local/share/ca-certificates
  cp /usr/local/share/ca-certificates/*.crt "$rootfs"/usr/local/share/ca-certificates/ 2>/dev/null || true
  tar -C "$rootfs" -c . | $ENGINE import - localhost/debian:bookworm-slim >/dev/null
  rm -rf "$rootfs"
fi
$ENGINE build -q --format docker -t "$TARGET" -f "$here/python-standin.Dockerfile" "$here" >/dev/null
