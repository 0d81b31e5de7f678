//! Ray-stream traversal with a ray in each lane: the stream of `stream.rs`, but a node's
//! rays are tested a vector at a time (sixteen rays with AVX-512, eight with AVX2) against
//! one child box at a time, and the lists carry each ray's origin and reciprocal direction
//! with it (structure of arrays), so that a list's rays load as whole vectors and a child's
//! survivors are packed into its list a vector at a time, with no branch per ray: by the
//! CPU's compress instruction with AVX-512, by a permutation looked up from the lane mask
//! with AVX2.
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
//!
//! [`PreparedRay`]: crate::bvh::PreparedRay

use pulp::x86::{V3, V4};
use std::arch::x86_64::{__m256, __m256i, __m512, __m512i, _CMP_LE_OQ};

use pulp::{Simd, WithSimd, cast};

use super::{StreamScratch, StreamTree, advance, hand_off, prepare, unsplit};
use crate::bvh::wide::{self, Node4, WIDEN};
use crate::bvh::{Slices, TraceCounters, Tree};
use crate::ray::Ray;

/// How many rays the widest vector holds, and so how far beyond a list every column reaches.
const MAX_LANES: usize = 16;

/// What a stream needs of a vector unit to test a ray per lane: vectors of `LANES` floats
/// and of as many ray indices, the node test's arithmetic on them, a comparison giving a
/// mask of lanes (bit `l` for lane `l`) and a compressing store.
pub(in crate::bvh) trait Lanes: Simd {
    const LANES: usize;
    type F: Copy;
    type I: Copy;
    /// The `LANES` entries of `col` from `k` (there always are: [`Columns`]).
    fn load(self, col: &[f32], k: usize) -> Self::F;
    fn load_rays(self, col: &[u32], k: usize) -> Self::I;
    fn splat(self, x: f32) -> Self::F;
    /// The vector whose lane `l` is `lane(l)`, built in registers: scalar stores read back
    /// as one vector wait for the stores to reach the cache (the loads cannot be forwarded
    /// from narrower stores).
    fn by_lane(self, lane: impl Fn(usize) -> f32) -> Self::F;
    fn sub(self, a: Self::F, b: Self::F) -> Self::F;
    fn mul(self, a: Self::F, b: Self::F) -> Self::F;
    /// The lane-wise `minps`/`maxps` (the second operand where either is NaN), as in the
    /// one-ray test.
    fn min(self, a: Self::F, b: Self::F) -> Self::F;
    fn max(self, a: Self::F, b: Self::F) -> Self::F;
    /// The lanes where `a <= b` (ordered, so false where either is NaN).
    fn le(self, a: Self::F, b: Self::F) -> u32;
    /// Writes the lanes of `v` that `mask` selects, in lane order, to `col` from `at`; what
    /// it writes in the `LANES` entries after them is unspecified.
    fn compress(self, mask: u32, v: Self::F, col: &mut [f32], at: usize);
    fn compress_rays(self, mask: u32, v: Self::I, col: &mut [u32], at: usize);
}

/// The `N` entries of a column from entry `k` (there always are: [`Columns`]).
#[inline(always)]
fn vector_of<T, const N: usize>(col: &[T], k: usize) -> &[T; N] {
    col[k..k + N]
        .try_into()
        .expect("columns reach MAX_LANES beyond any list")
}

#[inline(always)]
fn vector_of_mut<T, const N: usize>(col: &mut [T], k: usize) -> &mut [T; N] {
    (&mut col[k..k + N])
        .try_into()
        .expect("columns reach MAX_LANES beyond any list")
}

impl Lanes for V4 {
    const LANES: usize = 16;
    type F = __m512;
    type I = __m512i;

    #[inline(always)]
    fn load(self, col: &[f32], k: usize) -> __m512 {
        cast(*vector_of::<f32, 16>(col, k))
    }

    #[inline(always)]
    fn load_rays(self, col: &[u32], k: usize) -> __m512i {
        cast(*vector_of::<u32, 16>(col, k))
    }

    #[inline(always)]
    fn splat(self, x: f32) -> __m512 {
        self.avx512f._mm512_set1_ps(x)
    }

