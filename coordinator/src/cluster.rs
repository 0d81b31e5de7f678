//! Clustering of one depth's rays: pure, synchronous and free of I/O.
//!
//! A ray's key is (direction bin, origin cell). The direction is mapped to the unit square
//! with the octahedral map and binned on an N×N grid, so each bin covers a solid angle of
//! about 4π/N² (the paper's ε; `dir_bins` = N). The origin is quantized inside the scene
//! bounds to a 2^level grid per axis and its Morton code taken (the ray's "place of birth").
//! Keys of up to [`COUNTING_SORT_MAX_BITS`] bits (those the automatic sizing makes) are
//! sorted with the ray ids by one counting pass (a radix sort of a single digit), longer ones
//! by an LSD radix sort of 8-bit digits over the bits in use. The sorted runs of equal keys
//! are cut into clusters: a run longer than `max_size` is split, and runs shorter than
//! `min_size` are merged with their sorted neighbours until the cluster reaches `min_size`.
//!
//! Clustering only reorders: every input id appears exactly once in the output order.

use glam::{Vec2, Vec3};
use mem_prefetch::prefetch_read_data;
use rayon::prelude::*;

use clustrace_common::ray::Ray;
use clustrace_common::trace::{Cluster, Traversal};

/// How rays are grouped.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ClusterParams {
    /// N: the direction grid is N×N bins over the octahedral map (ε ≈ 4π/N² sr).
    pub dir_bins: u32,
    /// Bits per axis of the origin grid (2^level cells per axis).
    pub origin_level: u32,
    /// Clusters smaller than this are merged with their sorted neighbours.
    pub min_size: u32,
    /// Clusters larger than this are split.
    pub max_size: u32,
    /// Choose `dir_bins` and `origin_level` per depth from the depth's ray count
    /// ([`ClusterParams::sized_for`]); when false they are used as given.
    pub auto_size: bool,
    /// Which half of the key sorts first: clusters of one direction bin follow each other
    /// across the scene, or clusters of one origin cell follow each other across directions.
    pub order: KeyOrder,
}

/// The major half of a cluster key.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum KeyOrder {
    /// Direction bin, then origin cell (the paper's grouping by direction first).
    #[default]
    Direction,
    /// Origin cell, then direction bin.
    Origin,
}

impl Default for ClusterParams {
    fn default() -> Self {
        // ε = 0.8 sr (4×4 bins), 4³ cells, at least 256 rays: measured on 1 M depth-1 rays of
        // the 1 M-triangle benchmark scene (BENCHMARKS.md).
        ClusterParams {
            dir_bins: 4,
            origin_level: 2,
            min_size: 256,
            max_size: 4096,
            auto_size: true,
            order: KeyOrder::Origin,
        }
    }
}

/// Rays per key the automatic sizing aims at: about what the fixed default gives 1 M rays
/// (16 direction bins × 64 cells), the setting measured best on the benchmark's depth-1 rays.
pub const AUTO_RAYS_PER_KEY: usize = 1024;

impl ClusterParams {
    /// The parameters for a depth of `rays` rays. With `auto_size`, the key space is sized so
    /// that a key holds about [`AUTO_RAYS_PER_KEY`] rays when rays spread evenly: few rays
    /// get coarse bins and cells (a wide ε, large cells), so that clusters are not cut into
    /// single rays; many rays get finer ones, so that a cluster's rays stay close in
    /// direction and origin. Keys are split 1 : 4 between direction bins and origin cells,
    /// as in the default: for K keys, 8^L cells with L = round(log8(K / 16)) and N×N
    /// direction bins with N = round(√(K / 8^L)).
    pub fn sized_for(&self, rays: usize) -> ClusterParams {
        if !self.auto_size {
            return *self;
        }
        let keys = (rays as f64 / AUTO_RAYS_PER_KEY as f64).max(1.0);
        let level = (keys / 16.0).log(8.0).round().clamp(0.0, 7.0) as u32;
        let cells = f64::from(1u32 << (3 * level));
        let dir_bins = (keys / cells).sqrt().round().clamp(1.0, 64.0) as u32;
        ClusterParams {
            dir_bins,
            origin_level: level,
            ..*self
        }
    }

    /// ε of these parameters: the mean solid angle of a direction bin, in steradians.
    pub fn solid_angle(&self) -> f32 {
        4.0 * std::f32::consts::PI / (self.dir_bins * self.dir_bins) as f32
    }

