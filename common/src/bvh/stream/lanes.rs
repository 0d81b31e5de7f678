//! Ray-stream traversal with a ray in each lane (AVX-512): the stream of `stream.rs`, but a
//! node's rays are tested sixteen at a time against one child box at a time, and the lists
//! carry each ray's origin and reciprocal direction with it (structure of arrays), so that a
//! list's rays load as whole vectors and a child's survivors are packed into its list by
//! the CPU's compress instruction, sixteen at a time, with no branch per ray.
//!
//! The other filters load each ray's record by its index (the 160 bytes of a
//! [`PreparedRay`]), test it against the node's four boxes in the lanes of one vector, and
//! write its mask and entry distances; the children's lists are then written in a second
//! pass. Here each lane makes the one-ray test's operations in its order, so the masks and
//! entry distances are the same bits, and the traversal (lists, order of children, hand-off
//! to per-ray descents, leaves, counters) is the same as the stream's.
//!
//! A ray that does not move along some axis is traced from the root by a per-ray descent
//! instead: the node test decides such an axis by comparisons, not through `1/0`.

use pulp::x86::V4;
use std::arch::x86_64::{__m512, __m512i, _CMP_LE_OQ};

use pulp::{Simd, WithSimd, cast};

use super::{StreamScratch, StreamTree, advance, hand_off, prepare, unsplit};
use crate::bvh::wide::{self, Node4, WIDEN};
use crate::bvh::{Bvh, TraceCounters, Tree};
use crate::ray::Ray;

/// How many rays a vector holds.
const LANES: usize = 16;

/// The lists of a stream, column by column: list entry `k` is the ray `ray[k]` (an index
/// into the scratch's prepared rays and best hits), its entry distance into the list's
/// subtree and its origin and reciprocal direction. Every column is at least [`LANES`]
/// longer than any list in use, so a vector may be read or written from any entry.
#[derive(Default)]
pub(in crate::bvh) struct Columns {
    ray: Vec<u32>,
    near: Vec<f32>,
    origin: [Vec<f32>; 3],
    inv_dir: [Vec<f32>; 3],
}

impl Columns {
    fn at_least(&mut self, n: usize) {
        let n = n + LANES;
        if self.ray.len() < n {
            self.ray.resize(n, 0);
            self.near.resize(n, 0.0);
            for c in self.origin.iter_mut().chain(&mut self.inv_dir) {
                c.resize(n, 0.0);
            }
        }
    }
}

/// The [`LANES`] entries of a column from entry `k` (there always are: [`Columns`]).
#[inline(always)]
fn vector_of<T>(col: &[T], k: usize) -> &[T; LANES] {
    col[k..k + LANES]
        .try_into()
        .expect("columns reach LANES beyond any list")
}

#[inline(always)]
fn vector_of_mut<T>(col: &mut [T], k: usize) -> &mut [T; LANES] {
    (&mut col[k..k + LANES])
        .try_into()
        .expect("columns reach LANES beyond any list")
}

#[inline(always)]
fn load(col: &[f32], k: usize) -> __m512 {
    cast(*vector_of(col, k))
}

#[inline(always)]
fn store(col: &mut [f32], k: usize, v: __m512) {
    *vector_of_mut(col, k) = cast(v);
}

/// The AVX-512 token, when this CPU has it.
pub(in crate::bvh) fn token() -> Option<V4> {
    V4::try_new()
}

/// Traces the rays `ids` of `rays` as one stream down `bvh`, sixteen rays per node test
/// instruction, leaving each ray's best hit in `s.best`; `any_hit` ends a ray at its first
/// hit. The same hits as [`super::stream`].
pub(in crate::bvh) fn stream(
    simd: V4,
    bvh: &Bvh,
    rays: &[Ray],
    ids: &[u32],
    counters: &mut TraceCounters,
    s: &mut StreamScratch,
    any_hit: bool,
) {
    // Through `WithSimd`, not a closure: a closure this large is not inlined into
    // `vectorize`'s AVX-512 function, and outside it no intrinsic is inlined either (each
    // became a call, and the stream ran at a third of its speed).
    <V4 as Simd>::vectorize(
        simd,
        Run {
            simd,
            bvh,
            rays,
            ids,
            counters,
            s,
            any_hit,
        },
    );
}

