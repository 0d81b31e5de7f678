#!/usr/bin/env bash
# Network experiment: two workers render the bundled scene with 0, 1 or 10 ms added to every
# round trip and the coordinator's interface capped at 1 Gbit/s; each condition with 1 and 4
# credits per worker. The cap is `tc qdisc ... tbf` run from the host inside the coordinator
# container's network namespace (nsenter), in place before the workers start (they start once
# the coordinator answers its health probe, over loopback, not the shaped interface). The
# latency is `tc netem` where the kernel has it; where it has not (this project's machines:
# "qdisc kind is unknown"), each worker holds every result that long before sending it
# (`clustrace-worker --added-latency-ms`, hidden), which delays the round trip the same way
# without touching the transfer itself.
# Writes netem.json and netem.md (rays/s, and the ratio to no added latency) to OUT_DIR.
# Needs root (nsenter, tc) and the images of deploy/build-images.sh. Usage:
#   deploy/experiments/netem.sh [OUT_DIR]    (default deploy/experiments/results)
set -euo pipefail
cd "$(dirname "$0")/../.."
results=${1:-deploy/experiments/results}
mkdir -p "$results"
work=$(mktemp -d)
chmod 0777 "$work"
project=netem$$
export CLUSTRACE_TOKEN=netem-$$ SCENES=$PWD/scenes OUT=$work MIN_WORKERS=2
export WIDTH=${WIDTH:-256} HEIGHT=${HEIGHT:-256} SPP=${SPP:-16} PATHS_IN_FLIGHT=${PATHS_IN_FLIGHT:-262144}
if docker-compose version >/dev/null 2>&1; then dc=(docker-compose); else dc=(docker compose); fi
compose() { timeout 900 "${dc[@]}" -p "$project" -f deploy/docker-compose.yml "$@"; }
trap 'compose down -v --remove-orphans -t 1 >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
: >"$work/runs.tsv"
for credits in 1 4; do
    for delay in 0 1 10; do
        name="d${delay}-c${credits}"
        echo "netem: delay ${delay} ms, ${credits} credits" >&2
        export WORKER_CREDITS=$credits STATS=$name.json OUTPUT=$name.exr WORKER_LATENCY_MS=0
        compose up -d coordinator >"$work/$name.log" 2>&1
        pid=$(docker inspect -f '{{.State.Pid}}' "${project}_coordinator_1")
        if [ "$delay" != 0 ]; then
            if nsenter -t "$pid" -n tc qdisc add dev eth0 root netem delay "${delay}ms" rate 1gbit 2>/dev/null; then
                how=netem
            else
                nsenter -t "$pid" -n tc qdisc add dev eth0 root tbf rate 1gbit burst 256kb latency 50ms
                export WORKER_LATENCY_MS=$delay
                how=worker-hold
            fi
        else
            how=none
        fi
        compose up -d --scale worker=2 >>"$work/$name.log" 2>&1
        code=$(timeout 900 docker wait "${project}_coordinator_1")
        [ "$code" = 0 ] || { docker logs "${project}_coordinator_1" >&2; exit 1; }
        printf '%s\t%s\t%s\t%s\n' "$delay" "$credits" "$name" "$how" >>"$work/runs.tsv"
        compose down -v -t 1 >/dev/null 2>&1
    done
done
python3 - "$work" "$results" <<'PY'
import json, sys
from datetime import datetime, timezone
from pathlib import Path
work, out = Path(sys.argv[1]), Path(sys.argv[2])
runs = []
for line in (work / "runs.tsv").read_text().split("\n"):
    if not line.strip():
        continue
    delay, credits, name, how = line.split("\t")
    s = json.loads((work / f"{name}.json").read_text())
    f = s["farm"]["totals"]
    runs.append({"delay_ms": int(delay), "credits": int(credits), "latency_by": how, "rays_per_s": s["totals"]["rays_per_s"],
                 "render_s": s["totals"]["render_s"], "wait_s": f["wait_s"], "task_rays": f["task_rays"],
                 "wire_bytes_per_ray": (f["bytes_out"] + f["bytes_in"]) / max(f["rays"], 1)})
base = {r["credits"]: r["rays_per_s"] for r in runs if r["delay_ms"] == 0}
for r in runs:
    r["vs_no_delay"] = r["rays_per_s"] / base[r["credits"]]
report = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "command": "deploy/experiments/netem.sh",
          "note": "latency added once per round trip (netem on the coordinator's interface, or held by the worker where the kernel has no netem); 1 Gbit/s tbf cap on the coordinator's interface",
          "runs": runs}
(out / "netem.json").write_text(json.dumps(report, indent=2) + "\n")
md = [f"Date: {report['date']}  \nCommand: `{report['command']}`\n",
      "| added round-trip latency | by | credits | M rays/s | vs no latency | render s | wait s | largest task (rays) | wire B / ray |",
      "|---|---|---|---|---|---|---|---|---|"]
for r in runs:
    md.append(f"| {r['delay_ms']} ms | {r['latency_by']} | {r['credits']} | {r['rays_per_s'] / 1e6:.2f} | {r['vs_no_delay']:.2f}x | "
              f"{r['render_s']:.2f} | {r['wait_s']:.2f} | {r['task_rays']} | {r['wire_bytes_per_ray']:.1f} |")
(out / "netem.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
PY