    /// The grid size N whose bins cover at most the solid angle `epsilon` (steradians).
    pub fn dir_bins_for_solid_angle(epsilon: f32) -> u32 {
        ((4.0 * std::f32::consts::PI / epsilon).sqrt().ceil() as u32).clamp(1, 1 << 12)
    }
}

/// When clustered mode sorts a depth's rays.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ClusterPolicy {
    /// Sort every depth.
    Always,
    /// Sort a depth only where it is expected to pay (see [`decide`]).
    #[default]
    Auto,
}

/// Rays per depth below which sorting is not expected to pay when clusters are traced ray by
/// ray: at about 150 k rays per depth sorted tracing was 0.97–1.07× unsorted, at 1 M it was
/// 1.2–1.7× (BENCHMARKS.md).
pub const AUTO_MIN_RAYS: usize = 256 * 1024;

/// The same for clusters traced as streams: sorted streams beat both the unsorted wavefront
/// and unsorted streams down to the 80 k rays of the sphere scenes' depth 5 (1.15× and 1.32×
/// the wavefront on 1 M and 5 M triangles, where unsorted streams were 0.88× and 0.92×;
/// BENCHMARKS.md, "The automatic policy with streams"). That was against the wavefront
/// before its per-ray descents went four at once, and is not measured again per depth since.
/// Below 80 k rays it is not measured: 32 Ki is where a depth's keys, sized to about a
/// thousand rays each, no longer make more than a few dozen clusters.
pub const AUTO_MIN_STREAM_RAYS: usize = 32 * 1024;

/// BVH size below which sorting is not expected to pay for clusters traced ray by ray: such
/// a tree stays in the caches whatever the ray order, and the sort is pure cost (the
/// 10 k-triangle scene, 1 MB).
pub const AUTO_MIN_BVH_BYTES: usize = 8 << 20;

/// BVH size below which unsorted streams beat per-ray descents, and above which streams are
/// sorted. Below it the whole tree sits in the first-level cache, and a stream tests each
/// node against its rays in one tight loop: on the Cornell box (36 triangles, a few
/// kilobytes) unsorted streams were 1.17× the unsorted wavefront end to end [1.04, 1.29] and
/// sorted ones 0.99×; twice a core's first-level data cache. Above it, since streams gather
/// their rays before tracing them, sorted streams beat the wavefront (per-ray descents four
/// at once) on 10 k triangles (1 MB of BVH) too: 1.12× end to end [1.08, 1.15] in five
/// rounds, where unsorted per-ray traversal was 0.99× (BENCHMARKS.md, "Gathering a
/// cluster's rays first").
pub const AUTO_MAX_UNSORTED_STREAM_BVH_BYTES: usize = 64 << 10;

/// What the automatic policy chose for one set of rays, and why.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Decision {
    /// Whether the rays are sorted into clusters.
    pub sort: bool,
    /// How the clusters (or unsorted chunks) are traversed.
    pub traversal: Traversal,
    /// Why, for the statistics.
    pub why: &'static str,
}