    #[inline(always)]
    fn by_lane(self, lane: impl Fn(usize) -> f32) -> __m512 {
        self.avx512f._mm512_setr_ps(
            lane(0),
            lane(1),
            lane(2),
            lane(3),
            lane(4),
            lane(5),
            lane(6),
            lane(7),
            lane(8),
            lane(9),
            lane(10),
            lane(11),
            lane(12),
            lane(13),
            lane(14),
            lane(15),
        )
    }

    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_sub_ps(a, b)
    }

    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_mul_ps(a, b)
    }

    #[inline(always)]
    fn min(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_min_ps(a, b)
    }

    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_max_ps(a, b)
    }

    #[inline(always)]
    fn le(self, a: __m512, b: __m512) -> u32 {
        u32::from(self.avx512f._mm512_cmp_ps_mask::<_CMP_LE_OQ>(a, b))
    }

    #[inline(always)]
    fn compress(self, mask: u32, v: __m512, col: &mut [f32], at: usize) {
        let packed = self.avx512f._mm512_maskz_compress_ps(mask as u16, v);
        *vector_of_mut::<f32, 16>(col, at) = cast(packed);
    }

    #[inline(always)]
    fn compress_rays(self, mask: u32, v: __m512i, col: &mut [u32], at: usize) {
        let packed = self.avx512f._mm512_maskz_compress_epi32(mask as u16, v);
        *vector_of_mut::<u32, 16>(col, at) = cast(packed);
    }
}

/// For each mask of eight lanes, the lanes it selects in order (then lane 0): the
/// permutation that packs them into the vector's first lanes.
const PACK: [[u32; 8]; 256] = {
    let mut table = [[0; 8]; 256];
    let mut mask = 0;
    while mask < 256 {
        let (mut lane, mut next) = (0, 0);
        while lane < 8 {
            if mask >> lane & 1 == 1 {
                table[mask][next] = lane as u32;
                next += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
};

impl Lanes for V3 {
    const LANES: usize = 8;
    type F = __m256;
    type I = __m256i;

    #[inline(always)]
    fn load(self, col: &[f32], k: usize) -> __m256 {
        cast(*vector_of::<f32, 8>(col, k))
    }

    #[inline(always)]
    fn load_rays(self, col: &[u32], k: usize) -> __m256i {
        cast(*vector_of::<u32, 8>(col, k))
    }

    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        self.avx._mm256_set1_ps(x)
    }

    #[inline(always)]
    fn by_lane(self, lane: impl Fn(usize) -> f32) -> __m256 {
        self.avx._mm256_setr_ps(
            lane(0),
            lane(1),
            lane(2),
            lane(3),
            lane(4),
            lane(5),
            lane(6),
            lane(7),
        )
    }

    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_sub_ps(a, b)
    }

    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_mul_ps(a, b)
    }

    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_min_ps(a, b)
    }

    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_max_ps(a, b)
    }

    #[inline(always)]
    fn le(self, a: __m256, b: __m256) -> u32 {
        let avx = self.avx;
        avx._mm256_movemask_ps(avx._mm256_cmp_ps::<_CMP_LE_OQ>(a, b)) as u32
    }

    #[inline(always)]
    fn compress(self, mask: u32, v: __m256, col: &mut [f32], at: usize) {
        let pack: __m256i = cast(PACK[mask as usize & 0xff]);
        let packed = self.avx2._mm256_permutevar8x32_ps(v, pack);
        *vector_of_mut::<f32, 8>(col, at) = cast(packed);
    }

    #[inline(always)]
    fn compress_rays(self, mask: u32, v: __m256i, col: &mut [u32], at: usize) {
        let pack: __m256i = cast(PACK[mask as usize & 0xff]);
        let packed = self.avx2._mm256_permutevar8x32_epi32(v, pack);
        *vector_of_mut::<u32, 8>(col, at) = cast(packed);
    }
}

/// The lists of a stream, column by column: list entry `k` is the ray `ray[k]` (an index
/// into the scratch's prepared rays and best hits), its entry distance into the list's
/// subtree and its origin and reciprocal direction. Every column is at least
/// [`MAX_LANES`] longer than any list in use, so a vector may be read or written from any
/// entry.
#[derive(Default)]
pub(in crate::bvh) struct Columns {
    ray: Vec<u32>,
    near: Vec<f32>,
    origin: [Vec<f32>; 3],
    inv_dir: [Vec<f32>; 3],
}

