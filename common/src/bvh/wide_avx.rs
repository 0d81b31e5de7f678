//! The four-wide node test for two rays at once, in the eight lanes of AVX: a stream tests
//! many rays against one node, so the node's boxes are loaded once into 256-bit registers
//! (each 128-bit half the node's four lanes) and each instruction serves two rays, where the
//! portable test (`wide.rs`) serves one.
//!
//! Each lane computes exactly the portable test's operations (the same subtractions,
//! products, comparisons and selects in the same order, as `vminps` and `vmaxps` where the
//! portable test has `minps` and `maxps`; no fused multiply-add), so each
//! ray's mask and entry distances are the portable test's bit for bit. A ray that does not
//! move along some axis takes the portable test, which decides that axis exactly.
//!
//! The CPU's support is detected at run time (`pulp`'s safe tokens), so the build stays
//! portable: a CPU without AVX2 runs the portable test.

use glam::Vec4;
use pulp::x86::V3;
use std::arch::x86_64::{__m128, __m256, _CMP_LE_OQ};

use super::WIDEN;
use super::wide::{Node4, PreparedRay};

/// A node's child boxes with each axis' four lanes in both halves of a 256-bit register.
#[derive(Clone, Copy)]
pub(super) struct Node4x2 {
    min: [__m256; 3],
    max: [__m256; 3],
    valid: u32,
}

/// The eight-lane token, if this CPU has AVX2 (`x86-64-v3`).
pub(super) fn token() -> Option<V3> {
    V3::try_new()
}

#[inline(always)]
fn twice(simd: V3, v: Vec4) -> __m256 {
    let v = __m128::from(v);
    simd.avx._mm256_set_m128(v, v)
}

#[inline(always)]
fn pair(simd: V3, lo: Vec4, hi: Vec4) -> __m256 {
    simd.avx._mm256_set_m128(__m128::from(hi), __m128::from(lo))
}

impl Node4x2 {
    #[inline(always)]
    pub fn new(simd: V3, node: &Node4) -> Self {
        Node4x2 {
            min: node.min.map(|m| twice(simd, m)),
            max: node.max.map(|m| twice(simd, m)),
            valid: node.valid,
        }
    }
}

impl PreparedRay {
    /// Whether the eight-lane test may take this ray: it moves along every axis.
    #[inline(always)]
    pub fn pairs(&self) -> bool {
        self.all_axes
    }

    /// [`PreparedRay::enter4`] of `self` (within `t_self`) and of `other` (within
    /// `t_other`) against one node, in one pass of eight lanes. Both rays must move along
    /// every axis ([`PreparedRay::pairs`]).
    #[inline(always)]
    pub fn enter4_pair(
        &self,
        other: &PreparedRay,
        simd: V3,
        node: &Node4x2,
        t_self: f32,
        t_other: f32,
    ) -> [(u32, [f32; 4]); 2] {
        let avx = simd.avx;
        let widen = avx._mm256_set1_ps(WIDEN);
        let mut t0 = avx._mm256_setzero_ps();
        let mut t1 = pair(simd, Vec4::splat(t_self), Vec4::splat(t_other));
        for axis in 0..3 {
            let o = pair(simd, self.origin[axis], other.origin[axis]);
            let inv = pair(simd, self.inv_dir[axis], other.inv_dir[axis]);
            let a = avx._mm256_mul_ps(avx._mm256_sub_ps(node.min[axis], o), inv);
            let b = avx._mm256_mul_ps(avx._mm256_sub_ps(node.max[axis], o), inv);
            let near = avx._mm256_min_ps(b, a);
            let far = avx._mm256_mul_ps(avx._mm256_max_ps(a, b), widen);
            t0 = avx._mm256_max_ps(near, t0);
            t1 = avx._mm256_min_ps(far, t1);
        }
        let entered = avx._mm256_cmp_ps::<_CMP_LE_OQ>(t0, avx._mm256_mul_ps(t1, widen));
        let bits = avx._mm256_movemask_ps(entered) as u32;
        let half = |v: __m128| Vec4::from(v).to_array();
        [
            (bits & node.valid, half(avx._mm256_extractf128_ps::<0>(t0))),
            (
                bits >> 4 & node.valid,
                half(avx._mm256_extractf128_ps::<1>(t0)),
            ),
        ]
    }
}