/// Whether to sort `rays` rays over a BVH of `bvh_bytes` for clusters traced by
/// `traversal`, and how to traverse them. Camera rays are never sorted by the automatic
/// policy: generated in tile order they are coherent already, and sorting them lost (0.89×
/// on the largest real model ray by ray; as streams against the wavefront's four descents at
/// once, the real model went from 0.94× to 0.99× end to end when its camera rays were left
/// unsorted, BENCHMARKS.md). With streams they are traced as unsorted streams of consecutive
/// rays, a block of neighbouring pixels each: depth 0 then traced 1.12× (the real model) to
/// 1.50× (5 M triangles) as fast as the wavefront's per-ray descents, medians of five paired
/// rounds whose A/A was 1.00× and 1.12× (BENCHMARKS.md, fifth session). Other rays fall back
/// to per-ray traversal wherever the policy does not sort them, except over a tree small
/// enough for the first-level cache.
pub fn decide(
    policy: ClusterPolicy,
    camera_rays: bool,
    rays: usize,
    bvh_bytes: usize,
    traversal: Traversal,
) -> Decision {
    let (sort, traversal, why) = match (policy, traversal) {
        (ClusterPolicy::Always, t) => (true, t, "policy always"),
        (ClusterPolicy::Auto, Traversal::PerRay) if bvh_bytes < AUTO_MIN_BVH_BYTES => (
            false,
            Traversal::PerRay,
            "the BVH fits in cache: sorting only costs",
        ),
        (ClusterPolicy::Auto, Traversal::Stream)
            if bvh_bytes < AUTO_MAX_UNSORTED_STREAM_BVH_BYTES =>
        {
            (
                false,
                Traversal::Stream,
                "the BVH fits in the first-level cache: unsorted streams share all of it",
            )
        }
        (ClusterPolicy::Auto, Traversal::Stream) if camera_rays => (
            false,
            Traversal::Stream,
            "camera rays are coherent in tile order: unsorted streams",
        ),
        (ClusterPolicy::Auto, Traversal::Stream) if rays < AUTO_MIN_STREAM_RAYS => (
            false,
            Traversal::PerRay,
            "too few rays to fill a stream's clusters",
        ),
        (ClusterPolicy::Auto, Traversal::Stream) => (
            true,
            Traversal::Stream,
            "streams over a BVH larger than the first-level cache",
        ),
        (ClusterPolicy::Auto, Traversal::PerRay) if camera_rays => (
            false,
            Traversal::PerRay,
            "camera rays are coherent in tile order",
        ),
        (ClusterPolicy::Auto, Traversal::PerRay) if rays < AUTO_MIN_RAYS => (
            false,
            Traversal::PerRay,
            "too few rays for coherent clusters",
        ),
        (ClusterPolicy::Auto, Traversal::PerRay) => (
            true,
            Traversal::PerRay,
            "many rays over a BVH larger than the caches",
        ),
    };
    Decision {
        sort,
        traversal,
        why,
    }
}

/// The rays of one depth in cluster order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clustering {
    /// Ray ids, cluster after cluster.
    pub order: Vec<u32>,
    /// Ranges of `order`.
    pub clusters: Vec<Cluster>,
}

/// The octahedral map of a unit direction onto [0, 1]².
pub fn octahedral(d: Vec3) -> Vec2 {
    let l1 = d.x.abs() + d.y.abs() + d.z.abs();
    let (x, y) = (d.x / l1, d.y / l1);
    let (x, y) = if d.z < 0.0 {
        ((1.0 - y.abs()) * x.signum(), (1.0 - x.abs()) * y.signum())
    } else {
        (x, y)
    };
    Vec2::new(x * 0.5 + 0.5, y * 0.5 + 0.5)
}

/// Spreads the low 21 bits of `v` to every third bit.
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | x << 32) & 0x1f_0000_0000_ffff;
    x = (x | x << 16) & 0x1f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// The Morton code of a cell `(x, y, z)` (each below 2^21).
pub fn morton3(x: u32, y: u32, z: u32) -> u64 {
    spread3(u64::from(x)) | spread3(u64::from(y)) << 1 | spread3(u64::from(z)) << 2
}

/// The cluster key of `ray` for scene bounds `(lo, hi)`.
pub fn key(ray: &Ray, lo: Vec3, hi: Vec3, params: &ClusterParams) -> u64 {
    KeySpace::new(lo, hi, params).key(ray)
}

/// What the keys of one clustering share, computed once rather than per ray.
struct KeySpace {
    lo: Vec3,
    /// Origin cells per scene unit, per axis.
    scale: Vec3,
    cells: u32,
    dir_bins: u32,
    /// Shift of the major half of the key.
    major_shift: u32,
    order: KeyOrder,
}

impl KeySpace {
    fn new(lo: Vec3, hi: Vec3, params: &ClusterParams) -> KeySpace {
        let cells = 1u32 << params.origin_level;
        KeySpace {
            lo,
            scale: cells as f32 / (hi - lo).max(Vec3::splat(1e-30)),
            cells,
            dir_bins: params.dir_bins,
            major_shift: match params.order {
                KeyOrder::Direction => 3 * params.origin_level,
                KeyOrder::Origin => dir_bits(params),
            },
            order: params.order,
        }
    }

    #[inline]
    fn key(&self, ray: &Ray) -> u64 {
        let n = self.dir_bins;
        let uv = octahedral(ray.dir);
        let bx = ((uv.x * n as f32) as u32).min(n - 1);
        let by = ((uv.y * n as f32) as u32).min(n - 1);
        let dir_bin = u64::from(by * n + bx);
        // `as u32` saturates: origins outside the box (and NaN) fall into the border cells.
        let c = (ray.origin - self.lo) * self.scale;
        let q = |c: f32| (c as u32).min(self.cells - 1);
        let cell = morton3(q(c.x), q(c.y), q(c.z));
        match self.order {
            KeyOrder::Direction => dir_bin << self.major_shift | cell,
            KeyOrder::Origin => cell << self.major_shift | dir_bin,
        }
    }
}

