#!/usr/bin/env python3
"""Trace the benchmark's depth-1 rays with Embree (the `embreex` binding from PyPI) and put
its rate beside ours, on the same rays and triangles, one thread on each side.

    pip install embreex numpy
    ./target/release/clustrace bench --rays-only --dump-rays /tmp/rays --out /tmp/bench
    python3 coordinator/scripts/embree_compare.py /tmp/rays

For each scene the dump holds `<scene>.tris.f32` (9 floats a triangle), `<scene>.rays.f32`
(origin and direction, 6 floats a ray), `<scene>.t.f32` (our hit distance, inf on a miss)
and `<scene>.json` (our single-thread Mrays/s, per ray one at a time and, in dumps since
2026-12-24, with that many rays descending at once). Prints a markdown table and writes
`embree.json` beside the dump. Embree is given the rays in one call (`run(..., output=1)`,
which loops over rtcIntersect1 in C), so Python overhead is outside the timed loop but the
call's conversions are in it; its build is timed apart.
"""
import json
import os
import sys
import time

import numpy as np
from embreex import rtcore as rtc  # noqa: F401  (loads the library)
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh


def main(directory):
    rows = []
    for name in sorted(f[: -len(".json")] for f in os.listdir(directory) if f.endswith(".json") and f != "embree.json"):
        base = os.path.join(directory, name)
        meta = json.load(open(base + ".json"))
        tris = np.fromfile(base + ".tris.f32", dtype="<f4").reshape(-1, 3, 3)
        rays = np.fromfile(base + ".rays.f32", dtype="<f4").reshape(-1, 6)
        ours_t = np.fromfile(base + ".t.f32", dtype="<f4")
        origins = np.ascontiguousarray(rays[:, :3])
        dirs = np.ascontiguousarray(rays[:, 3:])
        start = time.perf_counter()
        scene = rtcs.EmbreeScene()
        TriangleMesh(scene, tris)
        # Embree builds lazily: a first tiny query commits the scene.
        scene.run(origins[:1], dirs[:1], output=1)
        build_s = time.perf_counter() - start
        start = time.perf_counter()
        result = scene.run(origins, dirs, output=1)
        trace_s = time.perf_counter() - start
        embree_t = np.where(result["geomID"] >= 0, result["tfar"], np.inf).astype(np.float32)
        both = np.isfinite(embree_t) & np.isfinite(ours_t)
        hit_mismatch = int(np.sum(np.isfinite(embree_t) != np.isfinite(ours_t)))
        rel = np.abs(embree_t[both] - ours_t[both]) / np.maximum(ours_t[both], 1e-30)
        rows.append(
            {
                "scene": name,
                "rays": int(len(rays)),
                "triangles": int(meta["triangles"]),
                "ours_mrays_per_s": meta["ours_mrays_per_s"],
                "ours_interleaved_mrays_per_s": meta.get("ours_interleaved_mrays_per_s"),
                "interleave": meta.get("interleave"),
                "embree_mrays_per_s": len(rays) / trace_s / 1e6,
                "embree_build_s": build_s,
                "hit_miss_disagreements": hit_mismatch,
                "t_rel_diff_above_1e-4": int(np.sum(rel > 1e-4)),
            }
        )
    at_once = next((r["interleave"] for r in rows if r["interleave"]), None)
    print(
        "| scene | triangles | rays | ours BVH4 Mrays/s | "
        + (f"ours BVH4, {at_once} at once, Mrays/s | " if at_once else "")
        + "Embree Mrays/s | Embree build s | hit/miss differ | t differs > 1e-4 |"
    )
    print("|---|---:|---:|---:|" + ("---:|" if at_once else "") + "---:|---:|---:|---:|")
    for r in rows:
        interleaved = r["ours_interleaved_mrays_per_s"]
        print(
            f"| {r['scene']} | {r['triangles']} | {r['rays']} | {r['ours_mrays_per_s']:.2f} | "
            + ((f"{interleaved:.2f} | " if interleaved is not None else "n/a | ") if at_once else "")
            + f"{r['embree_mrays_per_s']:.2f} "
            f"| {r['embree_build_s']:.2f} | {r['hit_miss_disagreements']} | {r['t_rel_diff_above_1e-4']} |"
        )
    json.dump(rows, open(os.path.join(directory, "embree.json"), "w"), indent=2)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: embree_compare.py DUMP_DIR")
    main(sys.argv[1])
