//! Four-wide BVH nodes, collapsed from obvhs' binary tree, and the node test that checks one
//! ray against a node's four child boxes at once (glam's `Vec4`, SSE2 on x86_64).
//!
//! The four-wide test computes, lane by lane, exactly the operations of the one-box test it
//! replaced (same subtractions, products, comparisons and selects in the same order, a
//! comparison and its select done by one `min` or `max` where the two agree), so
//! each lane's answer is the scalar test's answer bit for bit, and the test stays as
//! conservative as the module documentation of [`super`] requires.

use glam::{BVec4A, Vec3, Vec4};
use obvhs::bvh2::node::Bvh2Node;

use super::GAMMA3;
use crate::intersect::ShearedRay;
use crate::ray::Ray;

/// The widening factor of slab far distances (pbrt-v4's `1 + 2·γ(3)`).
pub(super) const WIDEN: f32 = 1.0 + 2.0 * GAMMA3;

/// A node with up to four children, their boxes stored lane by lane (structure of arrays).
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
pub(super) struct Node4 {
    /// Per axis, the four children's box minima.
    pub min: [Vec4; 3],
    /// Per axis, the four children's box maxima.
    pub max: [Vec4; 3],
    /// An inner child's node index, or a leaf child's first triangle slot (`LeafTris`).
    pub child: [u32; 4],
    /// A leaf child's triangle count; 0 for an inner child.
    pub count: [u16; 4],
    /// Bit `i` is set when lane `i` holds a child.
    pub valid: u32,
    /// Fills the node to its 128 bytes, so that it has no padding and can live in any
    /// plain memory (`huge.rs`).
    pad: u32,
}

impl Node4 {
    const EMPTY: Node4 = Node4 {
        min: [Vec4::ZERO; 3],
        max: [Vec4::ZERO; 3],
        child: [0; 4],
        count: [0; 4],
        valid: 0,
        pad: 0,
    };

    fn set_lane(&mut self, lane: usize, node: &Bvh2Node, child: u32, count: u16) {
        for axis in 0..3 {
            self.min[axis][lane] = node.aabb.min[axis];
            self.max[axis][lane] = node.aabb.max[axis];
        }
        self.child[lane] = child;
        self.count[lane] = count;
        self.valid |= 1 << lane;
    }

    /// Lane by lane, the dot product of each child box's centre (times two) with `d`.
    pub fn centre_dot(&self, d: Vec3) -> Vec4 {
        (self.min[0] + self.max[0]) * d.x
            + (self.min[1] + self.max[1]) * d.y
            + (self.min[2] + self.max[2]) * d.z
    }
}

