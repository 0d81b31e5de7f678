#!/usr/bin/env bash
# Builds statically linked release binaries of clustrace and clustrace-worker and two images
# FROM scratch around them (no base image: the machines have no registry). Prints the images'
# sizes. Usage: deploy/build-images.sh [TAG]   (default tag: latest)
set -euo pipefail
cd "$(dirname "$0")/.."
tag=${1:-latest}
target=x86_64-unknown-linux-gnu
# The images carry stripped binaries, so the release profile's line tables (for profiling on
# the host) are not generated for them.
RUSTFLAGS='-C target-feature=+crt-static' CARGO_PROFILE_RELEASE_DEBUG=false \
    cargo build --release --target "$target" -p clustrace-coordinator -p clustrace-worker
ctx=$(mktemp -d)
trap 'rm -rf "$ctx"' EXIT
for bin in clustrace clustrace-worker; do
    strip -o "$ctx/$bin" "target/$target/release/$bin"
done
docker build --quiet -f deploy/Dockerfile.coordinator -t "clustrace-coordinator:$tag" "$ctx" >/dev/null
docker build --quiet -f deploy/Dockerfile.worker -t "clustrace-worker:$tag" "$ctx" >/dev/null
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep "^clustrace-.*:$tag "
