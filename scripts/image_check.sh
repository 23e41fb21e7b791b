#!/usr/bin/env bash
# `make image`: build the gacgn-server image, run it, wait for gRPC health SERVING, get grasps from the
# container through the Python client (examples/python_client.py), time make bench's pick-and-place request
# against it (bench/bench_remote.py) and against the same image run eager, stop it; write runs/image/image.json.
# Uses podman where it is installed (with this machine's workarounds, scripts/container/), else a running Docker
# engine (podman alone mounts the local torch wheel into the build: docker build has no --volume).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
TAG=${TAG:-gacgn-server}
PORT=${IMAGE_PORT:-50061}
NAME=gacgn-image-check-$$
OUT=runs/image
mkdir -p "$OUT"

if command -v podman >/dev/null; then
  ENGINE=podman
  export CONTAINERS_CONF=${CONTAINERS_CONF:-$PWD/scripts/container/containers.conf}
  export BUILDAH_FORMAT=docker  # podman 4.3 drops HEALTHCHECK from OCI-format images
  ENGINE=$ENGINE scripts/container/standin_base.sh
elif docker info >/dev/null 2>&1; then  # a Docker engine that answers (a docker client alone cannot build)
  ENGINE=docker
else
  echo "make image: neither podman nor a running Docker engine is found (.ci/run installs podman)" >&2
  exit 1
fi

build_args=()
wheels=${WHEELS:-/opt/wheels}
if [ "$ENGINE" = podman ] && compgen -G "$wheels/torch-2.13.0+cpu-*.whl" >/dev/null; then
  # A local CPU torch wheel: mount it and skip the PyTorch index (this machine cannot reach it).
  build_args+=(--volume "$wheels:/opt/wheels:ro" --build-arg PIP_FIND_LINKS=/opt/wheels --build-arg PIP_EXTRA_INDEX_URL=)
fi

t0=$(date +%s%N)
$ENGINE build -t "$TAG" "${build_args[@]}" .
t1=$(date +%s%N)
size=$($ENGINE image inspect "$TAG" --format '{{.Size}}')
healthcheck=$($ENGINE image inspect "$TAG" --format '{{json .Config.Healthcheck}}')
secs() { printf '%d.%03d' $(( ($2 - $1) / 1000000000 )) $(( ($2 - $1) / 1000000 % 1000 )); }
echo "built $TAG in $(secs "$t0" "$t1") s, $((size / 1000000)) MB; HEALTHCHECK $healthcheck"
[[ "$healthcheck" == *gacgn-healthcheck* ]] || { echo "make image: the image lost its HEALTHCHECK" >&2; exit 1; }

cleanup() { $ENGINE rm -f -t 15 "$NAME" "$NAME-eager" >/dev/null 2>&1 || true; }
trap cleanup EXIT
# Read-only root file system with a writable /tmp, as deploy/kubernetes/gacgn.yaml runs it.
run_container() {  # NAME HOST_PORT [-e VAR=VALUE ...]: start it, return once gRPC health says SERVING
  local name=$1 port=$2
  shift 2
  $ENGINE run -d --name "$name" --read-only --tmpfs /tmp -p "127.0.0.1:$port:50051" "$@" "$TAG" >/dev/null
  for _ in $(seq 240); do
    if .venv/bin/gacgn-healthcheck --address "127.0.0.1:$port" --timeout 1 >/dev/null 2>&1; then return 0; fi
    if [ "$($ENGINE inspect -f '{{.State.Running}}' "$name")" != "true" ]; then $ENGINE logs "$name"; exit 1; fi
    sleep 0.5
  done
  echo "make image: $name did not become SERVING" >&2
  exit 1
}
t2=$(date +%s%N)
run_container "$NAME" "$PORT"
t3=$(date +%s%N)
.venv/bin/gacgn-healthcheck --address "127.0.0.1:$PORT"
$ENGINE exec "$NAME" gacgn-healthcheck  # the HEALTHCHECK command, inside the container
GACGN_TARGET="127.0.0.1:$PORT" $PY examples/python_client.py
t4=$(date +%s%N)
# make bench's pick-and-place request against the image as shipped (its networks from the packages compiled at
# build), then against the same image with GACGN_RUNTIME=eager, one container at a time.
$PY bench/bench_remote.py --address "127.0.0.1:$PORT" --label "image, GACGN_RUNTIME=auto" --out "$OUT/request_auto.json"
if [ "$(uname -m)" = x86_64 ]; then
  grep -q '"backend_description": "[^"]*encoder: compiled' "$OUT/request_auto.json" \
    || { echo "make image: the image's gacgn backend does not run its compiled packages" >&2; $ENGINE logs "$NAME" 2>&1 | tail -n 20; exit 1; }
fi
t5a=$(date +%s%N)
$ENGINE stop -t 15 "$NAME" >/dev/null
t5=$(date +%s%N)
$ENGINE logs "$NAME" 2>&1 | tail -n 3
run_container "$NAME-eager" "$PORT" -e GACGN_RUNTIME=eager
$PY bench/bench_remote.py --address "127.0.0.1:$PORT" --label "image, GACGN_RUNTIME=eager" --out "$OUT/request_eager.json"
$ENGINE stop -t 15 "$NAME-eager" >/dev/null
p50() { $PY -c "import json, sys; print(round(json.load(open(sys.argv[1]))['grpc']['p50_ms'], 1))" "$1"; }
cat > "$OUT/image.json" <<JSON
{"engine": "$ENGINE", "tag": "$TAG", "commit": "$(git rev-parse HEAD)", "dirty": $([ -z "$(git status --porcelain)" ] && echo false || echo true),
 "build_s": $(secs "$t0" "$t1"), "image_bytes": $size,
 "start_to_serving_s": $(secs "$t2" "$t3"), "client_example_s": $(secs "$t3" "$t4"), "stop_s": $(secs "$t5a" "$t5"),
 "pick_and_place_p50_ms": {"auto": $(p50 "$OUT/request_auto.json"), "eager": $(p50 "$OUT/request_eager.json")}}
JSON
cat "$OUT/image.json"