/// The arguments of [`stream`], run inside `vectorize`.
struct Run<'a> {
    simd: V4,
    bvh: &'a Bvh,
    rays: &'a [Ray],
    ids: &'a [u32],
    counters: &'a mut TraceCounters,
    s: &'a mut StreamScratch,
    any_hit: bool,
}

impl WithSimd for Run<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        self.trace();
    }
}

impl Run<'_> {
    /// [`stream`], inside `vectorize`'s AVX-512 function.
    #[inline(always)]
    fn trace(self) {
        let Run {
            simd,
            bvh,
            rays,
            ids,
            counters,
            s,
            any_hit,
        } = self;
        let Some(mean) = prepare(bvh, rays, ids, counters, s) else {
            return;
        };
        let n = ids.len();
        s.columns.at_least(n);
        // The root's list: every ray that moves along all three axes.
        let mut len = 0;
        for i in 0..n {
            let pr = &s.prepared[i];
            if !pr.pairs() {
                hand_off(bvh, s, counters, any_hit, 0, i);
                continue;
            }
            let cols = &mut s.columns;
            cols.ray[len] = i as u32;
            cols.near[len] = 0.0;
            for axis in 0..3 {
                cols.origin[axis][len] = pr.origin[axis].x;
                cols.inv_dir[axis][len] = pr.inv_dir[axis].x;
            }
            len += 1;
        }
        if len > 0 {
            s.stack.push((0, 0, 0, len as u32));
        }
        while let Some((child, count, start, len)) = s.stack.pop() {
            let list = start as usize..(start + len) as usize;
            if count > 0 || list.len() < s.solo_below {
                for k in list {
                    let i = s.columns.ray[k] as usize;
                    if s.columns.near[k] > s.best[i].t * WIDEN {
                        continue;
                    }
                    if count > 0 {
                        super::leaf(bvh, s, counters, any_hit, (child, count), i);
                    } else {
                        hand_off(bvh, s, counters, any_hit, child, i);
                    }
                }
                continue;
            }
            let node = bvh.node(child);
            counters.node_fetches += 1;
            filter(simd, bvh, s, node, list, mean, counters);
        }
        advance(bvh, s, counters, any_hit, false);
    }
}

