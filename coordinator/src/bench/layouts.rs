//! BVH layouts compared on the same rays: our four-wide BVH traversal (the one every backend uses),
//! obvhs' own BVH2 traversal and obvhs' CWBVH (8-wide compressed nodes, SIMD node tests),
//! each calling our watertight triangle test, one thread, the same depth-1 rays; and our tree
//! made eight-wide (an experiment, `clustrace_common::bvh::EightWide`).

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use glam::Vec3;

use obvhs::ray::{Ray as ObvhsRay, RayHit};
use serde::Serialize;

use clustrace_common::bvh::TraceCounters;
use clustrace_common::camera::{Camera, CameraDesc};
use clustrace_common::intersect::ShearedRay;
use clustrace_common::ray::{Ray, spawn_ray};
use clustrace_common::rng::PathKey;
use clustrace_common::sampling::{Frame, cosine_hemisphere};

use clustrace_common::bvh::{INTERLEAVE, SOLO_BELOW, STREAM_INTERLEAVE, StreamScratch, Treelets};
use clustrace_common::ray::Hit;

use crate::cluster::{self, ClusterParams};
use crate::render::Prepared;

/// Throughput of each layout on the same rays.
#[derive(Debug, Serialize)]
pub struct LayoutResult {
    /// Rays traced per layout.
    pub rays: usize,
    /// Our four-wide BVH traversal, Mrays/s.
    pub ours_mrays_per_s: f64,
    /// obvhs `Bvh2::ray_traverse`, Mrays/s.
    pub obvhs_bvh2_mrays_per_s: f64,
    /// obvhs `CwBvh::ray_traverse`, Mrays/s.
    pub obvhs_cwbvh_mrays_per_s: f64,
    /// Seconds to build the CWBVH.
    pub cwbvh_build_s: f64,
    /// Rays whose hit distance differs between our traversal and the CWBVH's (obvhs culls
    /// with a strict `<` and no error margin, so grazing hits may differ).
    pub cwbvh_disagreements: usize,
    /// Our BVH4, per ray, unsorted, [`INTERLEAVE`] rays descending at once (no sorting, no
    /// sharing: only their cache misses overlap), Mrays/s.
    pub interleaved_per_ray_mrays_per_s: f64,
    /// Our BVH4, per ray, the rays in cluster order (sorting alone), Mrays/s.
    pub sorted_per_ray_mrays_per_s: f64,
    /// Our BVH4, ray streams of the clusters, Mrays/s.
    pub sorted_stream_mrays_per_s: f64,
    /// Clusters of the rays with the benchmark's clustering parameters.
    pub clusters: usize,
    /// Node fetches per ray of the stream traversal.
    pub stream_node_fetches_per_ray: f64,
    /// Node tests per ray of the stream traversal.
    pub stream_node_tests_per_ray: f64,
    /// Of the stream's node tests per ray, those made filtering lists at shared nodes (the
    /// rest are made by the descents of handed-over rays).
    pub stream_filter_node_tests_per_ray: f64,
    /// Of those, the ones at nodes where the list's rays entered at most one child: the most
    /// an entry-point search by the cluster's bounding volume could save
    /// ([`clustrace_common::bvh::StreamTally`]).
    pub stream_unsplit_node_tests_per_ray: f64,
    /// Subtrees per ray that the stream left to a ray's running descent
    /// ([`clustrace_common::bvh::StreamTally::deferred`]).
    pub stream_deferred_per_ray: f64,
    /// Live rays per leaf list the stream reached (not counting the leaves of handed-over
    /// rays' descents).
    pub stream_leaf_rays_per_list: f64,
    /// The share of the stream's triangle tests made at those leaves.
    pub stream_leaf_tri_share: f64,
    /// Node tests per ray of per-ray traversal.
    pub per_ray_node_tests_per_ray: f64,
    /// Seconds to cluster the rays (keys, counting or radix sort, cut).
    pub cluster_s: f64,
    /// The streams with each hand-off threshold of `--solo-sweep`, round by round.
    pub solo_sweep: Vec<SoloRun>,
    /// Deferred traversal by treelets with each size of `--treelet-sweep`, round by round.
    pub treelet_sweep: Vec<TreeletRun>,
    /// What no order of these rays could beat.
    pub bounds: Bounds,
    /// Per-ray traversal over the eight-wide tree against the four-wide one, round by round
    /// (empty where the CPU has no AVX2).
    pub eight_wide: Vec<EightWideRound>,
}

/// One round of per-ray traversal over the four-wide tree and over the eight-wide one
/// ([`clustrace_common::bvh::EightWide`]), the same rays back to back, one thread.
#[derive(Debug, Default, Serialize)]
pub struct EightWideRound {
    /// M rays/s one ray at a time, four-wide and eight-wide.
    pub four_one: f64,
    pub eight_one: f64,
    /// M rays/s [`INTERLEAVE`] rays at once, four-wide and eight-wide.
    pub four_interleaved: f64,
    pub eight_interleaved: f64,
    /// Nodes visited and boxes tested per ray, four-wide and eight-wide.
    pub four_node_visits_per_ray: f64,
    pub eight_node_visits_per_ray: f64,
    pub four_node_tests_per_ray: f64,
    pub eight_node_tests_per_ray: f64,
    /// Nodes of each tree.
    pub four_nodes: usize,
    pub eight_nodes: usize,
    /// Rays whose eight-wide hit differs from per-ray traversal's (must be 0).
    pub disagreements: usize,
    /// M rays/s [`INTERLEAVE`] rays at once in the Morton order of their pixels (as a
    /// render's wavefront meets them), four-wide and eight-wide.
    pub four_pixel_interleaved: f64,
    pub eight_pixel_interleaved: f64,
    /// M rays/s of the clusters' streams, four-wide and eight-wide (the rays copied into
    /// cluster order first, as for [`Bounds`]).
    pub four_stream: f64,
    pub eight_stream: f64,
    /// Node fetches per ray of those streams.
    pub four_stream_fetches_per_ray: f64,
    pub eight_stream_fetches_per_ray: f64,
    /// Rays whose eight-wide stream hit differs from per-ray traversal's (must be 0).
    pub stream_disagreements: usize,
}

