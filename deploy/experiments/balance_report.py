"""Tabulates deploy/experiments/balance.sh's runs: balance.json and balance.md in OUT_DIR.

For each schedule: the makespan (the coordinator's render seconds), the ideal makespan of a
split in exact proportion to each worker's measured speed (the render time during which
time no batch waited, plus all rays over the sum of the workers' rays per busy second), and per
worker its CPU quota and share, its share of the rays, its busy time and its idle time
while batches waited (the per-depth barrier's straggler cost).
"""

import json
import sys
from datetime import datetime, timezone
from pathlib import Path


def load(work: Path, schedule: str) -> dict:
    stats = json.loads((work / f"{schedule}.json").read_text())
    cpus = {}
    for line in (work / f"{schedule}.cpus").read_text().split("\n"):
        if line.strip():
            service, host, quota, period = line.split()
            cpus[host] = (service, int(quota) / int(period))
    farm, totals = stats["farm"], stats["totals"]
    # A worker may appear more than once (a reconnect): one row per name, summed.
    merged = {}
    for w in farm["workers"]:
        m = merged.setdefault(w["name"], {"name": w["name"], "rays": 0, "tasks": 0, "busy_s": 0.0,
                                          "barrier_idle_s": 0.0, "wasted_s": 0.0, "cancelled": 0,
                                          "sessions": 0})
        for k in ("rays", "tasks", "busy_s", "barrier_idle_s", "wasted_s", "cancelled"):
            m[k] += w.get(k, 0)
        m["sessions"] += 1
    workers = [w for w in merged.values() if w["tasks"] > 0 or w["name"] in cpus]
    rays = sum(w["rays"] for w in workers)
    speed = sum(w["rays"] / w["busy_s"] for w in workers if w["busy_s"] > 0)
    # The time no batch waited (wall time: with passes in flight the batches' waits overlap).
    waited = farm["totals"].get("batch_wall_s", farm["totals"]["wait_s"])
    ideal = totals["render_s"] - waited + rays / speed
    # The same with each worker's speed over the time it held work (tracing, and its own
    # receiving, decoding, encoding and sending of tasks), less the time it traced results a
    # backup had beaten: what a worker can deliver.
    held = {w["name"]: waited - w["barrier_idle_s"] - w["wasted_s"] for w in workers}
    service = sum(w["rays"] / held[w["name"]] for w in workers if held[w["name"]] > 0)
    ideal_service = totals["render_s"] - waited + rays / service if service else float("nan")
    total_cpu = sum(c for _, c in cpus.values())
    rows = []
    for w in sorted(workers, key=lambda w: -cpus.get(w["name"], ("", 0))[1]):
        service, cpu = cpus.get(w["name"], ("?", 0.0))
        rows.append({
            "service": service,
            "cpus": cpu,
            "cpu_share": cpu / total_cpu if total_cpu else 0.0,
            "ray_share": w["rays"] / rays if rays else 0.0,
            "tasks": w["tasks"],
            "busy_s": w["busy_s"],
            "barrier_idle_s": w["barrier_idle_s"],
            "wasted_s": w["wasted_s"],
            "cancelled": w["cancelled"],
            "sessions": w["sessions"],
        })
    return {
        "schedule": schedule,
        "makespan_s": totals["render_s"],
        "ideal_makespan_s": ideal,
        "over_ideal": totals["render_s"] / ideal - 1.0,
        "ideal_service_s": ideal_service,
        "over_ideal_service": totals["render_s"] / ideal_service - 1.0,
        "batch_wall_s": waited,
        "rays_per_s": totals["rays_per_s"],
        "workers": rows,
    }


def main() -> None:
    work, out = Path(sys.argv[1]), Path(sys.argv[2])
    runs = [load(work, s) for s in ("pull", "static")]
    report = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "command": sys.argv[4] if len(sys.argv) > 4 else "deploy/experiments/balance.sh",
        "scene": sys.argv[3] if len(sys.argv) > 3 else "",
        "runs": runs,
    }
    (out / "balance.json").write_text(json.dumps(report, indent=2) + "\n")
    md = [f"Date: {report['date']}  \nCommand: `{report['command']}`  \nScene: {report['scene']}\n",
          "| schedule | makespan s | ideal s | over ideal | ideal by service speed s | over it | M rays/s |",
          "|---|---|---|---|---|---|---|"]
    for r in runs:
        md.append(f"| {r['schedule']} | {r['makespan_s']:.2f} | {r['ideal_makespan_s']:.2f} | "
                  f"{100 * r['over_ideal']:+.1f} % | {r['ideal_service_s']:.2f} | "
                  f"{100 * r['over_ideal_service']:+.1f} % | {r['rays_per_s'] / 1e6:.2f} |")
    md += ["", "| schedule | worker | CPUs | CPU share | ray share | tasks | busy s | idle at barriers s | lost to backups s | dropped on cancel |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        for w in r["workers"]:
            md.append(f"| {r['schedule']} | {w['service']} | {w['cpus']:.2f} | {100 * w['cpu_share']:.0f} % | "
                      f"{100 * w['ray_share']:.0f} % | {w['tasks']} | {w['busy_s']:.2f} | {w['barrier_idle_s']:.2f} | "
                      f"{w['wasted_s']:.2f} | {w['cancelled']} |")
    (out / "balance.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