/// Filters the list `list` through `node`: writes each child's surviving rays into a list
/// of its own after the parent's end (farthest child lowest, so the nearest is written last
/// and ends on top of the stack), pushes the lists of the children any ray entered and
/// prefetches those children.
#[inline(always)]
fn filter(
    simd: V4,
    bvh: &Bvh,
    s: &mut StreamScratch,
    node: &Node4,
    list: std::ops::Range<usize>,
    mean: glam::Vec3,
    counters: &mut TraceCounters,
) {
    let f = simd.avx512f;
    let cols = &mut s.columns;
    let (order, m) = wide::lanes_by(node.valid, Bvh::centre_dot(node, mean).map(|c| -c));
    // The region of the child of rank r: `len + LANES` entries from `end + r·stride`.
    let (end, stride) = (list.end, list.len() + LANES);
    cols.at_least(end + m * stride);
    let mut filled = [0usize; 4];
    let tests = u64::from(node.valid.count_ones());
    let widen = f._mm512_set1_ps(WIDEN);
    let mut t_best = [f32::NEG_INFINITY; LANES];
    let mut before = counters.node_tests;
    for k in list.clone().step_by(LANES) {
        let lanes = (list.end - k).min(LANES);
        for (l, t) in t_best.iter_mut().enumerate() {
            *t = if l < lanes {
                s.best[cols.ray[k + l] as usize].t
            } else {
                f32::NEG_INFINITY
            };
        }
        let t_max: __m512 = cast(t_best);
        let near = load(&cols.near, k);
        let live = f._mm512_cmp_ps_mask::<_CMP_LE_OQ>(near, f._mm512_mul_ps(t_max, widen));
        if live == 0 {
            continue;
        }
        counters.node_tests += u64::from(live.count_ones()) * tests;
        // Written out: `[0, 1, 2].map(..)` became a call that stored the vectors to memory.
        let [ox, oy, oz] = &cols.origin;
        let o = [load(ox, k), load(oy, k), load(oz, k)];
        let [ix, iy, iz] = &cols.inv_dir;
        let inv = [load(ix, k), load(iy, k), load(iz, k)];
        let ray: __m512i = cast(*vector_of(&cols.ray, k));
        for (rank, &lane) in order[..m].iter().enumerate() {
            let mut t0 = f._mm512_setzero_ps();
            let mut t1 = t_max;
            for axis in 0..3 {
                let lo = f._mm512_set1_ps(node.min[axis][lane]);
                let hi = f._mm512_set1_ps(node.max[axis][lane]);
                let a = f._mm512_mul_ps(f._mm512_sub_ps(lo, o[axis]), inv[axis]);
                let b = f._mm512_mul_ps(f._mm512_sub_ps(hi, o[axis]), inv[axis]);
                let near = f._mm512_min_ps(b, a);
                let far = f._mm512_mul_ps(f._mm512_max_ps(a, b), widen);
                t0 = f._mm512_max_ps(near, t0);
                t1 = f._mm512_min_ps(far, t1);
            }
            let entered = live & f._mm512_cmp_ps_mask::<_CMP_LE_OQ>(t0, f._mm512_mul_ps(t1, widen));
            if entered == 0 {
                continue;
            }
            let at = end + rank * stride + filled[rank];
            *vector_of_mut(&mut cols.ray, at) = cast(f._mm512_maskz_compress_epi32(entered, ray));
            store(&mut cols.near, at, f._mm512_maskz_compress_ps(entered, t0));
            for axis in 0..3 {
                store(
                    &mut cols.origin[axis],
                    at,
                    f._mm512_maskz_compress_ps(entered, o[axis]),
                );
                store(
                    &mut cols.inv_dir[axis],
                    at,
                    f._mm512_maskz_compress_ps(entered, inv[axis]),
                );
            }
            filled[rank] += entered.count_ones() as usize;
        }
    }
    before = counters.node_tests - before;
    let mut entered = 0;
    let (children, counts) = Bvh::lanes(node);
    for (rank, &lane) in order[..m].iter().enumerate() {
        if filled[rank] == 0 {
            continue;
        }
        entered |= 1 << lane;
        bvh.prefetch((children[lane], counts[lane]));
        s.stack.push((
            children[lane],
            counts[lane],
            (end + rank * stride) as u32,
            filled[rank] as u32,
        ));
    }
    unsplit(s, before, entered);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::hard_rays;
    use crate::bvh::stream::StreamTally;
    use crate::procedural::cornell_spheres;
    use crate::ray::Hit;

    /// Where the CPU has AVX-512, rays that move along every axis walk the same stream with
    /// a ray per lane as with a ray's four boxes per test: the same closest hits and
    /// occlusions, and the same node tests, node fetches, triangle tests and tally, so the
    /// same lists in the same order.
    #[test]
    fn a_ray_per_lane_walks_the_stream_the_other_filter_walks() {
        if token().is_none() {
            eprintln!("skipped: this CPU has no AVX-512");
            return;
        }
        let scene = cornell_spheres(3000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let rays = hard_rays(&scene, 60_000, 9);
        let ids: Vec<u32> = (0..rays.len() as u32).collect();
        let trace = |ray_lanes: bool| {
            let mut s = StreamScratch {
                ray_lanes,
                ..StreamScratch::default()
            };
            let mut counters = TraceCounters::default();
            let (mut hits, mut blocked) = (Vec::new(), Vec::new());
            for chunk in ids.chunks(700) {
                let mut h = vec![Hit::MISS; chunk.len()];
                bvh.closest_stream(&rays, chunk, &mut h, &mut counters, &mut s);
                hits.extend(h);
                let mut b = vec![false; chunk.len()];
                bvh.occluded_stream(&rays, chunk, &mut b, &mut counters, &mut s);
                blocked.extend(b);
            }
            let used = !s.columns.ray.is_empty();
            ((hits, blocked), counters, s.tally, used)
        };
        let (lanes, lane_counters, lane_tally, used) = trace(true);
        let (other, other_counters, other_tally, unused) = trace(false);
        assert!(used && !unused, "only the first trace used the columns");
        assert!(lane_tally.filter_node_tests > lane_counters.node_tests / 2);
        assert_eq!(lanes, other);
        assert_eq!(lane_counters, other_counters);
        assert_eq!(lane_tally, other_tally);
        assert_ne!(lane_tally, StreamTally::default());
    }
}