/// Bits of a key's direction bin.
fn dir_bits(params: &ClusterParams) -> u32 {
    let dir = u64::from(params.dir_bins) * u64::from(params.dir_bins);
    64 - (dir.max(2) - 1).leading_zeros()
}

/// Number of bits a key of `params` uses.
pub fn key_bits(params: &ClusterParams) -> u32 {
    dir_bits(params) + 3 * params.origin_level
}

/// Sorts `v` by `key` with an LSD radix sort over the low `bits` bits of the key (8-bit
/// digits); stable, so equal keys keep their input order.
pub fn radix_sort_by<T: Copy + Default>(v: &mut Vec<T>, bits: u32, key: impl Fn(&T) -> u64) {
    let mut tmp = vec![T::default(); v.len()];
    let mut shift = 0;
    while shift < bits {
        let mut counts = [0usize; 257];
        for x in v.iter() {
            counts[((key(x) >> shift) & 0xff) as usize + 1] += 1;
        }
        for i in 0..256 {
            counts[i + 1] += counts[i];
        }
        for &x in v.iter() {
            let d = ((key(&x) >> shift) & 0xff) as usize;
            tmp[counts[d]] = x;
            counts[d] += 1;
        }
        std::mem::swap(v, &mut tmp);
        shift += 8;
    }
}

/// Keys of at most this many bits are sorted by one counting pass, whose count per key
/// (256 KiB at most) stays in the caches: the automatic sizing gives keys of 10 bits to 1 M
/// rays and 13 to 4 M. Longer keys go through the radix sort, two or more passes.
pub const COUNTING_SORT_MAX_BITS: u32 = 16;

/// Clusters the rays `ids` (indices into `rays`) for scene bounds `(lo, hi)`.
pub fn cluster(
    rays: &[Ray],
    ids: &[u32],
    lo: Vec3,
    hi: Vec3,
    params: &ClusterParams,
) -> Clustering {
    let bits = key_bits(params);
    let space = KeySpace::new(lo, hi, params);
    let (min, max) = (params.min_size.max(1), params.max_size.max(1));
    if bits <= COUNTING_SORT_MAX_BITS {
        let keys = map_rays(rays, ids, |ray, _| space.key(ray) as u32);
        return count_and_cut(ids, &keys, bits, (min, max));
    }
    // A key of at most 32 bits travels with its ray id in one word, `key << 32 | id`: half
    // the bytes of a (key, id) pair for the sort to move.
    if bits <= 32 {
        let items = map_rays(rays, ids, |ray, id| space.key(ray) << 32 | u64::from(id));
        sort_and_cut(items, bits, (min, max), |&p| p >> 32, |&p| p as u32)
    } else {
        let items = map_rays(rays, ids, |ray, id| (space.key(ray), id));
        sort_and_cut(items, bits, (min, max), |p| p.0, |p| p.1)
    }
}

/// The fewest rays per task of [`map_rays`].
const MAP_CHUNK: usize = 4096;

/// How many rays ahead [`map_rays`] asks for a ray.
const MAP_PREFETCH_AHEAD: usize = 16;

/// `f(ray, id)` of each ray of `ids` (indices into `rays`), in order, computed in parallel
/// (a pure map, so the result does not depend on the threads). A depth's ids are the paths
/// still alive, ascending with gaps, so each ray read is likely a cache miss, and computing
/// each key as its ray arrived kept about one miss in flight: the 72 k ids of the 5 M scene's
/// depth-4 shadow rays took 6.2 ms on one thread, 86 ns a ray, where a million dense ids
/// took 12 ns a ray (Zen 5). So where the ids are sparse each ray's computation first asks
/// for the ray a few ids ahead. Ids that cover more than half of the rays are read nearly in
/// order, which the hardware's own prefetch serves; there the plain map is kept.
fn map_rays<T: Send>(rays: &[Ray], ids: &[u32], f: impl Fn(&Ray, u32) -> T + Sync) -> Vec<T> {
    if ids.len() * 2 >= rays.len() {
        return ids
            .par_iter()
            .with_min_len(MAP_CHUNK)
            .map(|&id| f(&rays[id as usize], id))
            .collect();
    }
    (0..ids.len())
        .into_par_iter()
        .with_min_len(MAP_CHUNK)
        .map(|k| {
            if let Some(&ahead) = ids.get(k + MAP_PREFETCH_AHEAD) {
                let ray = &rays[ahead as usize];
                // 28 bytes may straddle two cache lines: ask for both ends.
                prefetch_read_data::<_, 3>(&ray.origin);
                prefetch_read_data::<_, 3>(&ray.t_max);
            }
            f(&rays[ids[k] as usize], ids[k])
        })
        .collect()
}