impl Columns {
    fn at_least(&mut self, n: usize) {
        let n = n + MAX_LANES;
        if self.ray.len() < n {
            self.ray.resize(n, 0);
            self.near.resize(n, 0.0);
            for c in self.origin.iter_mut().chain(&mut self.inv_dir) {
                c.resize(n, 0.0);
            }
        }
    }
}

/// The AVX-512 token, when this CPU has it.
pub(in crate::bvh) fn token() -> Option<V4> {
    V4::try_new()
}

/// Traces the rays `ids` of `rays` as one stream down `bvh`, a ray per lane of `simd`'s
/// vectors in each node test, leaving each ray's best hit in `s.best`; `any_hit` ends a ray
/// at its first hit. The same hits as [`super::stream`].
pub(in crate::bvh) fn stream<S: Lanes>(
    simd: S,
    bvh: &Slices,
    rays: &[Ray],
    ids: &[u32],
    counters: &mut TraceCounters,
    s: &mut StreamScratch,
    any_hit: bool,
) {
    // Through `WithSimd`, not a closure: a closure this large is not inlined into
    // `vectorize`'s AVX-512 function, and outside it no intrinsic is inlined either (each
    // became a call, and the stream ran at a third of its speed).
    simd.vectorize(Run {
        simd,
        bvh,
        rays,
        ids,
        counters,
        s,
        any_hit,
    });
}

/// The arguments of [`stream`], run inside `vectorize`.
struct Run<'a, S> {
    simd: S,
    bvh: &'a Slices<'a>,
    rays: &'a [Ray],
    ids: &'a [u32],
    counters: &'a mut TraceCounters,
    s: &'a mut StreamScratch,
    any_hit: bool,
}

impl<S: Lanes> WithSimd for Run<'_, S> {
    type Output = ();

    #[inline(always)]
    fn with_simd<T: Simd>(self, _: T) {
        self.trace();
    }
}