fn surface_area(node: &Bvh2Node) -> f32 {
    let e = node.aabb.max - node.aabb.min;
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// Collapses a binary tree into four-wide nodes: each node takes its binary node's two
/// children and keeps opening the inner candidate of largest surface area until it holds
/// four. Node 0 is the root; a binary tree that is a single leaf becomes a root of one leaf
/// lane. Nodes are laid out depth first, a node's inner children next to each other.
pub(super) fn collapse(b2: &[Bvh2Node]) -> Vec<Node4> {
    if b2.is_empty() {
        return Vec::new();
    }
    let mut out = vec![Node4::EMPTY];
    let mut work = vec![(0usize, 0usize)];
    while let Some((n2, slot)) = work.pop() {
        let mut cand = [0usize; 4];
        let mut len = 1;
        cand[0] = n2;
        if b2[n2].prim_count == 0 {
            let first = b2[n2].first_index as usize;
            cand[..2].copy_from_slice(&[first, first + 1]);
            len = 2;
            while len < 4 {
                let Some(open) =
                    (0..len)
                        .filter(|&i| b2[cand[i]].prim_count == 0)
                        .max_by(|&a, &b| {
                            surface_area(&b2[cand[a]]).total_cmp(&surface_area(&b2[cand[b]]))
                        })
                else {
                    break;
                };
                let first = b2[cand[open]].first_index as usize;
                cand[open] = first;
                cand[len] = first + 1;
                len += 1;
            }
        }
        let mut node = Node4::EMPTY;
        for (lane, &c) in cand[..len].iter().enumerate() {
            let n = &b2[c];
            if n.prim_count > 0 {
                let count =
                    u16::try_from(n.prim_count).expect("obvhs leaves hold at most 255 primitives");
                node.set_lane(lane, n, n.first_index, count);
            } else {
                let index = out.len();
                out.push(Node4::EMPTY);
                node.set_lane(lane, n, index as u32, 0);
                work.push((c, index));
            }
        }
        out[slot] = node;
    }
    out
}

/// The lanes set in `mask`, in ascending order of `key` (an insertion sort of at most `N`,
/// four, or eight for the eight-wide experiment), and how many there are.
#[inline(always)]
pub(super) fn lanes_by<const N: usize>(mut mask: u32, key: [f32; N]) -> ([usize; N], usize) {
    let mut order = [0usize; N];
    let mut n = 0;
    while mask != 0 {
        let lane = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        let mut j = n;
        while j > 0 && key[order[j - 1]] > key[lane] {
            order[j] = order[j - 1];
            j -= 1;
        }
        order[j] = lane;
        n += 1;
    }
    (order, n)
}

/// The lanes set in `mask` in the reverse of [`lanes_by`]'s order (farthest first; of equal
/// keys the higher lane first), in the first of the four places, and how many there are;
/// the other places say lane 0 and mean nothing. A sorting network of five compare-exchanges
/// on (key, lane) packed into integers, so no branch depends on the keys: the insertion sort
/// of [`lanes_by`] mispredicts about as often as the order of a ray's children changes.
///
/// The keys must be entry distances: never negative, never NaN, so that their bits order
/// them as numbers. The node test makes them so (its entry distance starts at `+0` and only
/// grows, through `maxps`, which keeps `+0` against `-0` and drops a NaN).
#[inline(always)]
pub(super) fn far_to_near4(mask: u32, key: [f32; 4]) -> ([usize; 4], usize) {
    // Bit 34 marks a lane in `mask`, so every such lane sorts before every other.
    let packed = |lane: usize| {
        let k = key[lane];
        debug_assert!(
            mask >> lane & 1 == 0 || k.is_sign_positive() && !k.is_nan(),
            "{k}"
        );
        let on = 0u64.wrapping_sub(u64::from(mask >> lane & 1));
        on & (1 << 34 | u64::from(k.to_bits()) << 2 | lane as u64)
    };
    let k = largest_first([packed(0), packed(1), packed(2), packed(3)]);
    (
        k.map(|p| (p & 3) as usize),
        (mask & 0xf).count_ones() as usize,
    )
}

/// `k` sorted largest first by a sorting network of five compare-exchanges, without a branch.
#[inline(always)]
fn largest_first(mut k: [u64; 4]) -> [u64; 4] {
    for (a, b) in [(0, 1), (2, 3), (0, 2), (1, 3), (1, 2)] {
        let (x, y) = (k[a], k[b]);
        k[a] = x.max(y);
        k[b] = x.min(y);
    }
    k
}

/// [`lanes_by`] for four lanes and keys of any sign (not NaN), by the sorting network of
/// [`far_to_near4`] ([`largest_first`]), so that no branch depends on the keys. Each key is
/// taken as an integer that orders as the key does (`-0` as `+0`, as the comparisons of
/// `lanes_by` take it), and the lane is packed below it so that equal keys keep their
/// lanes' order.
#[inline(always)]
pub(super) fn lanes_by4(mask: u32, key: [f32; 4]) -> ([usize; 4], usize) {
    // Bit 34 marks a lane in `mask`, so every such lane sorts before every other; the
    // network sorts the largest first, so the keys' order and the lanes' are inverted.
    let packed = |lane: usize| {
        let k = key[lane];
        debug_assert!(mask >> lane & 1 == 0 || !k.is_nan(), "{k}");
        let bits = (k + 0.0).to_bits();
        let ordered = if bits >> 31 == 1 {
            !bits
        } else {
            bits | 1 << 31
        };
        let on = 0u64.wrapping_sub(u64::from(mask >> lane & 1));
        on & (1 << 34 | u64::from(!ordered) << 2 | (3 - lane as u64))
    };
    let k = largest_first([packed(0), packed(1), packed(2), packed(3)]);
    (
        k.map(|p| 3 - (p & 3) as usize),
        (mask & 0xf).count_ones() as usize,
    )
}

/// `x < y ? x : y`, lane by lane: `y` where either is NaN, `x` where they are equal (so
/// `-0` against `+0` keeps `x`'s sign). That is the select of a less-than comparison, the
/// form the node test was written in; on x86_64 it is glam's `min`, one `minps` (whose
/// rules these are) instead of a comparison and three bit operations (SSE2 has no blend).
/// A test pins the rules, should glam's `min` change.
#[inline(always)]
pub(super) fn lesser(x: Vec4, y: Vec4) -> Vec4 {
    #[cfg(target_arch = "x86_64")]
    return x.min(y);
    #[cfg(not(target_arch = "x86_64"))]
    Vec4::select(x.cmplt(y), x, y)
}

/// `x > y ? x : y`, lane by lane, with [`lesser`]'s rules for NaN and equal lanes; glam's
/// `max`, one `maxps`, on x86_64.
#[inline(always)]
pub(super) fn greater(x: Vec4, y: Vec4) -> Vec4 {
    #[cfg(target_arch = "x86_64")]
    return x.max(y);
    #[cfg(not(target_arch = "x86_64"))]
    Vec4::select(x.cmpgt(y), x, y)
}

/// A ray with the quantities the node test needs, computed once and splatted to four lanes.
pub(super) struct PreparedRay {
    pub(super) origin: [Vec4; 3],
    pub(super) inv_dir: [Vec4; 3],
    /// Axes along which the direction is zero.
    pub(super) parallel: [bool; 3],
    /// Whether the direction is nonzero along every axis (no `parallel` axis).
    pub(super) all_axes: bool,
    pub sheared: ShearedRay,
}

impl PreparedRay {
    /// Inlined into its callers, which run inside the AVX2 and AVX-512 functions: called,
    /// it wrote its 160 bytes to the stack in 16-byte pieces that the caller then copied in
    /// 32-byte ones, loads the CPU cannot forward from those stores.
    #[inline(always)]
    pub fn new(ray: &Ray) -> Self {
        let (o, d) = (ray.origin, ray.dir);
        let inv = d.recip();
        let parallel = [d.x == 0.0, d.y == 0.0, d.z == 0.0];
        PreparedRay {
            origin: [Vec4::splat(o.x), Vec4::splat(o.y), Vec4::splat(o.z)],
            inv_dir: [Vec4::splat(inv.x), Vec4::splat(inv.y), Vec4::splat(inv.z)],
            parallel,
            all_axes: !parallel.contains(&true),
            sheared: ShearedRay::new(ray),
        }
    }

    /// Which of `node`'s children the ray enters within `[0, t_max]` (bit per lane), and
    /// each lane's entry distance.
    ///
    /// An axis the ray does not move along (zero direction component) is decided exactly:
    /// the origin's coordinate is inside the slab (closed) or the box is missed. Computing it
    /// through `1/0 = ±∞` instead gives `0 · ∞ = NaN` for an origin on the slab's plane, and
    /// then `±∞` or NaN interval ends that cull a box the ray runs along (pbrt-v4's test has
    /// that hole too). A NaN from a subnormal direction component never moves an interval
    /// end: every update is a select on a comparison that NaN fails.
    #[inline(always)]
    pub fn enter4(&self, node: &Node4, t_max: f32) -> (u32, Vec4) {
        let widen = Vec4::splat(WIDEN);
        let mut t0 = Vec4::ZERO;
        let mut t1 = Vec4::splat(t_max);
        // Narrows the interval to the slabs of `axis`.
        let mut slab = |axis: usize| {
            let o = self.origin[axis];
            let a = (node.min[axis] - o) * self.inv_dir[axis];
            let b = (node.max[axis] - o) * self.inv_dir[axis];
            let near = lesser(b, a);
            let far = greater(a, b) * widen;
            t0 = greater(near, t0);
            t1 = lesser(far, t1);
        };
        let mut outside = BVec4A::splat(false);
        if self.all_axes {
            // Without a branch per axis, the three slabs are straight-line code: in a
            // stream's descents, which run from the cache, the loop's branches were a tenth
            // of a node visit's instructions.
            slab(0);
            slab(1);
            slab(2);
        } else {
            for axis in 0..3 {
                if self.parallel[axis] {
                    let o = self.origin[axis];
                    outside |= o.cmplt(node.min[axis]) | o.cmpgt(node.max[axis]);
                } else {
                    slab(axis);
                }
            }
        }
        // The best distance itself is widened too: a hit exactly at `t_max` is kept.
        let entered = t0.cmple(t1 * widen) & !outside;
        (entered.bitmask() & node.valid, t0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::PathKey;

    /// Every mask of four lanes, with keys drawn from few values (so that ties and zeros are
    /// common) and from the whole range: the network gives the insertion sort's order,
    /// reversed.
    #[test]
    fn far_to_near_is_the_insertion_sorts_order_reversed() {
        for i in 0..20_000u32 {
            let k = PathKey::new(23, i, 0);
            let key: [f32; 4] = std::array::from_fn(|lane| match i % 3 {
                0 => (k.uniform(0, lane as u32) * 3.0).floor(),
                1 => k.uniform(0, lane as u32) * 1e-38,
                _ => (k.uniform(0, lane as u32) * 40.0).exp2() - 1.0,
            });
            let mask = i % 16;
            let (order, n) = lanes_by(mask, key);
            let (far, m) = far_to_near4(mask, key);
            assert_eq!(m, n, "mask {mask:04b}");
            let near_first: Vec<usize> = far[..m].iter().rev().copied().collect();
            assert_eq!(near_first, order[..n], "mask {mask:04b} keys {key:?}");
        }
    }

    /// Every mask of four lanes, with keys of both signs drawn from few values (so that
    /// ties, and zeros of either sign, are common), tiny ones, huge ones and infinities:
    /// the network gives the insertion sort's order.
    #[test]
    fn lanes_by4_is_the_insertion_sorts_order() {
        for i in 0..40_000u32 {
            let k = PathKey::new(29, i, 0);
            let key: [f32; 4] = std::array::from_fn(|lane| {
                let u = k.uniform(0, lane as u32);
                let sign = if k.uniform(1, lane as u32) < 0.5 {
                    -1.0
                } else {
                    1.0
                };
                sign * match i % 4 {
                    0 => (u * 3.0).floor(),
                    1 => u * 1e-38,
                    2 => (u * 40.0).exp2() - 1.0,
                    _ => [0.0, 1.0, f32::INFINITY, f32::MIN_POSITIVE][(u * 4.0) as usize % 4],
                }
            });
            let mask = i % 16;
            let (order, n) = lanes_by(mask, key);
            let (network, m) = lanes_by4(mask, key);
            assert_eq!(m, n, "mask {mask:04b}");
            assert_eq!(network[..m], order[..n], "mask {mask:04b} keys {key:?}");
        }
    }

    /// The one-box test the four-wide one replaced, kept as the reference.
    fn enter_one(ray: &Ray, min: Vec3, max: Vec3, t_max: f32) -> Option<f32> {
        let inv = ray.dir.recip();
        let lo = (min - ray.origin) * inv;
        let hi = (max - ray.origin) * inv;
        let (mut t0, mut t1) = (0.0f32, t_max);
        for axis in 0..3 {
            if ray.dir[axis] == 0.0 {
                let o = ray.origin[axis];
                if o < min[axis] || o > max[axis] {
                    return None;
                }
                continue;
            }
            let (a, b) = (lo[axis], hi[axis]);
            let (near, far) = if a > b { (b, a) } else { (a, b) };
            let far = far * WIDEN;
            if near > t0 {
                t0 = near;
            }
            if far < t1 {
                t1 = far;
            }
        }
        (t0 <= t1 * WIDEN).then_some(t0)
    }

    /// Boxes and rays on a coarse grid (so origins lie on slab planes and directions have
    /// zero and subnormal components): every lane agrees with the one-box test, bit for bit.
    #[test]
    fn each_lane_equals_the_one_box_test() {
        let grid = |k: &PathKey, dim: u32| (k.uniform(0, dim) * 8.0).floor() * 0.25 - 1.0;
        let comp = |k: &PathKey, dim: u32| match (k.uniform(1, dim) * 6.0) as u32 {
            0 => 0.0,
            1 => 1e-40,
            2 => -1e-40,
            _ => k.uniform(2, dim) * 2.0 - 1.0,
        };
        let mut node = Node4::EMPTY;
        let mut boxes = [(Vec3::ZERO, Vec3::ZERO); 4];
        let mut agreed = 0;
        for i in 0..200_000u32 {
            let k = PathKey::new(11, i, 0);
            if i % 64 == 0 {
                for (lane, b) in boxes.iter_mut().enumerate() {
                    let kb = PathKey::new(12, i, lane as u32);
                    let a = Vec3::new(grid(&kb, 0), grid(&kb, 1), grid(&kb, 2));
                    let c = Vec3::new(grid(&kb, 3), grid(&kb, 4), grid(&kb, 5));
                    *b = (a.min(c), a.max(c));
                    for axis in 0..3 {
                        node.min[axis][lane] = b.0[axis];
                        node.max[axis][lane] = b.1[axis];
                    }
                }
                node.valid = 0b1111;
            }
            let ray = Ray {
                origin: Vec3::new(grid(&k, 0), grid(&k, 1), grid(&k, 2)),
                dir: Vec3::new(comp(&k, 3), comp(&k, 4), comp(&k, 5)),
                t_max: if i % 3 == 0 {
                    f32::INFINITY
                } else {
                    k.uniform(0, 6) * 3.0
                },
            };
            let (mask, t0) = PreparedRay::new(&ray).enter4(&node, ray.t_max);
            for (lane, b) in boxes.iter().enumerate() {
                let expected = enter_one(&ray, b.0, b.1, ray.t_max);
                let got = (mask >> lane & 1 == 1).then_some(t0[lane]);
                assert_eq!(
                    got.map(f32::to_bits),
                    expected.map(f32::to_bits),
                    "ray {ray:?} box {b:?}"
                );
                agreed += usize::from(expected.is_some());
            }
        }
        assert!(
            agreed > 10_000,
            "the boxes are entered often enough to test: {agreed}"
        );
    }

    /// The node test's `min` and `max` are the selects of their comparisons, NaN and signed
    /// zeros included: where the comparison fails, the second operand.
    #[test]
    fn lesser_and_greater_select_like_their_comparisons() {
        let values = [
            f32::NAN,
            -0.0,
            0.0,
            1.0,
            -1.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        for &x in &values {
            for &y in &values {
                let (xs, ys) = (Vec4::splat(x), Vec4::splat(y));
                let lt = if x < y { x } else { y };
                let gt = if x > y { x } else { y };
                assert_eq!(lesser(xs, ys).x.to_bits(), lt.to_bits(), "lesser({x}, {y})");
                assert_eq!(
                    greater(xs, ys).x.to_bits(),
                    gt.to_bits(),
                    "greater({x}, {y})"
                );
            }
        }
    }

    #[test]
    fn empty_lanes_are_never_entered() {
        let mut node = Node4::EMPTY;
        node.min[0][1] = -1.0;
        node.valid = 0b10;
        for lane in [0, 2, 3] {
            node.max[0][lane] = 1.0;
        }
        let ray = Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
            t_max: f32::INFINITY,
        };
        let (mask, _) = PreparedRay::new(&ray).enter4(&node, ray.t_max);
        assert_eq!(mask, 0b10);
    }
}
