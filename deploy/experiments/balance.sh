#!/usr/bin/env bash
# Load-balancing experiment: the heterogeneous profile of deploy/docker-compose.yml (three
# workers with CPU quotas 1.0, 0.5 and 0.25) renders the bundled scene under each schedule
# the coordinator offers (pull with credits; static equal split, the baseline), and
# balance_report.py writes the table: makespan against the ideal proportional split, each
# worker's share of rays against its share of CPU, and its idle time at the ends of depths.
# Needs the images of deploy/build-images.sh. Usage:
#   deploy/experiments/balance.sh [OUT_DIR]     (default deploy/experiments/results)
# Image size and samples: WIDTH, HEIGHT, SPP, PATHS_IN_FLIGHT in the environment.
set -euo pipefail
cd "$(dirname "$0")/../.."
results=${1:-deploy/experiments/results}
mkdir -p "$results"
work=$(mktemp -d)
chmod 0777 "$work"
project=balance$$
# A trace-heavy scene, so the workers' CPU quotas decide: the 1 M-triangle sample model of
# ../shared/scenes when it is there, else the bundled Cornell box.
real=MetalRoughSpheresNoTextures/glTF-Binary/MetalRoughSpheresNoTextures.glb
if [ -z "${SCENE:-}" ] && [ -f "../shared/scenes/$real" ]; then
    # It has no lights of its own: a white sky lights it.
    export SCENES=$(cd ../shared/scenes && pwd) SCENE=$real BACKGROUND=${BACKGROUND:-1,1,1}
else
    export SCENES=${SCENES:-$PWD/scenes} SCENE=${SCENE:-cornell-box.gltf}
fi
export CLUSTRACE_TOKEN=balance-$$ OUT=$work MIN_WORKERS=3
export WIDTH=${WIDTH:-256} HEIGHT=${HEIGHT:-256} SPP=${SPP:-32}
# Paths in flight: each pass's depths are batches that end at a barrier, so more paths in
# flight mean fewer barriers (4 M paths: 64 batches at 256 spp against 256 with 1 M; the
# coordinator then holds about 1.5 GB).
export PATHS_IN_FLIGHT=${PATHS_IN_FLIGHT:-4194304}
# The CFS period of the CPU quotas (microseconds; Docker's default 100 ms): the quotas stay
# 1.0, 0.5 and 0.25 of it, times CPU_SCALE_PERCENT (default 100). On a host with few cores
# the quotas and the coordinator's own shading threads can ask for more CPU than there is;
# a scale below 100 leaves the coordinator room, so that each worker gets its quota.
export CPU_PERIOD_US=${CPU_PERIOD_US:-100000}
scale=${CPU_SCALE_PERCENT:-100}
export CPU_QUOTA_FULL_US=$((CPU_PERIOD_US * scale / 100))
export CPU_QUOTA_HALF_US=$((CPU_PERIOD_US * scale / 200))
export CPU_QUOTA_QUARTER_US=$((CPU_PERIOD_US * scale / 400))
# Passes rendered at once (1: each depth's barrier stops the farm) and straggler backups.
export PASSES_IN_FLIGHT=${PASSES_IN_FLIGHT:-2} BACKUPS=${BACKUPS:-on}
# Tasks each worker holds at once (the compose file's default, 4, unless set).
export WORKER_CREDITS=${WORKER_CREDITS:-4}
if docker-compose version >/dev/null 2>&1; then dc=(docker-compose); else dc=(docker compose); fi
compose() { timeout 900 "${dc[@]}" -p "$project" -f deploy/docker-compose.yml --profile hetero "$@"; }
trap 'compose down -v --remove-orphans -t 1 >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
# The schedules to run (the report needs both).
for schedule in ${SCHEDULES:-pull static}; do
    echo "balance: schedule $schedule" >&2
    SCHEDULE=$schedule STATS=$schedule.json OUTPUT=$schedule.exr \
        compose up -d --scale worker=0 >"$work/$schedule.log" 2>&1
    for service in worker-full worker-half worker-quarter; do
        echo "$service $(docker inspect -f '{{.Config.Hostname}} {{.HostConfig.CpuQuota}} {{.HostConfig.CpuPeriod}}' \
            "${project}_${service}_1")" >>"$work/$schedule.cpus"
    done
    code=$(timeout 900 docker wait "${project}_coordinator_1")
    docker logs "${project}_coordinator_1" >>"$work/$schedule.log" 2>&1
    [ "$code" = 0 ] || { cat "$work/$schedule.log" >&2; exit 1; }
    compose down -v -t 1 >/dev/null 2>&1
done
mkdir -p "$results/raw"
cp "$work"/*.json "$work"/*.cpus "$work"/*.log "$results/raw/"
if [ "${SCHEDULES:-pull static}" != "pull static" ]; then
    echo "balance: raw results only (SCHEDULES=$SCHEDULES) in $results/raw" >&2
    exit 0
fi
cmp "$work/pull.exr" "$work/static.exr" || {
    cp "$work"/*.exr "$results/raw/"
    echo "balance: the schedules gave different images (kept in $results/raw)" >&2
    exit 1
}
python3 deploy/experiments/balance_report.py "$work" "$results" "$SCENE" \
    "SPP=$SPP CPU_PERIOD_US=$CPU_PERIOD_US CPU_SCALE_PERCENT=$scale WORKER_CREDITS=$WORKER_CREDITS PATHS_IN_FLIGHT=$PATHS_IN_FLIGHT PASSES_IN_FLIGHT=$PASSES_IN_FLIGHT BACKUPS=$BACKUPS deploy/experiments/balance.sh"
