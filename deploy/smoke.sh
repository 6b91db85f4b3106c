#!/usr/bin/env bash
# Build the server and client images, run them end to end, check, tear down.
#
#   bash deploy/smoke.sh            (after bash .ci/setup: the local render uses .venv)
#
# 1. The engine: docker when a Docker engine answers, else podman (as root, runc,
#    cgroupfs, host networking: what works on machines without a Docker engine).
# 2. The base image (debian:bookworm-slim): used when present or pullable; otherwise
#    built here with debootstrap and imported under that name (an air-gapped build).
# 3. Both images from a context of the checkout's files (tracked and untracked, not
#    ignored); with podman, pip trusts the host's CA bundle (mounted, PIP_CERT).
# 4. The server container on a free loopback port with a token and a named volume;
#    a photo uploaded with curl; the job followed; the client container renders the
#    dataset from the server (quad and terrain); the host renders the same URL with its
#    own wavetex; the frames must agree (quad: float readback within 1e-5 of the range;
#    terrain: 8-bit pixels within 1).
# Containers, the volume and the images are removed on exit, failed or not
# (KEEP_IMAGES=1 keeps the images for a faster next run).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
BASE=${WAVETEX_BASE:-debian:bookworm-slim}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
TAG=smoke-$$
SERVER_IMAGE=localhost/wavetex-server:$TAG
CLIENT_IMAGE=localhost/wavetex-client:$TAG
NAME=wavetex-smoke-$$
VOLUME=wavetex-smoke-data-$$
TOKEN=smoke-$RANDOM$RANDOM
WORK=$(mktemp -d)
started=$(date +%s)

log() { echo "[smoke $(($(date +%s) - started))s] $*" >&2; }
fail() { log "FAILED: $*"; exit 1; }

[ -x "$PY" ] || fail "$PY not found: run bash .ci/setup first"

if command -v docker >/dev/null && docker info >/dev/null 2>&1; then
  ENGINE=(docker)
  BUILD_MOUNTS=()
  BASE_REF=$BASE
else
  command -v podman >/dev/null || fail "neither a Docker engine nor podman (apt-get install podman runc)"
  cat > "$WORK/containers.conf" <<'CONF'