/// Two bounds on what clustering could gain on the same rays, one thread, in rounds (the
/// ratios that matter are those within a round, measured back to back).
///
/// - Hot caches: each ray traced twice in a row, and the second trace timed, so every node
///   and triangle it needs is in L1. The second trace also takes every branch the way the
///   first took it a moment before, which the branch predictor has learnt: so this is
///   per-ray traversal with neither cache misses nor mispredicted branches, not a bound on
///   what misses alone cost (the groups of [`HOT_GROUP`] rays, traced again in the reverse
///   order, tell the two apart). The same for each cluster's stream (whose working set,
///   about a megabyte, is then in L2 or L3, not all in L1).
/// - Endpoint order: the rays sorted by the Morton code of their own closest hit point
///   (misses last, by direction), which a key computed before tracing can only approximate:
///   rays that end in the same leaf are traced one after another, so the bottom levels a ray
///   needs are most likely in cache; for per-ray traversal [`INTERLEAVE`] at once and for streams of
///   the clustering's mean cluster size.
#[derive(Debug, Default, Serialize)]
pub struct Bounds {
    pub rounds: Vec<BoundsRound>,
}

/// One round of [`Bounds`] (M rays/s).
#[derive(Debug, Default, Serialize)]
pub struct BoundsRound {
    /// Per ray, one at a time.
    pub cold_per_ray: f64,
    /// Per ray, one at a time, the second of two traces of each ray.
    pub hot_per_ray: f64,
    /// Per ray, [`INTERLEAVE`] at once, unsorted.
    pub unsorted_interleaved: f64,
    /// Per ray, [`INTERLEAVE`] at once, the rays in the Morton order of their pixels, as a
    /// render's wavefront meets them when it follows its tiles.
    pub pixel_interleaved: f64,
    /// Per ray, [`INTERLEAVE`] at once, the rays in endpoint order.
    pub endpoint_interleaved: f64,
    /// Per ray, [`INTERLEAVE`] at once, in pixel order, by groups of [`HOT_GROUP`] rays:
    /// each group's first trace...
    pub pixel_grouped_first: f64,
    /// ... its second, right after, in the same order: its nodes and triangles are in the
    /// nearer caches, and every branch takes the way it took a moment ago...
    pub pixel_grouped_again: f64,
    /// ... and its third, in the reverse order: the same caches, but the branches in
    /// another sequence.
    pub pixel_grouped_reversed: f64,
    /// The clustering's streams.
    pub cold_stream: f64,
    /// The clustering's streams, the second of two traces of each cluster.
    pub hot_stream: f64,
    /// The clustering's streams with the default filter, traced whole, in turn with
    /// `pair_stream`, `portable_stream`, `undeferred_stream`, `gathered_stream` and
    /// `ray_leaf_stream` (each round starting one later). Like every stream of this table
    /// but `gathered_stream`, their rays are read in sequence, copied into cluster order
    /// first.
    pub default_stream: f64,
    /// The clustering's streams with the portable node filter (one ray per instruction, not
    /// two: [`StreamScratch::pair_filter`] and [`StreamScratch::ray_lanes`] off).
    pub portable_stream: f64,
    /// The clustering's streams filtering two rays per instruction where the CPU has AVX2
    /// ([`StreamScratch::ray_lanes`] off).
    pub pair_stream: f64,
    /// The clustering's streams giving every subtree handed over a descent of its own, even
    /// to a ray whose descent is running ([`StreamScratch::defer_to_descents`] off).
    pub undeferred_stream: f64,
    /// The clustering's streams gathering each cluster's rays by id from the rays in the
    /// order they were made, as a render's streams gather them from its paths.
    pub gathered_stream: f64,
    /// The clustering's streams testing the rays of a list that reaches a leaf one at a
    /// time ([`StreamScratch::leaf_lanes`] off).
    pub ray_leaf_stream: f64,
    /// How many rays the default filter tests per instruction, a ray per lane: 16 where the
    /// CPU has AVX-512, 8 where it has AVX2; 0 where it is `pair_stream`'s filter.
    pub ray_lanes: usize,
    /// Streams of the mean cluster size, the rays in endpoint order.
    pub endpoint_stream: f64,
    /// Node fetches per ray of those streams.
    pub endpoint_stream_node_fetches_per_ray: f64,
    /// For each of [`paired_settings`], the time the clusters' streams took with it over
    /// the time they took with the default settings, cluster by cluster in turn.
    pub paired: Vec<f64>,
}

/// A stream setting by name, and what it changes in a scratch of the default settings.
pub type PairedSetting = (String, fn(&mut StreamScratch));

/// The stream settings that [`BoundsRound::paired`] compares with the default ones, each
/// with what it changes. They are traced in passes over the clusters, each cluster once by
/// each setting, the settings taking turns from cluster to cluster: whole sets traced in
/// turn, as the other streams of the bounds are, differed by up to 15 % from round to round
/// on a noisy machine, while these ratios stayed within 1 % (BENCHMARKS.md, twenty-ninth
/// session). A setting may change only `solo_below`, `interleave`, `leaf_lanes` and
/// `defer_to_descents`: the passes put back those four after each cluster.
pub fn paired_settings() -> Vec<PairedSetting> {
    vec![
        (format!("hand-off below {}", SOLO_BELOW - 4), |s| {
            s.solo_below = SOLO_BELOW - 4
        }),
        (format!("hand-off below {}", SOLO_BELOW + 4), |s| {
            s.solo_below = SOLO_BELOW + 4
        }),
        (format!("{} descents at once", STREAM_INTERLEAVE - 4), |s| {
            s.interleave = STREAM_INTERLEAVE - 4
        }),
        (
            format!("{INTERLEAVE} descents at once (per-ray traversal's)"),
            |s| s.interleave = INTERLEAVE,
        ),
        ("leaf lists a ray at a time".into(), |s| {
            s.leaf_lanes = false
        }),
        ("every hand-off its own descent".into(), |s| {
            s.defer_to_descents = false
        }),
    ]
}

/// The rays per group of [`BoundsRound::pixel_grouped_again`]: four descents for each of the
/// [`INTERLEAVE`] slots, so that the slots' set-up is shared by enough rays and a group's
/// nodes (on 5 M triangles about 32 · 15 · 128 bytes) fit the second-level cache.
pub const HOT_GROUP: usize = 4 * INTERLEAVE;