/// Radix-sorts the sort items `items` by their `key` of `bits` bits and cuts the sorted
/// keys into clusters of `(min, max)` size.
fn sort_and_cut<T: Copy + Default + Send>(
    mut items: Vec<T>,
    bits: u32,
    (min, max): (u32, u32),
    key: impl Fn(&T) -> u64,
    id: impl Fn(&T) -> u32,
) -> Clustering {
    radix_sort_by(&mut items, bits, &key);
    let mut runs = Vec::new();
    let mut start = 0;
    while start < items.len() {
        let k = key(&items[start]);
        let end = start + items[start..].partition_point(|x| key(x) == k);
        runs.push(end - start);
        start = end;
    }
    Clustering {
        order: items.iter().map(id).collect(),
        clusters: cut(runs, min, max),
    }
}

/// The counting sort of short keys (`keys[k]` the key of `ids[k]`): a count per key, and
/// each id written at its key's next place. Stable, so the order is the radix sort's; the
/// runs of equal keys are the non-zero counts, so the sorted keys are never stored.
fn count_and_cut(ids: &[u32], keys: &[u32], bits: u32, (min, max): (u32, u32)) -> Clustering {
    let mut next = vec![0u32; 1 << bits];
    for &k in keys {
        next[k as usize] += 1;
    }
    let runs: Vec<usize> = next
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| c as usize)
        .collect();
    let mut at = 0;
    for slot in next.iter_mut() {
        (*slot, at) = (at, at + *slot);
    }
    let mut order = vec![0u32; ids.len()];
    for (&k, &id) in keys.iter().zip(ids) {
        let place = &mut next[k as usize];
        order[*place as usize] = id;
        *place += 1;
    }
    Clustering {
        order,
        clusters: cut(runs, min, max),
    }
}

/// Cuts sorted rays, given as the lengths of their runs of equal keys in order, into
/// clusters: each run split above `max`, short pieces merged below `min`.
fn cut(runs: Vec<usize>, min: u32, max: u32) -> Vec<Cluster> {
    let mut clusters = Vec::new();
    let mut start = 0usize;
    let mut open: Option<Cluster> = None;
    for run in runs {
        let end = start + run;
        // A run becomes one or more pieces of at most `max`.
        let mut s = start;
        while s < end {
            let len = (end - s).min(max as usize) as u32;
            match open.as_mut() {
                Some(c) if c.len < min && c.len + len <= max => c.len += len,
                _ => {
                    clusters.extend(open.take());
                    open = Some(Cluster {
                        start: s as u32,
                        len,
                    });
                }
            }
            s += len as usize;
        }
        start = end;
    }
    clusters.extend(open);
    clusters
}