impl<S: Lanes> Run<'_, S> {
    /// [`stream`], inside `vectorize`'s function for `S`.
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
                hand_off(bvh, s, counters, any_hit, 0, 0.0, i);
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
                let mut any = false;
                for k in list {
                    let (i, near) = (s.columns.ray[k] as usize, s.columns.near[k]);
                    if near > s.best[i].t * WIDEN {
                        continue;
                    }
                    if count > 0 {
                        super::leaf(bvh, s, counters, any_hit, (child, count), i);
                        any = true;
                    } else {
                        hand_off(bvh, s, counters, any_hit, child, near, i);
                    }
                }
                s.tally.leaf_lists += u64::from(any);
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
fn filter<S: Lanes>(
    simd: S,
    bvh: &Slices,
    s: &mut StreamScratch,
    node: &Node4,
    list: std::ops::Range<usize>,
    mean: glam::Vec3,
    counters: &mut TraceCounters,
) {
    let cols = &mut s.columns;
    let (order, m) = wide::lanes_by(node.valid, Slices::centre_dot(node, mean).map(|c| -c));
    // The region of the child of rank r: `len + MAX_LANES` entries from `end + r·stride`.
    let (end, stride) = (list.end, list.len() + MAX_LANES);
    cols.at_least(end + m * stride);
    let mut filled = [0usize; 4];
    let tests = u64::from(node.valid.count_ones());
    let widen = simd.splat(WIDEN);
    let mut before = counters.node_tests;
    let best = &s.best[..];
    // The stream has rays, or it would have no list.
    let last = best.len() - 1;
    for k in list.clone().step_by(S::LANES) {
        let in_list = u32::MAX >> (32 - (list.end - k).min(S::LANES));
        // Each ray's best distance; a lane past the list's end reads whatever ray the column
        // holds there (clamped to one of this stream's), and is then masked out of `live`.
        let rays = &cols.ray[k..k + S::LANES];
        let t_max = simd.by_lane(|l| best[(rays[l] as usize).min(last)].t);
        let near = simd.load(&cols.near, k);
        let live = in_list & simd.le(near, simd.mul(t_max, widen));
        if live == 0 {
            continue;
        }
        counters.node_tests += u64::from(live.count_ones()) * tests;
        // Written out: `[0, 1, 2].map(..)` became a call that stored the vectors to memory.
        let [ox, oy, oz] = &cols.origin;
        let o = [simd.load(ox, k), simd.load(oy, k), simd.load(oz, k)];
        let [ix, iy, iz] = &cols.inv_dir;
        let inv = [simd.load(ix, k), simd.load(iy, k), simd.load(iz, k)];
        let ray = simd.load_rays(&cols.ray, k);
        for (rank, &lane) in order[..m].iter().enumerate() {
            let mut t0 = simd.splat(0.0);
            let mut t1 = t_max;
            for axis in 0..3 {
                // Through the arrays: glam indexes a `Vec4` through a jump table on the lane.
                let lo = simd.splat(node.min[axis].as_ref()[lane]);
                let hi = simd.splat(node.max[axis].as_ref()[lane]);
                let a = simd.mul(simd.sub(lo, o[axis]), inv[axis]);
                let b = simd.mul(simd.sub(hi, o[axis]), inv[axis]);
                let near = simd.min(b, a);
                let far = simd.mul(simd.max(a, b), widen);
                t0 = simd.max(near, t0);
                t1 = simd.min(far, t1);
            }
            let entered = live & simd.le(t0, simd.mul(t1, widen));
            if entered == 0 {
                continue;
            }
            let at = end + rank * stride + filled[rank];
            simd.compress_rays(entered, ray, &mut cols.ray, at);
            simd.compress(entered, t0, &mut cols.near, at);
            for axis in 0..3 {
                simd.compress(entered, o[axis], &mut cols.origin[axis], at);
                simd.compress(entered, inv[axis], &mut cols.inv_dir[axis], at);
            }
            filled[rank] += entered.count_ones() as usize;
        }
    }
    before = counters.node_tests - before;
    let mut entered = 0;
    let (children, counts) = Slices::lanes(node);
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
    use crate::bvh::stream::StreamTally;
    use crate::bvh::{Bvh, hard_rays};
    use crate::procedural::cornell_spheres;
    use crate::ray::Hit;

    /// Rays that move along every axis walk the same stream with a ray per lane, sixteen
    /// lanes where the CPU has AVX-512 and eight where it has AVX2, as with a ray's four
    /// boxes per test: the same closest hits and occlusions, and the same node tests, node
    /// fetches, triangle tests and tally, so the same lists in the same order.
    #[test]
    fn a_ray_per_lane_walks_the_stream_the_other_filter_walks() {
        let scene = cornell_spheres(3000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let rays = hard_rays(&scene, 60_000, 9);
        let ids: Vec<u32> = (0..rays.len() as u32).collect();
        let trace = |ray_lanes: bool, sixteen: bool| {
            let mut s = StreamScratch {
                ray_lanes,
                ..StreamScratch::default()
            };
            if !sixteen {
                s.simd16 = None;
            }
            let width = s.ray_lanes_width();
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
            ((hits, blocked), counters, s.tally, used, width)
        };
        let (other, other_counters, other_tally, unused, _) = trace(false, true);
        assert!(!unused, "the other filter used no columns");
        assert_ne!(other_tally, StreamTally::default());
        let mut widths = Vec::new();
        for sixteen in [true, false] {
            let (lanes, lane_counters, lane_tally, used, width) = trace(true, sixteen);
            if width == 0 || widths.contains(&width) {
                continue;
            }
            widths.push(width);
            assert!(used, "{width} lanes used the columns");
            assert!(lane_tally.filter_node_tests > lane_counters.node_tests / 2);
            assert_eq!(lanes, other, "{width} lanes");
            assert_eq!(lane_counters, other_counters, "{width} lanes");
            assert_eq!(lane_tally, other_tally, "{width} lanes");
        }
        if widths.is_empty() {
            eprintln!("skipped: this CPU has neither AVX2 nor AVX-512");
        } else if widths.len() == 1 {
            eprintln!("tested {widths:?} lanes only: this CPU has no AVX-512");
        }
    }
}