/// The rays in ascending order of `keys` (one per ray).
fn in_key_order(rays: &[Ray], keys: impl Iterator<Item = u64>) -> Vec<Ray> {
    let mut order: Vec<(u64, u32)> = keys.zip(0..).collect();
    order.sort_unstable();
    order.iter().map(|&(_, i)| rays[i as usize]).collect()
}

/// Measures `rounds` rounds of [`Bounds`] on `rays`, whose closest hits are `hits`. The rays are
/// first copied into endpoint, pixel and cluster order, so that the orders' rates are those
/// of the traversal alone: gathering rays from a large array in another order costs a cache
/// miss per ray, which a render pays in every mode that sorts (the renders' comparisons count
/// it).
fn bounds(
    prepared: &Prepared,
    rays: &[Ray],
    hits: &[Hit],
    pixels: &[u64],
    clustering: &cluster::Clustering,
    rounds: usize,
) -> Bounds {
    let cluster_size = (rays.len() / clustering.clusters.len().max(1)).max(1);
    let bvh = &prepared.bvh;
    let n = rays.len();
    let rate = |seconds: f64| n as f64 / seconds.max(1e-9) / 1e6;
    let mut c = TraceCounters::default();
    let (lo, hi) = prepared.bounds;
    let scale = Vec3::splat((1u32 << 21) as f32 - 1.0) / (hi - lo).max(Vec3::splat(1e-30));
    let cell = |p: Vec3| {
        let q = ((p - lo) * scale).clamp(Vec3::ZERO, Vec3::splat((1u32 << 21) as f32 - 1.0));
        cluster::morton3(q.x as u32, q.y as u32, q.z as u32)
    };
    let by_end = in_key_order(
        rays,
        rays.iter().zip(hits).map(|(r, h)| {
            if h.is_hit() {
                cell(r.origin + r.dir * h.t)
            } else {
                1 << 63 | cell(lo + (r.dir * 0.5 + 0.5) * (hi - lo))
            }
        }),
    );
    let by_pixel = in_key_order(rays, pixels.iter().copied());
    let by_cluster: Vec<Ray> = clustering.order.iter().map(|&i| rays[i as usize]).collect();
    let seq: Vec<u32> = (0..n as u32).collect();
    let mut out = vec![Hit::MISS; n];
    let mut scratch = StreamScratch::default();
    let time = |f: &mut dyn FnMut()| {
        let start = Instant::now();
        f();
        start.elapsed().as_secs_f64()
    };
    // What timing one trace costs, subtracted from the hot traces' sum.
    let clock = time(&mut || {
        for _ in 0..n {
            std::hint::black_box(Instant::now().elapsed());
        }
    });
    let rounds = (0..rounds).map(|round| {
        let cold = time(&mut || {
            for r in rays {
                std::hint::black_box(bvh.closest(r, &mut c));
            }
        });
        let mut hot = -clock;
        for r in rays {
            std::hint::black_box(bvh.closest(r, &mut c));
            hot += time(&mut || {
                std::hint::black_box(bvh.closest(r, &mut c));
            });
        }
        let mut interleaved = |rays: &[Ray]| {
            time(&mut || bvh.closest_interleaved(rays, &seq, &mut out, &mut c, INTERLEAVE))
        };
        let (unsorted_interleaved, pixel_interleaved, endpoint_interleaved) = (
            interleaved(rays),
            interleaved(&by_pixel),
            interleaved(&by_end),
        );
        // One timing per group, not per ray.
        let group_clock = clock / HOT_GROUP as f64;
        let mut grouped = [-group_clock; 3];
        let reversed: Vec<u32> = (0..HOT_GROUP as u32).rev().collect();
        for group in by_pixel.chunks(HOT_GROUP) {
            let out = &mut out[..group.len()];
            let backwards = &reversed[HOT_GROUP - group.len()..];
            for (sum, ids) in grouped.iter_mut().zip([&seq[..], &seq[..], backwards]) {
                let ids = &ids[..group.len()];
                *sum += time(&mut || bvh.closest_interleaved(group, ids, out, &mut c, INTERLEAVE));
            }
        }
        let mut fetches = TraceCounters::default();
        let endpoint_stream = time(&mut || {
            for (ids, out) in seq.chunks(cluster_size).zip(out.chunks_mut(cluster_size)) {
                bvh.closest_stream(&by_end, ids, out, &mut fetches, &mut scratch);
            }
        });
        let mut streams = |s: &mut StreamScratch, rays: &[Ray], order: &[u32]| {
            time(&mut || {
                each_cluster(clustering, order, &mut out, |ids, out| {
                    bvh.closest_stream(rays, ids, out, &mut c, s);
                });
            })
        };
        // The three filters, the streams that defer nothing, those that gather their rays
        // and those that test leaf lists a ray at a time in turn, each round starting one
        // later, so that none is always the one traced right after the per-ray traces. All
        // in the one scratch, switched: in a full run, traced with a scratch of its own, the
        // Cornell box's streams, doing the same work, ran 4-5 % faster in every round.
        let defaults = (
            scratch.ray_lanes,
            scratch.pair_filter,
            scratch.defer_to_descents,
            scratch.leaf_lanes,
        );
        let mut variants = [0.0; 6];
        for k in 0..6 {
            let v = (k + round) % 6;
            match v {
                1 => scratch.ray_lanes = false,
                2 => (scratch.ray_lanes, scratch.pair_filter) = (false, false),
                3 => scratch.defer_to_descents = false,
                5 => scratch.leaf_lanes = false,
                _ => {}
            }
            variants[v] = if v == 4 {
                streams(&mut scratch, rays, &clustering.order)
            } else {
                streams(&mut scratch, &by_cluster, &seq)
            };
            (
                scratch.ray_lanes,
                scratch.pair_filter,
                scratch.defer_to_descents,
                scratch.leaf_lanes,
            ) = defaults;
        }
        let [
            default_stream,
            pair_stream,
            portable_stream,
            undeferred_stream,
            gathered_stream,
            ray_leaf_stream,
        ] = variants;
        let (mut cold_stream, mut hot_stream) = (0.0, 0.0);
        each_cluster(clustering, &seq, &mut out, |ids, out| {
            cold_stream +=
                time(&mut || bvh.closest_stream(&by_cluster, ids, out, &mut c, &mut scratch));
            hot_stream +=
                time(&mut || bvh.closest_stream(&by_cluster, ids, out, &mut c, &mut scratch));
        });
        // Each variant against the default in passes over the clusters: cluster i of pass p
        // traced with setting (i + p) % k, so that every cluster is traced once by each,
        // from cold caches, and each pass interleaves them all ([`paired_settings`]).
        let settings = paired_settings();
        let k = settings.len() + 1;
        let mut sums = vec![0.0; k];
        let defaults = (
            scratch.solo_below,
            scratch.interleave,
            scratch.leaf_lanes,
            scratch.defer_to_descents,
        );
        for pass in 0..k {
            let mut i = 0;
            each_cluster(clustering, &seq, &mut out, |ids, out| {
                let v = (i + pass) % k;
                i += 1;
                if v > 0 {
                    (settings[v - 1].1)(&mut scratch);
                }
                sums[v] +=
                    time(&mut || bvh.closest_stream(&by_cluster, ids, out, &mut c, &mut scratch));
                (
                    scratch.solo_below,
                    scratch.interleave,
                    scratch.leaf_lanes,
                    scratch.defer_to_descents,
                ) = defaults;
            });
        }
        let paired = sums[1..].iter().map(|t| t / sums[0]).collect();
        BoundsRound {
            cold_per_ray: rate(cold),
            hot_per_ray: rate(hot),
            unsorted_interleaved: rate(unsorted_interleaved),
            pixel_interleaved: rate(pixel_interleaved),
            endpoint_interleaved: rate(endpoint_interleaved),
            pixel_grouped_first: rate(grouped[0]),
            pixel_grouped_again: rate(grouped[1]),
            pixel_grouped_reversed: rate(grouped[2]),
            cold_stream: rate(cold_stream),
            hot_stream: rate(hot_stream),
            default_stream: rate(default_stream),
            portable_stream: rate(portable_stream),
            pair_stream: rate(pair_stream),
            undeferred_stream: rate(undeferred_stream),
            gathered_stream: rate(gathered_stream),
            ray_leaf_stream: rate(ray_leaf_stream),
            ray_lanes: scratch.ray_lanes_width(),
            endpoint_stream: rate(endpoint_stream),
            endpoint_stream_node_fetches_per_ray: fetches.node_fetches as f64 / n.max(1) as f64,
            paired,
        }
    });
    Bounds {
        rounds: rounds.collect(),
    }
}