/// Fixed-size chunks of `n` rays in input order: the work units of unclustered wavefront
/// tracing (no reordering).
pub fn chunks(n: usize, size: u32) -> Vec<Cluster> {
    (0..n)
        .step_by(size as usize)
        .map(|s| Cluster {
            start: s as u32,
            len: (n - s).min(size as usize) as u32,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: Vec3, d: Vec3) -> Ray {
        Ray {
            origin: o,
            dir: d.normalize(),
            t_max: f32::INFINITY,
        }
    }

    fn pseudo_rays(n: u32) -> Vec<Ray> {
        (0..n)
            .map(|i| {
                let k = clustrace_common::rng::PathKey::new(5, i, 0);
                let u = |d| k.uniform(0, d) * 2.0 - 1.0;
                ray(Vec3::new(u(0), u(1), u(2)), Vec3::new(u(3), u(4), u(5)))
            })
            .collect()
    }

    #[test]
    fn clustering_is_a_permutation_with_sorted_keys_and_sizes_in_bounds() {
        let rays = pseudo_rays(20_000);
        let ids: Vec<u32> = (0..rays.len() as u32).rev().collect();
        // Keys of 12 bits (counted), 22 (radix-sorted packed with their ids in one word) and
        // 36 (radix-sorted in pairs).
        for (dir_bins, origin_level) in [(8, 2), (256, 2), (4096, 4)] {
            let params = ClusterParams {
                dir_bins,
                origin_level,
                min_size: 16,
                max_size: 64,
                auto_size: false,
                order: KeyOrder::Direction,
            };
            assert_eq!(key_bits(&params) > 32, dir_bins == 4096);
            assert_eq!(key_bits(&params) <= COUNTING_SORT_MAX_BITS, dir_bins == 8);
            check_clustering(&rays, &ids, &params);
        }
    }

    /// Fixed keys of `dir_bins`² direction bins and `8^origin_level` cells, origin first,
    /// clusters of 8 to 100 rays.
    fn small_clusters(dir_bins: u32, origin_level: u32) -> ClusterParams {
        ClusterParams {
            dir_bins,
            origin_level,
            min_size: 8,
            max_size: 100,
            auto_size: false,
            order: KeyOrder::Origin,
        }
    }

    /// The counting pass gives exactly the radix sort's clustering (the same stable order and
    /// the same clusters), for keys up to the longest it takes.
    #[test]
    fn counting_sort_gives_the_radix_sorts_clustering() {
        let rays = pseudo_rays(30_000);
        let ids: Vec<u32> = (0..rays.len() as u32).map(|i| i * 7919 % 30_000).collect();
        for (dir_bins, origin_level) in [(1, 0), (3, 1), (16, 2), (64, 1), (4, 4)] {
            let params = small_clusters(dir_bins, origin_level);
            let bits = key_bits(&params);
            assert!(bits <= COUNTING_SORT_MAX_BITS);
            let (lo, hi) = (Vec3::splat(-1.0), Vec3::ONE);
            let space = KeySpace::new(lo, hi, &params);
            let items = ids.iter().map(|&id| (space.key(&rays[id as usize]), id));
            let counted = cluster(&rays, &ids, lo, hi, &params);
            let radix = sort_and_cut(items.collect(), bits, (8, 100), |p| p.0, |p| p.1);
            assert_eq!(counted, radix, "{dir_bins} bins, level {origin_level}");
            assert!(counted.clusters.len() > 1);
        }
    }

    /// Ids that cover under half of the rays (a deep depth's) go through the prefetching
    /// map: the same keys, so the same order and clusters, as the same rays given densely,
    /// through the counting sort and through the radix sort.
    #[test]
    fn sparse_ids_cluster_as_the_same_rays_given_densely() {
        let rays = pseudo_rays(30_000);
        let sparse: Vec<u32> = (0..rays.len() as u32).step_by(7).collect();
        let dense_rays: Vec<Ray> = sparse.iter().map(|&i| rays[i as usize]).collect();
        let dense_ids: Vec<u32> = (0..dense_rays.len() as u32).collect();
        let (lo, hi) = (Vec3::splat(-1.0), Vec3::ONE);
        for (dir_bins, origin_level) in [(16, 2), (64, 4)] {
            let params = small_clusters(dir_bins, origin_level);
            let from_sparse = cluster(&rays, &sparse, lo, hi, &params);
            let from_dense = cluster(&dense_rays, &dense_ids, lo, hi, &params);
            assert_eq!(from_sparse.clusters, from_dense.clusters);
            let order: Vec<u32> = from_dense
                .order
                .iter()
                .map(|&k| sparse[k as usize])
                .collect();
            assert_eq!(
                from_sparse.order, order,
                "{dir_bins} bins, level {origin_level}"
            );
            assert!(from_sparse.clusters.len() > 1);
        }
        assert!(key_bits(&small_clusters(64, 4)) > COUNTING_SORT_MAX_BITS);
    }

    fn check_clustering(rays: &[Ray], ids: &[u32], params: &ClusterParams) {
        let c = cluster(rays, ids, Vec3::splat(-1.0), Vec3::ONE, params);
        let mut seen = c.order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..rays.len() as u32).collect::<Vec<_>>());
        let keys: Vec<u64> = c
            .order
            .iter()
            .map(|&i| key(&rays[i as usize], Vec3::splat(-1.0), Vec3::ONE, params))
            .collect();
        assert!(keys.windows(2).all(|w| w[0] <= w[1]));
        let mut next = 0;
        for cl in &c.clusters {
            assert_eq!(cl.start, next);
            assert!(cl.len >= 1 && cl.len <= 64);
            next += cl.len;
        }
        assert_eq!(next as usize, rays.len());
        let small = c.clusters[..c.clusters.len() - 1]
            .iter()
            .filter(|cl| cl.len < 16)
            .count();
        assert_eq!(small, 0, "only the last cluster may stay below the minimum");
    }

    #[test]
    fn equal_keys_stay_together_and_different_directions_separate() {
        let mut rays = vec![ray(Vec3::ZERO, Vec3::X); 100];
        rays.extend(vec![ray(Vec3::ZERO, -Vec3::X); 100]);
        let ids: Vec<u32> = (0..200).collect();
        let params = ClusterParams {
            dir_bins: 4,
            origin_level: 1,
            min_size: 1,
            max_size: 1000,
            auto_size: false,
            order: KeyOrder::Direction,
        };
        let c = cluster(&rays, &ids, Vec3::splat(-1.0), Vec3::ONE, &params);
        assert_eq!(c.clusters.len(), 2);
        assert_eq!(c.clusters[0].len, 100);
    }

    #[test]
    fn auto_policy_sorts_only_many_rays_over_a_large_bvh() {
        use Traversal::{PerRay, Stream};
        let sort = |camera, rays, bvh, t| decide(ClusterPolicy::Auto, camera, rays, bvh, t).sort;
        let traversal =
            |camera, rays, bvh, t| decide(ClusterPolicy::Auto, camera, rays, bvh, t).traversal;
        // A BVH larger than the caches, one of the 10 k-triangle scene's size, one of a few
        // dozen triangles.
        let (big, mid, tiny) = (1 << 30, 1 << 20, 4 << 10);
        for t in [PerRay, Stream] {
            let always = decide(ClusterPolicy::Always, true, 10, 10, t);
            assert!(always.sort && always.traversal == t);
            assert!(!sort(false, 1000, big, t));
            assert!(!sort(false, 1 << 20, tiny, t));
            assert!(!sort(true, 1 << 20, tiny, t));
            assert!(sort(false, 1 << 20, big, t));
            assert_eq!(traversal(false, 1 << 20, big, t), t);
        }
        // Ray by ray: never camera rays, nor depths of fewer than 256 Ki rays; always ray by
        // ray.
        assert!(!sort(true, 1 << 20, big, PerRay));
        assert!(!sort(false, 100_000, big, PerRay));
        assert!(!sort(false, 1 << 20, mid, PerRay));
        for bvh in [tiny, mid, big] {
            assert_eq!(traversal(false, 1000, bvh, PerRay), PerRay);
        }
        // As streams: depths down to 32 Ki rays over any BVH larger than the first-level
        // cache; camera rays as unsorted streams; fewer rays fall back to per-ray traversal;
        // a tree small enough for the first-level cache is traced as unsorted streams.
        assert!(!sort(true, 1 << 20, big, Stream));
        assert_eq!(traversal(true, 1 << 20, big, Stream), Stream);
        assert!(sort(false, 80_000, big, Stream));
        assert!(!sort(false, 20_000, big, Stream));
        assert_eq!(traversal(false, 20_000, big, Stream), PerRay);
        assert!(sort(false, 1 << 20, mid, Stream));
        assert_eq!(traversal(false, 1 << 20, mid, Stream), Stream);
        assert_eq!(traversal(true, 1 << 20, mid, Stream), Stream);
        assert_eq!(traversal(false, 1 << 20, tiny, Stream), Stream);
    }

    #[test]
    fn automatic_sizing_keeps_about_a_thousand_rays_per_key() {
        let auto = ClusterParams::default();
        // 1 M rays: the measured default, 4×4 bins and 4³ cells.
        let p = auto.sized_for(1 << 20);
        assert_eq!((p.dir_bins, p.origin_level), (4, 2));
        for rays in [1usize, 1000, 50_000, 300_000, 1 << 20, 5 << 20, 40 << 20] {
            let p = auto.sized_for(rays);
            let keys = (p.dir_bins * p.dir_bins) as f64 * f64::from(1u32 << (3 * p.origin_level));
            let per_key = rays as f64 / keys;
            assert!(
                rays < 16 * AUTO_RAYS_PER_KEY || (per_key > 250.0 && per_key < 4100.0),
                "{rays} rays: {p:?} gives {per_key:.0} rays per key"
            );
            assert_eq!((p.min_size, p.max_size), (auto.min_size, auto.max_size));
        }
        // Fewer rays, coarser keys; a wider ε never comes with finer cells.
        let (few, many) = (auto.sized_for(100_000), auto.sized_for(4 << 20));
        assert!(few.solid_angle() >= many.solid_angle() && few.origin_level <= many.origin_level);
        assert!(auto.sized_for(10).dir_bins == 1 && auto.sized_for(10).origin_level == 0);
        let fixed = ClusterParams {
            auto_size: false,
            dir_bins: 9,
            ..auto
        };
        assert_eq!(fixed.sized_for(10), fixed);
    }

    #[test]
    fn radix_sort_matches_a_comparison_sort() {
        let mut pairs: Vec<(u64, u32)> = (0..5000u32)
            .map(|i| (u64::from(i.wrapping_mul(2_654_435_761)) % 100_003, i))
            .collect();
        let mut expected = pairs.clone();
        expected.sort_by_key(|p| p.0);
        radix_sort_by(&mut pairs, 17, |p| p.0);
        assert_eq!(pairs, expected);
        // Packed words, sorted by their high half only: stable, so ids keep their order.
        let mut packed: Vec<u64> = pairs
            .iter()
            .rev()
            .map(|p| p.0 << 32 | u64::from(p.1))
            .collect();
        let mut expected = packed.clone();
        expected.sort_by_key(|p| p >> 32);
        radix_sort_by(&mut packed, 17, |&p| p >> 32);
        assert_eq!(packed, expected);
    }

    #[test]
    fn octahedral_map_covers_the_square_and_bins_match_epsilon() {
        for d in [
            Vec3::X,
            -Vec3::X,
            Vec3::Y,
            -Vec3::Y,
            Vec3::Z,
            -Vec3::Z,
            Vec3::ONE.normalize(),
        ] {
            let uv = octahedral(d);
            assert!(
                (0.0..=1.0).contains(&uv.x) && (0.0..=1.0).contains(&uv.y),
                "{d}"
            );
        }
        let n = ClusterParams::dir_bins_for_solid_angle(0.05);
        assert!(4.0 * std::f32::consts::PI / (n * n) as f32 <= 0.05);
        assert_eq!(morton3(1, 0, 0), 1);
        assert_eq!(morton3(0, 1, 0), 2);
        assert_eq!(morton3(1, 1, 1), 7);
    }

    #[test]
    fn origin_major_keys_keep_a_cells_rays_together_across_directions() {
        let (lo, hi) = (Vec3::ZERO, Vec3::ONE);
        let ray = |x: f32, d: Vec3| Ray {
            origin: Vec3::new(x, 0.5, 0.5),
            dir: d.normalize(),
            t_max: f32::INFINITY,
        };
        // Two cells (x < 0.5, x > 0.5) times two directions (+z, -z), interleaved.
        let rays = [
            ray(0.1, Vec3::Z),
            ray(0.9, -Vec3::Z),
            ray(0.1, -Vec3::Z),
            ray(0.9, Vec3::Z),
        ];
        let ids = [0, 1, 2, 3];
        let params = |order| ClusterParams {
            dir_bins: 2,
            origin_level: 1,
            min_size: 1,
            max_size: 8,
            auto_size: false,
            order,
        };
        let cell = |id: u32| rays[id as usize].origin.x > 0.5;
        let dir = |id: u32| rays[id as usize].dir.z > 0.0;
        let by_origin = cluster(&rays, &ids, lo, hi, &params(KeyOrder::Origin)).order;
        assert_eq!(cell(by_origin[0]), cell(by_origin[1]), "{by_origin:?}");
        assert_eq!(cell(by_origin[2]), cell(by_origin[3]), "{by_origin:?}");
        let by_dir = cluster(&rays, &ids, lo, hi, &params(KeyOrder::Direction)).order;
        assert_eq!(dir(by_dir[0]), dir(by_dir[1]), "{by_dir:?}");
        assert_eq!(dir(by_dir[2]), dir(by_dir[3]), "{by_dir:?}");
        assert_ne!(cell(by_dir[0]), cell(by_dir[1]), "{by_dir:?}");
    }
}
