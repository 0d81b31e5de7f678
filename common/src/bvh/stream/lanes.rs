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
//! pass. Here each lane makes the one-ray test's operations in its order (but for one
//! reordering that gives the same, at the far distances: `filter`), so the masks and entry
//! distances are the same bits, and the traversal (lists, order of children, hand-off
//! to per-ray descents, leaves, counters) is the same as the stream's.
//!
//! A list that reaches a leaf is tested a ray per lane too, against one of the leaf's
//! triangles at a time (`leaf_list`), where the other filters test each ray on its own
//! against the leaf's triangles four at a time. A leaf holds about two triangles, so that
//! test fills half its lanes; here a list fills every lane but the last vector's.
//!
//! A ray that does not move along some axis is traced from the root by a per-ray descent
//! instead: the node test decides such an axis by comparisons, not through `1/0`.
//!
//! [`PreparedRay`]: crate::bvh::PreparedRay

use pulp::x86::{V3, V4};
use std::arch::x86_64::{__m256, __m256i, __m512, __m512i, _CMP_EQ_OQ, _CMP_LE_OQ, _CMP_LT_OQ};

use pulp::{Simd, WithSimd, cast};

use super::{FINISHED, StreamScratch, StreamTree, advance, hand_off, prepare, unsplit};
use crate::bvh::wide::{self, Node4, WIDEN};
use crate::bvh::{BLOCK, Slices, TraceCounters, Tree};
use crate::ray::{Hit, Ray};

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
    fn add(self, a: Self::F, b: Self::F) -> Self::F;
    fn sub(self, a: Self::F, b: Self::F) -> Self::F;
    fn mul(self, a: Self::F, b: Self::F) -> Self::F;
    fn div(self, a: Self::F, b: Self::F) -> Self::F;
    /// The lane-wise `minps`/`maxps` (the second operand where either is NaN), as in the
    /// one-ray test.
    fn min(self, a: Self::F, b: Self::F) -> Self::F;
    fn max(self, a: Self::F, b: Self::F) -> Self::F;
    /// The lanes where `a <= b` (ordered, so false where either is NaN).
    fn le(self, a: Self::F, b: Self::F) -> u32;
    /// The lanes where `a < b` (ordered).
    fn lt(self, a: Self::F, b: Self::F) -> u32;
    /// The lanes where `a == b` (ordered).
    fn eq(self, a: Self::F, b: Self::F) -> u32;
    /// The lanes of `a` that `mask` selects, and of `b` elsewhere.
    fn select(self, mask: u32, a: Self::F, b: Self::F) -> Self::F;
    /// The lanes whose bits, read as an integer, have bit `bit` set.
    fn bit_set(self, v: Self::F, bit: u32) -> u32;
    /// Writes the `LANES` lanes of `v` to the first entries of `out`.
    fn store(self, v: Self::F, out: &mut [f32; MAX_LANES]);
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
    fn add(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_add_ps(a, b)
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
    fn div(self, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_div_ps(a, b)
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
    fn lt(self, a: __m512, b: __m512) -> u32 {
        u32::from(self.avx512f._mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b))
    }

    #[inline(always)]
    fn eq(self, a: __m512, b: __m512) -> u32 {
        u32::from(self.avx512f._mm512_cmp_ps_mask::<_CMP_EQ_OQ>(a, b))
    }

    #[inline(always)]
    fn select(self, mask: u32, a: __m512, b: __m512) -> __m512 {
        self.avx512f._mm512_mask_blend_ps(mask as u16, b, a)
    }

    #[inline(always)]
    fn bit_set(self, v: __m512, bit: u32) -> u32 {
        let avx512f = self.avx512f;
        let bits = avx512f._mm512_castps_si512(v);
        u32::from(avx512f._mm512_test_epi32_mask(bits, avx512f._mm512_set1_epi32(1 << bit)))
    }

    #[inline(always)]
    fn store(self, v: __m512, out: &mut [f32; MAX_LANES]) {
        *out = cast(v);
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
    fn add(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_add_ps(a, b)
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
    fn div(self, a: __m256, b: __m256) -> __m256 {
        self.avx._mm256_div_ps(a, b)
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
    fn lt(self, a: __m256, b: __m256) -> u32 {
        let avx = self.avx;
        avx._mm256_movemask_ps(avx._mm256_cmp_ps::<_CMP_LT_OQ>(a, b)) as u32
    }

    #[inline(always)]
    fn eq(self, a: __m256, b: __m256) -> u32 {
        let avx = self.avx;
        avx._mm256_movemask_ps(avx._mm256_cmp_ps::<_CMP_EQ_OQ>(a, b)) as u32
    }

    #[inline(always)]
    fn select(self, mask: u32, a: __m256, b: __m256) -> __m256 {
        // Lane `l` of the blend's mask is all ones where bit `l` of `mask` is set.
        let bits: __m256i = cast([1u32, 2, 4, 8, 16, 32, 64, 128]);
        let (avx, avx2) = (self.avx, self.avx2);
        let set = avx2._mm256_and_si256(avx._mm256_set1_epi32(mask as i32), bits);
        let lanes = avx2._mm256_cmpeq_epi32(set, bits);
        avx._mm256_blendv_ps(b, a, avx._mm256_castsi256_ps(lanes))
    }

    #[inline(always)]
    fn bit_set(self, v: __m256, bit: u32) -> u32 {
        let (avx, avx2) = (self.avx, self.avx2);
        let bit = avx._mm256_set1_epi32(1 << bit);
        let set = avx2._mm256_and_si256(avx._mm256_castps_si256(v), bit);
        avx._mm256_movemask_ps(avx._mm256_castsi256_ps(avx2._mm256_cmpeq_epi32(set, bit))) as u32
    }

    #[inline(always)]
    fn store(self, v: __m256, out: &mut [f32; MAX_LANES]) {
        let v: [f32; 8] = cast(v);
        out[..8].copy_from_slice(&v);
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
    /// [`Columns::at_least`] with the check inlined and the growth out of line, for the
    /// filter of every node.
    #[inline(always)]
    fn reserve(&mut self, n: usize) {
        if self.ray.len() < n + MAX_LANES {
            self.grow(n);
        }
    }

    #[cold]
    #[inline(never)]
    fn grow(&mut self, n: usize) {
        self.at_least(n);
    }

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
        s.shears.clear();
        s.shears.extend(s.prepared.iter().map(|pr| {
            let [sx, sy, sz] = pr.sheared.shear();
            [sx, sy, sz, axes_code(pr.sheared.axes())]
        }));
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
            if count > 0 && s.leaf_lanes {
                leaf_list(simd, bvh, s, counters, any_hit, (child, count), list);
                continue;
            }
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

/// Tests the live rays of the list `list` against the leaf `(first, count)`'s triangles,
/// a ray per lane and a triangle at a time, in the leaf's order: each lane makes
/// [`ShearedRay::intersect`]'s operations in its order with its own ray's shear, so each
/// ray's hits, and its best hit after each triangle, are the same bits as the one-ray leaf
/// test's (`Slices::leaf`), which tests the triangles four at a time against the distance
/// it met the leaf with but accepts a hit only if it is still no farther than the best.
/// Counts what the one-ray test counts.
///
/// [`ShearedRay::intersect`]: crate::intersect::ShearedRay::intersect
#[inline(always)]
fn leaf_list<S: Lanes>(
    simd: S,
    bvh: &Slices,
    s: &mut StreamScratch,
    counters: &mut TraceCounters,
    any_hit: bool,
    (first, count): (u32, u16),
    list: std::ops::Range<usize>,
) {
    let StreamScratch {
        columns: cols,
        shears,
        best,
        tally,
        ..
    } = s;
    let (slots, tests) = (
        first as usize..first as usize + usize::from(count),
        u64::from(count),
    );
    let (zero, one, widen) = (simd.splat(0.0), simd.splat(1.0), simd.splat(WIDEN));
    // The stream has rays, or it would have no list.
    let last = best.len() - 1;
    let mut any = false;
    for k in list.clone().step_by(S::LANES) {
        let in_list = u32::MAX >> (32 - (list.end - k).min(S::LANES));
        // A lane past the list's end reads whatever ray the column holds there (clamped to
        // one of this stream's), and is then masked out of `live`.
        let rays = &cols.ray[k..k + S::LANES];
        let ray = |l: usize| (rays[l] as usize).min(last);
        let mut t_max = simd.by_lane(|l| best[ray(l)].t);
        let near = simd.load(&cols.near, k);
        // As the one-ray stream skips a ray: `near > t · WIDEN`.
        let mut live = in_list & !simd.lt(simd.mul(t_max, widen), near);
        if live == 0 {
            continue;
        }
        any = true;
        let live_rays = u64::from(live.count_ones());
        tally.leaf_rays += live_rays;
        tally.leaf_tri_tests += live_rays * tests;
        counters.tri_tests += live_rays * tests;
        let shear = |j: usize| simd.by_lane(|l| shears[ray(l)][j]);
        let code = shear(3);
        let shear = [shear(0), shear(1), shear(2)];
        let on = [0, 1, 2].map(|j| [simd.bit_set(code, 2 * j), simd.bit_set(code, 2 * j + 1)]);
        let first_live = shears[ray(live.trailing_zeros() as usize)][3].to_bits();
        let axes = Axes {
            on,
            same: on
                .iter()
                .flatten()
                .all(|&m| m & live == live || m & live == 0)
                .then(|| axes_of(first_live)),
        };
        let [ox, oy, oz] = &cols.origin;
        let o = [simd.load(ox, k), simd.load(oy, k), simd.load(oz, k)];
        let o = along(simd, &axes.on, o);
        for slot in slots.clone() {
            let (block, tri) = (&bvh.blocks[slot / BLOCK], slot % BLOCK);
            // Each vertex relative to each lane's origin, along its shear axes.
            let a = relative(simd, &axes, o, &block.v[0], tri);
            let b = relative(simd, &axes, o, &block.v[1], tri);
            let c = relative(simd, &axes, o, &block.v[2], tri);
            let ax = simd.sub(a[0], simd.mul(shear[0], a[2]));
            let ay = simd.sub(a[1], simd.mul(shear[1], a[2]));
            let bx = simd.sub(b[0], simd.mul(shear[0], b[2]));
            let by = simd.sub(b[1], simd.mul(shear[1], b[2]));
            let cx = simd.sub(c[0], simd.mul(shear[0], c[2]));
            let cy = simd.sub(c[1], simd.mul(shear[1], c[2]));
            let mut u = simd.sub(simd.mul(cx, by), simd.mul(cy, bx));
            let mut v = simd.sub(simd.mul(ax, cy), simd.mul(ay, cx));
            let mut w = simd.sub(simd.mul(bx, ay), simd.mul(by, ax));
            // As in the one-ray test, in double precision where a product rounded to zero.
            let mut edges = live & (simd.eq(u, zero) | simd.eq(v, zero) | simd.eq(w, zero));
            if edges != 0 {
                let (ax, ay) = (lanes(simd, ax), lanes(simd, ay));
                let (bx, by) = (lanes(simd, bx), lanes(simd, by));
                let (cx, cy) = (lanes(simd, cx), lanes(simd, cy));
                let (mut us, mut vs, mut ws) = (lanes(simd, u), lanes(simd, v), lanes(simd, w));
                while edges != 0 {
                    let l = edges.trailing_zeros() as usize;
                    edges &= edges - 1;
                    let (ax, ay) = (f64::from(ax[l]), f64::from(ay[l]));
                    let (bx, by) = (f64::from(bx[l]), f64::from(by[l]));
                    let (cx, cy) = (f64::from(cx[l]), f64::from(cy[l]));
                    us[l] = (cx * by - cy * bx) as f32;
                    vs[l] = (ax * cy - ay * cx) as f32;
                    ws[l] = (bx * ay - by * ax) as f32;
                }
                (u, v, w) = (simd.load(&us, 0), simd.load(&vs, 0), simd.load(&ws, 0));
            }
            let outside = (simd.lt(u, zero) | simd.lt(v, zero) | simd.lt(w, zero))
                & (simd.lt(zero, u) | simd.lt(zero, v) | simd.lt(zero, w));
            let det = simd.add(simd.add(u, v), w);
            let (az, bz, cz) = (
                simd.mul(shear[2], a[2]),
                simd.mul(shear[2], b[2]),
                simd.mul(shear[2], c[2]),
            );
            let inv_det = simd.div(one, det);
            let uvw = simd.add(simd.add(simd.mul(u, az), simd.mul(v, bz)), simd.mul(w, cz));
            let t = simd.mul(uvw, inv_det);
            // A NaN `t` fails both comparisons, as it fails the one-triangle test.
            let mut hits =
                live & !outside & !simd.eq(det, zero) & simd.lt(zero, t) & simd.le(t, t_max);
            if hits == 0 {
                continue;
            }
            let (ts, b1, b2) = (
                lanes(simd, t),
                lanes(simd, simd.mul(v, inv_det)),
                lanes(simd, simd.mul(w, inv_det)),
            );
            let prim = block.prim[tri];
            let mut better = 0;
            while hits != 0 {
                let l = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                let (t, best) = (ts[l], &mut best[ray(l)]);
                if best.yields_to(t, prim) {
                    *best = Hit {
                        t,
                        prim,
                        u: b1[l],
                        v: b2[l],
                    };
                    if any_hit {
                        best.t = FINISHED;
                    }
                    better |= 1 << l;
                }
            }
            if any_hit {
                live &= !better;
            } else {
                t_max = simd.select(better, t, t_max);
            }
        }
    }
    tally.leaf_lists += u64::from(any);
}

/// The coordinates of `p` (a point per lane, or one splatted) along each lane's shear axes:
/// lane `l` of entry `j` is `p[a][l]` for the scene axis `a` that lane's shear maps to its
/// `j` (`on[j][a]` for `a` 0 and 1, else 2).
#[inline(always)]
fn along<S: Lanes>(simd: S, on: &[[u32; 2]; 3], p: [S::F; 3]) -> [S::F; 3] {
    let axis = |j: usize| simd.select(on[j][0], p[0], simd.select(on[j][1], p[1], p[2]));
    [axis(0), axis(1), axis(2)]
}

/// Which scene axis each lane's shear maps to its x, y and z: `on[j][a]` are the lanes
/// that map axis `a` (0 or 1; else 2) to their `j`, and `same` the axes of them all where
/// the lanes in play share them.
struct Axes {
    on: [[u32; 2]; 3],
    same: Option<[usize; 3]>,
}

/// A shear's axes as [`Axes::on`] reads them, in the bits of a float: bit `2j` where it maps
/// axis 0 to its `j`, bit `2j + 1` where it maps axis 1.
fn axes_code(axes: [usize; 3]) -> f32 {
    let code = (0..3).fold(0, |code, j| {
        code | u32::from(axes[j] == 0) << (2 * j) | u32::from(axes[j] == 1) << (2 * j + 1)
    });
    f32::from_bits(code)
}

/// The axes whose [`axes_code`] is `code`.
#[inline(always)]
fn axes_of(code: u32) -> [usize; 3] {
    let axis = |j: u32| match code >> (2 * j) & 3 {
        1 => 0,
        2 => 1,
        _ => 2,
    };
    [axis(0), axis(1), axis(2)]
}

/// Triangle `tri` of a block's vertex `p` (its coordinates by axis, four triangles a
/// vector) relative to each lane's origin `o`, along each lane's shear axes (`o` already
/// is).
#[inline(always)]
fn relative<S: Lanes>(
    simd: S,
    axes: &Axes,
    o: [S::F; 3],
    p: &[glam::Vec4; 3],
    tri: usize,
) -> [S::F; 3] {
    let splat = |axis: usize| simd.splat(p[axis].as_ref()[tri]);
    let p = match axes.same {
        Some([kx, ky, kz]) => [splat(kx), splat(ky), splat(kz)],
        None => along(simd, &axes.on, [splat(0), splat(1), splat(2)]),
    };
    [
        simd.sub(p[0], o[0]),
        simd.sub(p[1], o[1]),
        simd.sub(p[2], o[2]),
    ]
}

/// The lanes of `x` as an array.
#[inline(always)]
fn lanes<S: Lanes>(simd: S, x: S::F) -> [f32; MAX_LANES] {
    let mut out = [0.0; MAX_LANES];
    simd.store(x, &mut out);
    out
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
    // Without a branch on the keys: with the insertion sort of `wide::lanes_by`, and
    // `Columns::at_least` called out of line, the streams took 1-2 % longer (BENCHMARKS.md,
    // twenty-ninth session).
    let (order, m) = wide::lanes_by4(node.valid, Slices::centre_dot(node, mean).map(|c| -c));
    // The region of the child of rank r: `len + MAX_LANES` entries from `end + r·stride`.
    let (end, stride) = (list.end, list.len() + MAX_LANES);
    cols.reserve(end + m * stride);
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
            let mut far = simd.splat(f32::INFINITY);
            for axis in 0..3 {
                // Through the arrays: glam indexes a `Vec4` through a jump table on the lane.
                let lo = simd.splat(node.min[axis].as_ref()[lane]);
                let hi = simd.splat(node.max[axis].as_ref()[lane]);
                let a = simd.mul(simd.sub(lo, o[axis]), inv[axis]);
                let b = simd.mul(simd.sub(hi, o[axis]), inv[axis]);
                let near = simd.min(b, a);
                t0 = simd.max(near, t0);
                far = simd.min(simd.max(a, b), far);
            }
            // The one-ray test widens each axis's far distance before taking the least;
            // widening the least gives the same (rounding is monotone, and either form's
            // `minps` drops a NaN distance alike), with one product instead of three: 0-1 %
            // faster (BENCHMARKS.md, twenty-ninth session). Only a zero's sign may differ,
            // which no comparison sees, and `t1` is not kept.
            let t1 = simd.min(simd.mul(far, widen), t_max);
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
    use crate::bvh::stream::{SOLO_BELOW, StreamTally};
    use crate::bvh::{Bvh, hard_rays};
    use crate::intersect::ShearedRay;
    use crate::procedural::cornell_spheres;
    use crate::ray::Hit;
    use glam::Vec3;

    /// The closest hits and the occlusions of each batch's rays (the rays and the ids of one
    /// stream), traced a stream a batch with `s`, in sixteen lanes where the CPU has AVX-512
    /// unless not `sixteen`; and the counters, and `s` after.
    fn trace_streams<'a>(
        bvh: &Bvh,
        mut s: StreamScratch,
        sixteen: bool,
        batches: impl Iterator<Item = (&'a [Ray], &'a [u32])>,
    ) -> ((Vec<Hit>, Vec<bool>), TraceCounters, StreamScratch) {
        if !sixteen {
            s.simd16 = None;
        }
        let mut counters = TraceCounters::default();
        let (mut hits, mut blocked) = (Vec::new(), Vec::new());
        for (rays, ids) in batches {
            let mut h = vec![Hit::MISS; ids.len()];
            bvh.closest_stream(rays, ids, &mut h, &mut counters, &mut s);
            hits.extend(h);
            let mut b = vec![false; ids.len()];
            bvh.occluded_stream(rays, ids, &mut b, &mut counters, &mut s);
            blocked.extend(b);
        }
        ((hits, blocked), counters, s)
    }

    /// The hits as bits, so that `-0.0` and `0.0` differ.
    fn bits(hits: &[Hit]) -> Vec<[u32; 4]> {
        hits.iter()
            .map(|h| [h.t.to_bits(), h.prim, h.u.to_bits(), h.v.to_bits()])
            .collect()
    }

    /// A floor of squares split along their diagonals (some triangles twice, so that two
    /// hits tie) under a ceiling, seen by clusters of rays from a small region: through the
    /// floor's vertices and edge midpoints, grazing it, and up to the ceiling, so that one
    /// list mixes shears that map different axes to z, and both signs. The directions are
    /// dyadic, not unit length, so that the shears are exact and a ray through an edge
    /// makes a product exactly zero, which the one-ray test decides in double precision.
    /// Every leaf is reached by a list (no hand-off) or with the default hand-off; tested a
    /// ray per lane, sixteen and eight lanes, the lists give the same closest hits and
    /// occlusions, node and triangle tests and tally as tested a ray at a time.
    #[test]
    fn leaf_lists_tested_a_ray_per_lane_hit_what_a_ray_at_a_time_hits() {
        use crate::rng::PathKey;
        let mut tris = Vec::new();
        let mut twice = Vec::new();
        for i in 0..16 {
            for j in 0..16 {
                let p = |di: f32, dj: f32| {
                    Vec3::new(
                        (i as f32 + di) * 0.5 - 4.0,
                        (j as f32 + dj) * 0.5 - 4.0,
                        0.0,
                    )
                };
                tris.push([p(0.0, 0.0), p(1.0, 0.0), p(1.0, 1.0)]);
                if (i + j) % 5 == 0 {
                    twice.push(tris.len() as u32 - 1);
                    tris.push(tris[tris.len() - 1]);
                }
                tris.push([p(0.0, 0.0), p(1.0, 1.0), p(0.0, 1.0)]);
            }
        }
        let ceiling = |x: f32, y: f32| Vec3::new(x, y, 3.0);
        tris.push([ceiling(-8.0, -8.0), ceiling(8.0, -8.0), ceiling(8.0, 8.0)]);
        tris.push([ceiling(-8.0, -8.0), ceiling(8.0, 8.0), ceiling(-8.0, 8.0)]);
        let bvh = Bvh::build(&tris);
        // A multiple of 1/16 from 1/16 to `n`/16, never zero.
        let step = |k: &PathKey, dim: u32, n: f32| (k.uniform(0, dim) * n).floor() / 16.0 + 0.0625;
        let mut clusters = Vec::new();
        let mut mixed = 0;
        for c in 0..24u32 {
            let g = PathKey::new(41, c, 0);
            let height = [1.0, 2.0][c as usize % 2];
            let base = Vec3::new(step(&g, 0, 32.0) - 1.0, step(&g, 1, 32.0) - 1.0, height);
            let corner = Vec3::new(
                (g.uniform(0, 2) * 12.0).floor() * 0.5 - 3.0,
                (g.uniform(0, 3) * 12.0).floor() * 0.5 - 3.0,
                0.0,
            );
            let rays: Vec<Ray> = (0..400u32)
                .map(|r| {
                    let k = PathKey::new(42, c, r);
                    // Off the sixteenths by half of one, so that no ray to a vertex or a
                    // midpoint runs along an axis.
                    let origin =
                        base + Vec3::new(step(&k, 0, 4.0), step(&k, 1, 4.0), 0.0) + 1.0 / 32.0;
                    // One of the cluster's 16 vertices of the floor, or the midpoint of an
                    // edge beside it.
                    let vertex = corner
                        + Vec3::new(
                            (k.uniform(0, 2) * 4.0).floor() * 0.5,
                            (k.uniform(0, 3) * 4.0).floor() * 0.5,
                            0.0,
                        );
                    let dir = match r % 5 {
                        0 => vertex - origin,
                        1 => vertex + Vec3::new(0.25, 0.0, 0.0) - origin,
                        2 => vertex + Vec3::new(0.25, 0.25, 0.0) - origin,
                        3 => Vec3::new(
                            [2.0, -2.0, 4.0, -4.0][r as usize / 5 % 4],
                            step(&k, 4, 16.0) - 0.53125,
                            -1.0,
                        ),
                        _ => Vec3::new(
                            step(&k, 4, 16.0) - 0.53125,
                            step(&k, 5, 16.0) - 0.53125,
                            1.0,
                        ),
                    };
                    let t_max = [f32::INFINITY, 1.0, 0.5][r as usize % 3];
                    Ray { origin, dir, t_max }
                })
                .collect();
            let axes: Vec<_> = rays.iter().map(|r| ShearedRay::new(r).axes()).collect();
            mixed += usize::from(axes.iter().any(|a| *a != axes[0]));
            clusters.push(rays);
        }
        assert!(mixed >= 20, "clusters of mixed shears: {mixed}");
        let (mut edges, mut ties, mut compared) = (0, 0, 0);
        for solo_below in [0, SOLO_BELOW] {
            let ids: Vec<u32> = (0..400).collect();
            let trace = |leaf_lanes: bool, sixteen: bool| {
                let s = StreamScratch {
                    leaf_lanes,
                    solo_below,
                    ..StreamScratch::default()
                };
                let batches = clusters.iter().map(|rays| (&rays[..], &ids[..]));
                let (results, counters, s) = trace_streams(&bvh, s, sixteen, batches);
                (results, counters, s.tally, s.ray_lanes_width())
            };
            for sixteen in [true, false] {
                let ((hits, blocked), counters, tally, width) = trace(true, sixteen);
                if width == 0 || (!sixteen && width == 16) {
                    continue;
                }
                compared += 1;
                let ((one_hits, one_blocked), one_counters, one_tally, _) = trace(false, sixteen);
                assert_eq!(
                    bits(&hits),
                    bits(&one_hits),
                    "{width} lanes, hand-off below {solo_below}"
                );
                assert_eq!(
                    blocked, one_blocked,
                    "{width} lanes, hand-off below {solo_below}"
                );
                assert_eq!(
                    counters, one_counters,
                    "{width} lanes, hand-off below {solo_below}"
                );
                assert_eq!(
                    tally, one_tally,
                    "{width} lanes, hand-off below {solo_below}"
                );
                if solo_below == 0 {
                    assert_eq!(
                        tally.leaf_tri_tests, counters.tri_tests,
                        "every leaf by a list"
                    );
                }

                assert!(tally.leaf_rays > 10 * tally.leaf_lists, "{tally:?}");
                edges += hits
                    .iter()
                    .filter(|h| h.is_hit() && (h.u == 0.0 || h.v == 0.0 || h.u + h.v == 1.0))
                    .count();
                ties += hits.iter().filter(|h| twice.contains(&h.prim)).count();
                assert!(blocked.iter().any(|&b| b) && !blocked.iter().all(|&b| b));
            }
        }
        if compared == 0 {
            eprintln!("skipped: this CPU has neither AVX-512 nor AVX2, so no ray-per-lane stream");
            return;
        }
        assert!(
            edges > 5000 && ties > 1000,
            "on an edge or vertex {edges}, ties {ties}"
        );
    }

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
            let s = StreamScratch {
                ray_lanes,
                ..StreamScratch::default()
            };
            let batches = ids.chunks(700).map(|chunk| (&rays[..], chunk));
            let (results, counters, s) = trace_streams(&bvh, s, sixteen, batches);
            let used = !s.columns.ray.is_empty();
            (results, counters, s.tally, used, s.ray_lanes_width())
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