/// One stream run of `--solo-sweep`.
#[derive(Debug, Serialize)]
pub struct SoloRun {
    pub round: usize,
    /// Lanes per node of the tree the streams descend: 4, or 8 for the eight-wide
    /// experiment (swept too where the CPU has AVX2).
    pub width: usize,
    /// [`StreamScratch::solo_below`].
    pub solo_below: usize,
    /// [`StreamScratch::interleave`].
    pub interleave: usize,
    pub mrays_per_s: f64,
    /// Against unsorted per-ray traversal of the same rays, traced just before in the round.
    pub against_unsorted: f64,
    /// Unsorted per-ray traversal with `interleave` rays at once (the wavefront's traversal
    /// at that setting), four-wide, traced just before the four-wide stream.
    pub per_ray_at_once_mrays_per_s: f64,
    pub node_tests_per_ray: f64,
    pub node_fetches_per_ray: f64,
}

/// One deferred run of `--treelet-sweep`.
#[derive(Debug, Serialize)]
pub struct TreeletRun {
    pub round: usize,
    /// The treelets' size limit, bytes.
    pub limit_bytes: usize,
    pub treelets: usize,
    pub mrays_per_s: f64,
    /// Against unsorted per-ray traversal [`INTERLEAVE`] at once of the same rays, traced
    /// just before in the round.
    pub against_interleaved: f64,
    /// The clusters' streams of the same round, against the same.
    pub streams_against_interleaved: f64,
    /// (ray, treelet) entries per ray in the first pass, the second, and culled between.
    pub first_pass_per_ray: f64,
    pub second_pass_per_ray: f64,
    pub culled_per_ray: f64,
    pub node_tests_per_ray: f64,
    /// Rays whose hit differs from per-ray traversal's (must be 0).
    pub disagreements: usize,
}

/// Traces `rays` by treelets of each size limit of `limits` (KiB), three rounds, each
/// starting with unsorted per-ray traversal [`INTERLEAVE`] at once and the clusters'
/// streams, back to back.
fn sweep_treelets(
    prepared: &Prepared,
    rays: &[Ray],
    clustering: &cluster::Clustering,
    expected: &[Hit],
    limits: &[usize],
) -> Vec<TreeletRun> {
    let mut runs = Vec::new();
    let n = rays.len().max(1) as f64;
    let ids: Vec<u32> = (0..rays.len() as u32).collect();
    let cuts: Vec<(usize, Treelets)> = limits
        .iter()
        .map(|&kib| (kib << 10, prepared.bvh.treelets(kib << 10)))
        .collect();
    let mut hits = vec![Hit::MISS; rays.len()];
    let mut scratch = StreamScratch::default();
    for round in 0..3 {
        let start = Instant::now();
        prepared.bvh.closest_interleaved(
            rays,
            &ids,
            &mut hits,
            &mut TraceCounters::default(),
            INTERLEAVE,
        );
        let interleaved = mrays_per_s(rays.len(), start);
        let start = Instant::now();
        trace_streams(
            prepared,
            rays,
            clustering,
            &mut hits,
            &mut TraceCounters::default(),
            &mut scratch,
        );
        let streams = mrays_per_s(rays.len(), start);
        for (limit, cut) in &cuts {
            let mut c = TraceCounters::default();
            let start = Instant::now();
            let tally = prepared
                .bvh
                .closest_deferred(rays, cut, &mut hits, &mut c, INTERLEAVE);
            let v = mrays_per_s(rays.len(), start);
            let disagreements = hits.iter().zip(expected).filter(|(a, b)| a != b).count();
            eprintln!(
                "bench: treelet sweep round {round}: {} KiB, {} treelets: {v:.3} Mrays/s, {:.2}x per-ray {INTERLEAVE} at once (streams {:.2}x), {disagreements} disagreements",
                limit >> 10,
                cut.len(),
                v / interleaved,
                streams / interleaved
            );
            runs.push(TreeletRun {
                round,
                limit_bytes: *limit,
                treelets: cut.len(),
                mrays_per_s: v,
                against_interleaved: v / interleaved,
                streams_against_interleaved: streams / interleaved,
                first_pass_per_ray: tally.first_pass as f64 / n,
                second_pass_per_ray: tally.second_pass as f64 / n,
                culled_per_ray: tally.culled as f64 / n,
                node_tests_per_ray: c.node_tests as f64 / n,
                disagreements,
            });
        }
    }
    runs
}