#[cfg(test)]
mod tests {
    use glam::Vec3;

    use super::*;
    use crate::ray::Ray;
    use crate::rng::PathKey;

    /// Boxes and rays on a coarse grid (origins on slab planes, directions with subnormal
    /// components), both rays of each pair within their own distance: each half of the
    /// eight-lane test equals the portable test, bit for bit.
    #[test]
    fn each_half_equals_the_portable_test() {
        let Some(simd) = token() else {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        };
        let grid = |k: &PathKey, dim: u32| (k.uniform(0, dim) * 8.0).floor() * 0.25 - 1.0;
        let comp = |k: &PathKey, dim: u32| match (k.uniform(1, dim) * 5.0) as u32 {
            0 => 1e-40,
            1 => -1e-40,
            _ => k.uniform(2, dim) * 2.0 - 1.0,
        };
        let ray = |k: &PathKey| Ray {
            origin: Vec3::new(grid(k, 0), grid(k, 1), grid(k, 2)),
            dir: Vec3::new(comp(k, 3), comp(k, 4), comp(k, 5)),
            t_max: if k.uniform(3, 0) < 0.3 {
                f32::INFINITY
            } else {
                k.uniform(0, 6) * 3.0
            },
        };
        let mut node: Node4 = bytemuck::Zeroable::zeroed();
        node.valid = 0b1011;
        let (mut entered, mut pairs) = (0, 0);
        for i in 0..100_000u32 {
            if i % 64 == 0 {
                for lane in 0..4 {
                    let kb = PathKey::new(22, i, lane);
                    let a = Vec3::new(grid(&kb, 0), grid(&kb, 1), grid(&kb, 2));
                    let c = Vec3::new(grid(&kb, 3), grid(&kb, 4), grid(&kb, 5));
                    for axis in 0..3 {
                        node.min[axis][lane as usize] = a.min(c)[axis];
                        node.max[axis][lane as usize] = a.max(c)[axis];
                    }
                }
            }
            let (ra, rb) = (ray(&PathKey::new(21, i, 0)), ray(&PathKey::new(21, i, 1)));
            let (pa, pb) = (PreparedRay::new(&ra), PreparedRay::new(&rb));
            assert!(pa.pairs() && pb.pairs());
            let got = pa.enter4_pair(&pb, simd, &Node4x2::new(simd, &node), ra.t_max, rb.t_max);
            for ((p, r), (mask, near)) in [(&pa, &ra), (&pb, &rb)].into_iter().zip(got) {
                let (want_mask, want_near) = p.enter4(&node, r.t_max);
                assert_eq!(mask, want_mask, "ray {r:?} node {node:?}");
                let bits = |v: [f32; 4]| v.map(f32::to_bits);
                assert_eq!(bits(near), bits(want_near.to_array()), "ray {r:?}");
                entered += mask.count_ones();
            }
            pairs += 1;
        }
        assert!(
            entered > 20_000,
            "boxes are entered often enough to test: {entered} of {pairs} pairs"
        );
    }

    #[test]
    fn rays_along_an_axis_do_not_pair() {
        let along = |dir| {
            PreparedRay::new(&Ray {
                origin: Vec3::ZERO,
                dir,
                t_max: 1.0,
            })
            .pairs()
        };
        assert!(!along(Vec3::X));
        assert!(!along(Vec3::new(0.6, 0.0, 0.8)));
        assert!(along(Vec3::new(0.6, 1e-40, 0.8)));
    }
}