[containers]
default_ulimits = []
[engine]
cgroup_manager = "cgroupfs"
runtime = "runc"
events_logger = "file"
CONF
  export CONTAINERS_CONF=$WORK/containers.conf
  ENGINE=(podman)
  BUILD_MOUNTS=(-v /etc/ssl/certs:/run/host-certs:ro --build-arg PIP_CERT=/run/host-certs/ca-certificates.crt)
  case "$BASE" in */*) BASE_REF=$BASE ;; *) BASE_REF=docker.io/library/$BASE ;; esac
fi
log "engine: ${ENGINE[*]}"

cleanup() {
  status=$?
  "${ENGINE[@]}" rm -f "$NAME" >/dev/null 2>&1 || true
  "${ENGINE[@]}" volume rm -f "$VOLUME" >/dev/null 2>&1 || true
  if [ -z "${KEEP_IMAGES:-}" ]; then
    "${ENGINE[@]}" rmi -f "$SERVER_IMAGE" "$CLIENT_IMAGE" >/dev/null 2>&1 || true
  fi
  rm -rf "$WORK"
  log "torn down (exit $status)"
}
trap cleanup EXIT

# 2. the base image
if ! "${ENGINE[@]}" image inspect "$BASE_REF" >/dev/null 2>&1; then
  if ! timeout 60 "${ENGINE[@]}" pull -q "$BASE_REF" >/dev/null 2>&1; then
    command -v debootstrap >/dev/null || fail "no $BASE and no debootstrap (apt-get install debootstrap)"
    log "no registry: building $BASE_REF with debootstrap from $MIRROR"
    debootstrap --variant=minbase bookworm "$WORK/rootfs" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
      || { tail -20 "$WORK/debootstrap.log" >&2; fail "debootstrap"; }
    rm -rf "$WORK/rootfs/var/cache/apt/archives/"*.deb
    tar -C "$WORK/rootfs" -c . | "${ENGINE[@]}" import - "$BASE_REF" >/dev/null
    rm -rf "$WORK/rootfs"
  fi
fi

# 3. the images
mkdir "$WORK/context"
git ls-files -co --exclude-standard -- pyproject.toml README.md encoder server client shaders benchmarks/wavetex deploy \
  | tar -c -T - | tar -x -C "$WORK/context"
for target in server client; do
  image=$SERVER_IMAGE; [ "$target" = client ] && image=$CLIENT_IMAGE
  log "building $image"
  "${ENGINE[@]}" build --network=host "${BUILD_MOUNTS[@]}" --build-arg "BASE=$BASE_REF" \
    -f "$WORK/context/deploy/Dockerfile" --target "$target" -t "$image" "$WORK/context" \
    >"$WORK/build-$target.log" 2>&1 || { tail -30 "$WORK/build-$target.log" >&2; fail "building $target"; }
done

# 4. run
PORT=$("$PY" -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
URL=http://127.0.0.1:$PORT
"${ENGINE[@]}" run -d --name "$NAME" --network=host -v "$VOLUME:/data" \
  -e "WAVETEX_TOKEN=$TOKEN" -e "WAVETEX_HOST=127.0.0.1" -e "WAVETEX_PORT=$PORT" \
  "$SERVER_IMAGE" >/dev/null
for _ in $(seq 120); do
  curl -fs "$URL/v1/health" >/dev/null 2>&1 && break
  sleep 0.5
done
curl -fs "$URL/v1/health" >/dev/null || { "${ENGINE[@]}" logs "$NAME" >&2; fail "the server did not answer"; }
log "server up on $URL"

json() { "$PY" -c "import json, sys; print(json.load(sys.stdin)$1)"; }
code=$(curl -s -o /dev/null -w '%{http_code}' -X POST --data-binary x "$URL/v1/datasets")
[ "$code" = 401 ] || fail "an upload without the token answered $code, not 401"
SAMPLE=$("$PY" -c "import matplotlib, pathlib; print(pathlib.Path(matplotlib.get_data_path(), 'sample_data', 'grace_hopper.jpg'))")
JOB=$(curl -fsS -X POST -T "$SAMPLE" -H "Authorization: Bearer $TOKEN" \
  "$URL/v1/datasets?filename=photo.jpg&target_ratio=6" | json "['id']")
for _ in $(seq 240); do
  state=$(curl -fsS "$URL/v1/jobs/$JOB" | json "['state']")
  [ "$state" = done ] || [ "$state" = failed ] && break
  sleep 0.5
done
[ "$state" = done ] || fail "the job ended $state: $(curl -fsS "$URL/v1/jobs/$JOB")"
DATASET=$(curl -fsS "$URL/v1/jobs/$JOB" | json "['dataset_id']")
log "dataset $DATASET encoded"
# the installed image serves the viewer's page and module and the dataset's tiles
curl -fsS "$URL/v1/datasets/$DATASET/view" | grep -q viewer.js || fail "no viewer page"
curl -fsS "$URL/v1/viewer/viewer.js" | grep -q "export async function open" || fail "no viewer module"
curl -fsS -o "$WORK/tile.png" "$URL/v1/datasets/$DATASET/tiles/0/0/0.png" || fail "no tile"

mkdir -m 777 "$WORK/out"
quad=(--width 320 --height 240 --frames 1)
terrain=(--scene terrain --width 320 --height 240 --frames 1)
"${ENGINE[@]}" run --rm --network=host -v "$WORK/out:/out" -e WAVETEX_CACHE_DIR=/tmp/cache \
  "$CLIENT_IMAGE" render "$URL/v1/datasets/$DATASET" -o /out/container.png \
  --float /out/container.npy "${quad[@]}" >&2
"${ENGINE[@]}" run --rm --network=host -v "$WORK/out:/out" -e WAVETEX_CACHE_DIR=/tmp/cache \
  "$CLIENT_IMAGE" render "$URL/v1/datasets/$DATASET" -o /out/container-terrain.png "${terrain[@]}" >&2
WAVETEX_CACHE_DIR=$WORK/cache "$ROOT/.venv/bin/wavetex" render "$URL/v1/datasets/$DATASET" \
  -o "$WORK/out/host.png" --float "$WORK/out/host.npy" "${quad[@]}" >&2
WAVETEX_CACHE_DIR=$WORK/cache "$ROOT/.venv/bin/wavetex" render "$URL/v1/datasets/$DATASET" \
  -o "$WORK/out/host-terrain.png" "${terrain[@]}" >&2
"$PY" - "$WORK/out" <<'PY'
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

out = Path(sys.argv[1])
a, b = np.load(out / "container.npy"), np.load(out / "host.npy")
assert a.shape == b.shape, (a.shape, b.shape)
quad = float(np.abs(a - b).max())
assert quad <= 1e-5 * 255, f"quad: container and host frames differ by {quad}"
ta, tb = (oiio.ImageInput.open(str(out / n)).read_image("uint8") for n in ("container-terrain.png", "host-terrain.png"))
terrain = int(np.abs(ta.astype(int) - tb.astype(int)).max())
assert terrain <= 1, f"terrain: container and host frames differ by {terrain} levels"
print(f"frames agree: quad max |diff| {quad:.3g}, terrain max |diff| {terrain}")
PY
log "passed in $(($(date +%s) - started)) s"