/// Traces `rays` per ray over the four-wide tree and over the eight-wide one, one ray at a
/// time and [`INTERLEAVE`] at once, then [`INTERLEAVE`] at once in the order of `pixels`,
/// then as `clustering`'s streams, each back to back, three rounds; `expected` holds
/// per-ray traversal's hits. Empty where the CPU has no AVX2.
fn eight_wide_rounds(
    prepared: &Prepared,
    rays: &[Ray],
    expected: &[Hit],
    pixels: &[u64],
    clustering: &cluster::Clustering,
) -> Vec<EightWideRound> {
    #[cfg(target_arch = "x86_64")]
    if let Some(e) = prepared.bvh.eight_wide() {
        let bvh = &prepared.bvh;
        let ids: Vec<u32> = (0..rays.len() as u32).collect();
        let n = rays.len().max(1) as f64;
        let mut hits = vec![Hit::MISS; rays.len()];
        let by_pixel = in_key_order(rays, pixels.iter().copied());
        let by_cluster: Vec<Ray> = clustering.order.iter().map(|&i| rays[i as usize]).collect();
        let expected_by_cluster: Vec<Hit> = clustering
            .order
            .iter()
            .map(|&i| expected[i as usize])
            .collect();
        let (mut four_scratch, mut eight_scratch) =
            (StreamScratch::default(), StreamScratch::default());
        let mut rounds = Vec::new();
        for _ in 0..3 {
            let mut round = EightWideRound {
                four_nodes: bvh.node_count(),
                eight_nodes: e.len(),
                ..EightWideRound::default()
            };
            for at_once in [1, INTERLEAVE] {
                let (mut four, mut eight) = (TraceCounters::default(), TraceCounters::default());
                let start = Instant::now();
                bvh.closest_interleaved(rays, &ids, &mut hits, &mut four, at_once);
                let four_rate = mrays_per_s(rays.len(), start);
                let start = Instant::now();
                bvh.closest_interleaved_eight(&e, rays, &ids, &mut hits, &mut eight, at_once);
                let eight_rate = mrays_per_s(rays.len(), start);
                round.disagreements += hits.iter().zip(expected).filter(|(a, b)| a != b).count();
                if at_once == 1 {
                    (round.four_one, round.eight_one) = (four_rate, eight_rate);
                } else {
                    (round.four_interleaved, round.eight_interleaved) = (four_rate, eight_rate);
                }
                round.four_node_visits_per_ray = four.node_fetches as f64 / n;
                round.eight_node_visits_per_ray = eight.node_fetches as f64 / n;
                round.four_node_tests_per_ray = four.node_tests as f64 / n;
                round.eight_node_tests_per_ray = eight.node_tests as f64 / n;
            }
            let mut no_counts = TraceCounters::default();
            let start = Instant::now();
            bvh.closest_interleaved(&by_pixel, &ids, &mut hits, &mut no_counts, INTERLEAVE);
            round.four_pixel_interleaved = mrays_per_s(rays.len(), start);
            let start = Instant::now();
            bvh.closest_interleaved_eight(
                &e,
                &by_pixel,
                &ids,
                &mut hits,
                &mut no_counts,
                INTERLEAVE,
            );
            round.eight_pixel_interleaved = mrays_per_s(rays.len(), start);
            let (mut four, mut eight) = (TraceCounters::default(), TraceCounters::default());
            let start = Instant::now();
            each_cluster(clustering, &ids, &mut hits, |ids, out| {
                bvh.closest_stream(&by_cluster, ids, out, &mut four, &mut four_scratch);
            });
            round.four_stream = mrays_per_s(rays.len(), start);
            let start = Instant::now();
            each_cluster(clustering, &ids, &mut hits, |ids, out| {
                bvh.closest_stream_eight(&e, &by_cluster, ids, out, &mut eight, &mut eight_scratch);
            });
            round.eight_stream = mrays_per_s(rays.len(), start);
            round.stream_disagreements = hits
                .iter()
                .zip(&expected_by_cluster)
                .filter(|(a, b)| a != b)
                .count();
            round.four_stream_fetches_per_ray = four.node_fetches as f64 / n;
            round.eight_stream_fetches_per_ray = eight.node_fetches as f64 / n;
            rounds.push(round);
        }
        return rounds;
    }
    let _ = (prepared, rays, expected, pixels, clustering);
    Vec::new()
}

/// What to do besides the renders' comparisons, from the command line.
pub struct Options {
    /// Rays to trace, of the paths reaching `depth`.
    pub rays: u32,
    /// The bounce the rays are made at (1: the camera rays' first bounce).
    pub depth: u32,
    /// The directory to dump the rays and hits into, for the Embree comparison.
    pub dump: Option<std::path::PathBuf>,
    /// Hand-off thresholds to sweep.
    pub solo_sweep: Vec<usize>,
    /// Numbers of handed-over descents at once to sweep, with each hand-off threshold.
    pub interleave_sweep: Vec<usize>,
    /// Treelet size limits (KiB) of deferred traversal to sweep.
    pub treelet_sweep: Vec<usize>,
    /// Rounds of [`Bounds`].
    pub bounds_rounds: usize,
}

