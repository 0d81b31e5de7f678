# A clustrace render farm on one Docker host: a coordinator and N workers on a private
# network. Build the images first (deploy/build-images.sh), then:
#
#   CLUSTRACE_TOKEN=... docker-compose -f deploy/docker-compose.yml up --scale worker=3
#
# The coordinator renders $SCENE from $SCENES to $OUT/$OUTPUT and exits; workers serve until
# stopped. Heterogeneous workers (CPU quotas 1.0, 0.5, 0.25):
#
#   docker-compose -f deploy/docker-compose.yml --profile hetero up --scale worker=0
#
# Compose file format 2.4 (CPU quotas, health-gated start) so docker-compose 1.29 runs it.
version: "2.4"

x-worker: &worker
  image: clustrace-worker:${TAG:-latest}
  command:
    - --coordinator
    - http://coordinator:7878
    - --threads
    - "${WORKER_THREADS:-1}"
    - --credits
    - "${WORKER_CREDITS:-4}"
    - --added-latency-ms
    - "${WORKER_LATENCY_MS:-0}"
  environment:
    CLUSTRACE_TOKEN: ${CLUSTRACE_TOKEN:?set CLUSTRACE_TOKEN to a shared secret}
  networks: [farm]
  depends_on:
    coordinator:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "/clustrace-worker", "--check", "--coordinator", "http://coordinator:7878"]
    interval: 2s
    timeout: 5s
    retries: 3
  stop_grace_period: 30s

services:
  coordinator:
    image: clustrace-coordinator:${TAG:-latest}
    command:
      - render
      - /scenes/${SCENE:-cornell-box.gltf}
      - -o
      - /out/${OUTPUT:-image.exr}
      - --stats-json
      - /out/${STATS:-stats.json}
      - --listen
      - 0.0.0.0:7878
      - --min-workers
      - "${MIN_WORKERS:-1}"
      - --width
      - "${WIDTH:-256}"
      - --height
      - "${HEIGHT:-256}"
      - --spp
      - "${SPP:-16}"
      - --paths-in-flight
      - "${PATHS_IN_FLIGHT:-4194304}"
      - --schedule
      - "${SCHEDULE:-pull}"
      - --backups
      - "${BACKUPS:-on}"
      - --passes-in-flight
      - "${PASSES_IN_FLIGHT:-2}"
      - --background
      - "${BACKGROUND:-0,0,0}"
      - --verbose
    environment:
      CLUSTRACE_TOKEN: ${CLUSTRACE_TOKEN:?set CLUSTRACE_TOKEN to a shared secret}
    volumes:
      - ${SCENES:-../scenes}:/scenes:ro
      - ${OUT:-./out}:/out
    networks: [farm]
    healthcheck:
      test: ["CMD", "/clustrace", "probe", "http://127.0.0.1:7878"]
      interval: 1s
      timeout: 5s
      retries: 30

  worker:
    <<: *worker

  # The heterogeneous profile: three unequal compute modules, CPU quotas of 1.0, 0.5 and
  # 0.25 CPUs (as `cpus:` would give) over a CFS period of CPU_PERIOD_US microseconds
  # (Docker's default, 100 ms, unless set: a shorter period makes a quarter CPU a steadily
  # slow processor instead of a full one that stops for 75 ms in every 100).
  worker-full:
    <<: *worker
    cpu_period: ${CPU_PERIOD_US:-100000}us
    cpu_quota: ${CPU_QUOTA_FULL_US:-100000}us
    profiles: [hetero]
  worker-half:
    <<: *worker
    cpu_period: ${CPU_PERIOD_US:-100000}us
    cpu_quota: ${CPU_QUOTA_HALF_US:-50000}us
    profiles: [hetero]
  worker-quarter:
    <<: *worker
    cpu_period: ${CPU_PERIOD_US:-100000}us
    cpu_quota: ${CPU_QUOTA_QUARTER_US:-25000}us
    profiles: [hetero]

networks:
  farm:
    # No route out: the farm only talks to itself.
    internal: true