/// Traces `clustering`'s clusters of `rays` as streams with each threshold of `solos` and
/// each number of descents at once of `interleaves` (either may be empty: its default),
/// three rounds, each round starting with unsorted per-ray traversal as its yardstick.
fn sweep_solo(
    prepared: &Prepared,
    rays: &[Ray],
    clustering: &cluster::Clustering,
    hits: &mut [Hit],
    solos: &[usize],
    interleaves: &[usize],
) -> Vec<SoloRun> {
    let mut runs = Vec::new();
    if solos.is_empty() && interleaves.is_empty() {
        return runs;
    }
    let or_default = |v: &[usize], d: usize| if v.is_empty() { vec![d] } else { v.to_vec() };
    let settings: Vec<(usize, usize)> = or_default(solos, SOLO_BELOW)
        .into_iter()
        .flat_map(|solo| {
            or_default(interleaves, STREAM_INTERLEAVE)
                .into_iter()
                .map(move |k| (solo, k))
        })
        .collect();
    let n = rays.len().max(1) as f64;
    let mut scratch = StreamScratch::default();
    #[cfg(target_arch = "x86_64")]
    let eight = prepared.bvh.eight_wide();
    let widths: &[usize] = if cfg!(target_arch = "x86_64") {
        &[4, 8]
    } else {
        &[4]
    };
    let seq: Vec<u32> = (0..rays.len() as u32).collect();
    let mut per_ray_at_once = 0.0;
    for round in 0..3 {
        let mut c = TraceCounters::default();
        let start = Instant::now();
        for r in rays {
            std::hint::black_box(prepared.bvh.closest(r, &mut c));
        }
        let unsorted = mrays_per_s(rays.len(), start);
        for (&(solo, interleave), &width) in settings
            .iter()
            .flat_map(|s| widths.iter().map(move |w| (s, w)))
        {
            scratch.solo_below = solo;
            scratch.interleave = interleave;
            if width == 4 {
                let start = Instant::now();
                let mut c = TraceCounters::default();
                prepared
                    .bvh
                    .closest_interleaved(rays, &seq, hits, &mut c, interleave);
                per_ray_at_once = mrays_per_s(rays.len(), start);
            }
            let mut c = TraceCounters::default();
            let start = Instant::now();
            if width == 4 {
                trace_streams(prepared, rays, clustering, hits, &mut c, &mut scratch);
            } else {
                #[cfg(target_arch = "x86_64")]
                {
                    let Some(e) = &eight else {
                        continue;
                    };
                    each_cluster(clustering, &clustering.order, hits, |ids, out| {
                        let bvh = &prepared.bvh;
                        bvh.closest_stream_eight(e, rays, ids, out, &mut c, &mut scratch);
                    });
                }
            }
            let v = mrays_per_s(rays.len(), start);
            eprintln!(
                "bench: solo sweep round {round}: {width}-wide, below {solo}, {interleave} at once: {v:.3} Mrays/s, {:.2}x unsorted; per ray {interleave} at once {per_ray_at_once:.3} Mrays/s",
                v / unsorted
            );
            runs.push(SoloRun {
                round,
                width,
                solo_below: solo,
                interleave,
                mrays_per_s: v,
                against_unsorted: v / unsorted,
                per_ray_at_once_mrays_per_s: per_ray_at_once,
                node_tests_per_ray: c.node_tests as f64 / n,
                node_fetches_per_ray: c.node_fetches as f64 / n,
            });
        }
    }
    runs
}

/// Traces each cluster of `clustering` as one stream.
fn trace_streams(
    prepared: &Prepared,
    rays: &[Ray],
    clustering: &cluster::Clustering,
    hits: &mut [Hit],
    counters: &mut TraceCounters,
    scratch: &mut StreamScratch,
) {
    each_cluster(clustering, &clustering.order, hits, |ids, out| {
        prepared
            .bvh
            .closest_stream(rays, ids, out, counters, scratch);
    });
}

/// Calls `trace(ids, out)` for each cluster of `clustering` in turn, with the cluster's
/// range of `ids` (the rays to trace) and of `hits` (where their hits go).
fn each_cluster(
    clustering: &cluster::Clustering,
    ids: &[u32],
    hits: &mut [Hit],
    mut trace: impl FnMut(&[u32], &mut [Hit]),
) {
    for c in &clustering.clusters {
        let range = c.start as usize..(c.start + c.len) as usize;
        trace(&ids[range.clone()], &mut hits[range]);
    }
}

/// Camera rays through pseudo-random pixels, then `depth` cosine-distributed bounces from
/// each hit: the rays of that depth of the paths that reach it (1: the first bounce), each
/// with the Morton code of its pixel (its place in tile order).
fn bounce_rays(prepared: &Prepared, count: u32, depth: u32) -> Vec<(Ray, u64)> {
    let scene = &prepared.scene;
    let desc = scene
        .cameras
        .first()
        .copied()
        .unwrap_or_else(|| CameraDesc::framing(prepared.bounds.0, prepared.bounds.1));
    let camera = Camera::new(&desc, 256, 256);
    let mut counters = TraceCounters::default();
    (0..count)
        .filter_map(|i| {
            let k = PathKey::new(99, i, 0);
            let (x, y) = (k.uniform(0, 0) * 256.0, k.uniform(0, 1) * 256.0);
            let mut ray = camera.ray(x, y);
            let pixel = cluster::morton3(x as u32, y as u32, 0);
            for bounce in 0..depth.max(1) {
                let hit = prepared.bvh.closest(&ray, &mut counters);
                if !hit.is_hit() {
                    return None;
                }
                let hp = scene.hit_point(hit.prim, hit.u, hit.v);
                let n = if hp.ng.dot(ray.dir) > 0.0 {
                    -hp.ng
                } else {
                    hp.ng
                };
                let d = Frame::from_normal(n).to_world(cosine_hemisphere(k.uniform2(bounce, 2)));
                ray = spawn_ray(hp.p, n, d);
            }
            Some((ray, pixel))
        })
        .collect()
}

fn mrays_per_s(rays: usize, start: Instant) -> f64 {
    rays as f64 / start.elapsed().as_secs_f64().max(1e-9) / 1e6
}

/// Measures the three layouts on `count` depth-1 rays of `prepared`'s scene, and sorting
/// and streaming with clustering parameters `params`.
pub fn compare(
    prepared: &Prepared,
    params: &ClusterParams,
    name: &str,
    options: &Options,
) -> Result<LayoutResult> {
    let (rays, pixels): (Vec<Ray>, Vec<u64>) = bounce_rays(prepared, options.rays, options.depth)
        .into_iter()
        .unzip();
    let tris = &prepared.scene.positions;
    let obvhs_tris: Vec<obvhs::triangle::Triangle> = tris
        .iter()
        .map(|t| obvhs::triangle::Triangle {
            v0: t[0].into(),
            v1: t[1].into(),
            v2: t[2].into(),
        })
        .collect();
    let build = obvhs::BvhBuildParams::medium_build();
    let start = Instant::now();
    let cwbvh =
        obvhs::cwbvh::builder::build_cwbvh_from_tris(&obvhs_tris, build, &mut Default::default());
    let cwbvh_build_s = start.elapsed().as_secs_f64();
    let bvh2 =
        obvhs::bvh2::builder::build_bvh2_from_tris(&obvhs_tris, build, &mut Default::default());

    let mut counters = TraceCounters::default();
    let start = Instant::now();
    let ours: Vec<f32> = rays
        .iter()
        .map(|r| prepared.bvh.closest(r, &mut counters).t)
        .collect();
    let ours_wide = mrays_per_s(rays.len(), start);
    let mut hits = vec![Hit::MISS; rays.len()];
    let ids: Vec<u32> = (0..rays.len() as u32).collect();
    let start = Instant::now();
    prepared.bvh.closest_interleaved(
        &rays,
        &ids,
        &mut hits,
        &mut TraceCounters::default(),
        INTERLEAVE,
    );
    let interleaved = mrays_per_s(rays.len(), start);
    if let Some(dir) = &options.dump {
        dump_rays(
            &dir.join(name),
            &prepared.scene.positions,
            &rays,
            &ours,
            (ours_wide, interleaved),
        )?;
    }

    let intersect = |indices: &[u32], ray: &ObvhsRay, id: usize| {
        let [p0, p1, p2] = tris[indices[id] as usize];
        let r = Ray {
            origin: ray.origin.into(),
            dir: ray.direction.into(),
            t_max: ray.tmax,
        };
        ShearedRay::new(&r)
            .intersect(p0, p1, p2, ray.tmax)
            .map_or(f32::INFINITY, |h| h.0)
    };
    let convert = |r: &Ray| ObvhsRay::new(r.origin.into(), r.dir.into(), 0.0, r.t_max);
    let start = Instant::now();
    let cw: Vec<f32> = rays
        .iter()
        .map(|r| {
            let mut hit = RayHit::none();
            cwbvh.ray_traverse(convert(r), &mut hit, |ray, id| {
                intersect(&cwbvh.primitive_indices, ray, id)
            });
            hit.t
        })
        .collect();
    let obvhs_cwbvh = mrays_per_s(rays.len(), start);
    let start = Instant::now();
    for r in &rays {
        let mut hit = RayHit::none();
        bvh2.ray_traverse(convert(r), &mut hit, |ray, id| {
            intersect(&bvh2.primitive_indices, ray, id)
        });
        std::hint::black_box(hit.t);
    }
    let obvhs_bvh2 = mrays_per_s(rays.len(), start);
    // Sorting alone, then streams, on the same rays.
    let (lo, hi) = prepared.bounds;
    let start = Instant::now();
    let clustering = cluster::cluster(&rays, &ids, lo, hi, params);
    let cluster_s = start.elapsed().as_secs_f64();
    let mut sorted_counters = TraceCounters::default();
    let start = Instant::now();
    for &id in &clustering.order {
        std::hint::black_box(
            prepared
                .bvh
                .closest(&rays[id as usize], &mut sorted_counters),
        );
    }
    let sorted_per_ray = mrays_per_s(rays.len(), start);
    let mut stream_counters = TraceCounters::default();
    let mut scratch = StreamScratch::default();
    // In cluster order: `hits` keeps the per-ray hits, in ray order, for the bounds.
    let mut stream_hits = vec![Hit::MISS; rays.len()];
    let start = Instant::now();
    trace_streams(
        prepared,
        &rays,
        &clustering,
        &mut stream_hits,
        &mut stream_counters,
        &mut scratch,
    );
    let sorted_stream = mrays_per_s(rays.len(), start);
    let tally = scratch.tally;
    let solo_sweep = sweep_solo(
        prepared,
        &rays,
        &clustering,
        &mut stream_hits,
        &options.solo_sweep,
        &options.interleave_sweep,
    );
    let treelet_sweep = sweep_treelets(prepared, &rays, &clustering, &hits, &options.treelet_sweep);
    let eight_wide = eight_wide_rounds(prepared, &rays, &hits, &pixels, &clustering);
    let n = rays.len().max(1) as f64;
    let bounds = bounds(
        prepared,
        &rays,
        &hits,
        &pixels,
        &clustering,
        options.bounds_rounds,
    );
    Ok(LayoutResult {
        bounds,
        sorted_per_ray_mrays_per_s: sorted_per_ray,
        sorted_stream_mrays_per_s: sorted_stream,
        clusters: clustering.clusters.len(),
        stream_node_fetches_per_ray: stream_counters.node_fetches as f64 / n,
        stream_node_tests_per_ray: stream_counters.node_tests as f64 / n,
        stream_filter_node_tests_per_ray: tally.filter_node_tests as f64 / n,
        stream_unsplit_node_tests_per_ray: tally.unsplit_node_tests as f64 / n,
        stream_deferred_per_ray: tally.deferred as f64 / n,
        stream_leaf_rays_per_list: tally.leaf_rays as f64 / tally.leaf_lists.max(1) as f64,
        stream_leaf_tri_share: tally.leaf_tri_tests as f64
            / stream_counters.tri_tests.max(1) as f64,
        per_ray_node_tests_per_ray: counters.node_tests as f64 / n,
        cluster_s,
        solo_sweep,
        treelet_sweep,
        eight_wide,
        rays: rays.len(),
        ours_mrays_per_s: ours_wide,
        interleaved_per_ray_mrays_per_s: interleaved,
        obvhs_bvh2_mrays_per_s: obvhs_bvh2,
        obvhs_cwbvh_mrays_per_s: obvhs_cwbvh,
        cwbvh_build_s,
        cwbvh_disagreements: ours
            .iter()
            .zip(&cw)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count(),
    })
}

/// Writes the triangles (9 f32 each), the rays (origin and direction, 6 f32 each), our hit
/// distances (f32, infinity for a miss), little-endian, as `<prefix>.tris.f32`, `.rays.f32`
/// and `.t.f32`, and as `.json` our single-thread rates, per ray one at a time and
/// [`INTERLEAVE`] at once: the input of `coordinator/scripts/embree_compare.py`.
fn dump_rays(
    prefix: &Path,
    tris: &[[glam::Vec3; 3]],
    rays: &[Ray],
    t: &[f32],
    (one_at_a_time, interleaved): (f64, f64),
) -> Result<()> {
    let write = |ext: &str, floats: &mut dyn Iterator<Item = f32>| -> Result<()> {
        let path = prefix.with_extension(ext);
        let bytes: Vec<u8> = floats.flat_map(f32::to_le_bytes).collect();
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
    };
    write(
        "tris.f32",
        &mut tris
            .iter()
            .flat_map(|t| t.iter().flat_map(|v| v.to_array())),
    )?;
    write(
        "rays.f32",
        &mut rays
            .iter()
            .flat_map(|r| r.origin.to_array().into_iter().chain(r.dir.to_array())),
    )?;
    write("t.f32", &mut t.iter().copied())?;
    let json = serde_json::json!({
        "rays": rays.len(),
        "triangles": tris.len(),
        "ours_mrays_per_s": one_at_a_time,
        "ours_interleaved_mrays_per_s": interleaved,
        "interleave": INTERLEAVE,
    });
    let path = prefix.with_extension("json");
    std::fs::write(&path, json.to_string())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// What `clustrace bench --trace-once` traces, after the same preparation every time (the
/// rays-only benchmark's rays at `--ray-depth`, their clustering, and their copies in pixel
/// and cluster order), so that
/// under a cache simulator the difference between a run and the one of [`TraceOnce::None`]
/// is the trace's own ([`super::cache_misses`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TraceOnce {
    /// Nothing: the preparation alone.
    None,
    /// Per ray, [`INTERLEAVE`] at once, in the order the rays were made.
    Unsorted,
    /// Per ray, [`INTERLEAVE`] at once, in the Morton order of the rays' pixels (as a
    /// render's wavefront meets them).
    Pixel,
    /// The clusters' streams, the rays in cluster order.
    Streams,
}

/// The traversal's own counts of one [`trace_once`].
#[derive(Debug, Default, Serialize, serde::Deserialize)]
pub struct TraceOnceCounts {
    pub rays: usize,
    pub clusters: usize,
    pub node_fetches: u64,
    pub node_tests: u64,
    pub tri_tests: u64,
}

/// Prepares the rays of `count` paths at bounce `depth` of `prepared`'s scene as
/// [`TraceOnce`] says, then traces them once as `what` names, on this thread.
pub fn trace_once(
    prepared: &Prepared,
    params: &ClusterParams,
    count: u32,
    depth: u32,
    what: TraceOnce,
) -> TraceOnceCounts {
    let (rays, pixels): (Vec<Ray>, Vec<u64>) =
        bounce_rays(prepared, count, depth).into_iter().unzip();
    let ids: Vec<u32> = (0..rays.len() as u32).collect();
    let (lo, hi) = prepared.bounds;
    let clustering = cluster::cluster(&rays, &ids, lo, hi, params);
    let by_pixel = in_key_order(&rays, pixels.iter().copied());
    let by_cluster: Vec<Ray> = clustering.order.iter().map(|&i| rays[i as usize]).collect();
    let mut hits = vec![Hit::MISS; rays.len()];
    let mut counters = TraceCounters::default();
    let bvh = &prepared.bvh;
    match what {
        TraceOnce::None => {}
        TraceOnce::Unsorted | TraceOnce::Pixel => {
            let rays = if what == TraceOnce::Pixel {
                &by_pixel
            } else {
                &rays
            };
            bvh.closest_interleaved(rays, &ids, &mut hits, &mut counters, INTERLEAVE);
        }
        TraceOnce::Streams => {
            let mut scratch = StreamScratch::default();
            each_cluster(&clustering, &ids, &mut hits, |ids, out| {
                bvh.closest_stream(&by_cluster, ids, out, &mut counters, &mut scratch);
            });
        }
    }
    std::hint::black_box(&hits);
    TraceOnceCounts {
        rays: rays.len(),
        clusters: clustering.clusters.len(),
        node_fetches: counters.node_fetches,
        node_tests: counters.node_tests,
        tri_tests: counters.tri_tests,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trace_once_traces_the_same_rays_in_each_order_and_nothing_for_none() {
        let prepared =
            Prepared::new(clustrace_common::procedural::cornell_spheres(2000).to_scene());
        let params = ClusterParams::default();
        let run = |what| trace_once(&prepared, &params, 20_000, 1, what);
        let (none, unsorted, pixel, streams) = (
            run(TraceOnce::None),
            run(TraceOnce::Unsorted),
            run(TraceOnce::Pixel),
            run(TraceOnce::Streams),
        );
        // The preparation is the same every time: a simulated run less `none` is the trace.
        for r in [&unsorted, &pixel, &streams] {
            assert_eq!((r.rays, r.clusters), (none.rays, none.clusters));
        }
        assert!(none.rays > 10_000, "{none:?}");
        assert_eq!(
            (none.node_fetches, none.node_tests, none.tri_tests),
            (0, 0, 0)
        );
        // Per-ray traversal's work does not depend on the order: pixel order is a
        // permutation of the same rays.
        assert!(unsorted.node_tests > 0, "{unsorted:?}");
        assert_eq!(
            (pixel.node_fetches, pixel.node_tests, pixel.tri_tests),
            (
                unsorted.node_fetches,
                unsorted.node_tests,
                unsorted.tri_tests
            )
        );
        // A stream fetches each node once for its cluster's rays.
        assert!(streams.node_fetches < unsorted.node_fetches, "{streams:?}");
    }

    #[test]
    fn rays_at_depth_two_start_where_the_same_paths_rays_at_depth_one_end() {
        let prepared =
            Prepared::new(clustrace_common::procedural::cornell_spheres(2000).to_scene());
        let (one, two) = (
            bounce_rays(&prepared, 3000, 1),
            bounce_rays(&prepared, 3000, 2),
        );
        assert!(
            two.len() > 1000 && two.len() <= one.len(),
            "{} {}",
            two.len(),
            one.len()
        );
        // The paths that reach depth 2 are a subsequence of those reaching depth 1, in order.
        let mut counters = TraceCounters::default();
        let mut ends = one.iter().filter_map(|(r, pixel)| {
            let hit = prepared.bvh.closest(r, &mut counters);
            hit.is_hit().then(|| (r.origin + r.dir * hit.t, *pixel))
        });
        for (r, pixel) in &two {
            let found = ends.any(|(end, p)| p == *pixel && end.distance(r.origin) < 1e-3);
            assert!(found, "no depth-1 ray ends where {r:?} starts");
        }
    }
}
