//! Eight-wide nodes, measured by the benchmark against the four-wide tree; no render uses
//! them yet.
//!
//! The tree is made from the four-wide one by opening inner children into their parent
//! while it has room for all their lanes (largest surface area first), so it has the same
//! leaves and about half the nodes, and a ray visits about a third fewer. A node is tested
//! in the eight lanes of AVX2 with exactly the operations of the four-wide test
//! ([`PreparedRay::enter4`]) lane by lane, so each box gets the same conservative answer and
//! the closest hit is exactly the per-ray one (the module documentation of [`super`]). Only
//! per-ray traversal is written, one ray or several at once; the streams are not.

use pulp::x86::V3;
use std::arch::x86_64::{__m256, _CMP_GT_OQ, _CMP_LE_OQ, _CMP_LT_OQ};

use super::wide::{self, Node4, PreparedRay, WIDEN};
use super::{Bvh, Descent, TraceCounters, reported, unfound};
use crate::ray::{Hit, Ray};

/// An eight-wide node (four cache lines), its boxes stored lane by lane.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
pub struct Node8 {
    min: [[f32; 8]; 3],
    max: [[f32; 8]; 3],
    child: [u32; 8],
    count: [u16; 8],
    valid: u32,
    pad: [u32; 3],
}

/// (box min, box max, child, count) of one lane.
type Lane = ([f32; 3], [f32; 3], u32, u16);

fn lanes_of(n: &Node4) -> Vec<Lane> {
    (0..4)
        .filter(|l| n.valid >> l & 1 == 1)
        .map(|l| {
            (
                [n.min[0][l], n.min[1][l], n.min[2][l]],
                [n.max[0][l], n.max[1][l], n.max[2][l]],
                n.child[l],
                n.count[l],
            )
        })
        .collect()
}

fn area((min, max, _, _): &Lane) -> f32 {
    let e = [max[0] - min[0], max[1] - min[1], max[2] - min[2]];
    e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
}

/// The eight-wide tree of `nodes` (node 0 the root).
fn widen(nodes: &[Node4]) -> Vec<Node8> {
    let empty = Node8 {
        min: [[0.0; 8]; 3],
        max: [[0.0; 8]; 3],
        child: [0; 8],
        count: [0; 8],
        valid: 0,
        pad: [0; 3],
    };
    let mut out = vec![empty];
    let mut work = vec![(0usize, 0usize)];
    while let Some((n4, slot)) = work.pop() {
        let mut lanes = lanes_of(&nodes[n4]);
        loop {
            let open = (0..lanes.len())
                .filter(|&i| {
                    lanes[i].3 == 0
                        && lanes.len() - 1 + nodes[lanes[i].2 as usize].valid.count_ones() as usize
                            <= 8
                })
                .max_by(|&a, &b| area(&lanes[a]).total_cmp(&area(&lanes[b])));
            let Some(i) = open else {
                break;
            };
            let inner = lanes.swap_remove(i);
            lanes.extend(lanes_of(&nodes[inner.2 as usize]));
        }
        let mut node = empty;
        for (l, &(min, max, child, count)) in lanes.iter().enumerate() {
            for axis in 0..3 {
                node.min[axis][l] = min[axis];
                node.max[axis][l] = max[axis];
            }
            node.count[l] = count;
            node.valid |= 1 << l;
            if count > 0 {
                node.child[l] = child;
            } else {
                let index = out.len();
                out.push(empty);
                node.child[l] = index as u32;
                work.push((child as usize, index));
            }
        }
        out[slot] = node;
    }
    out
}

/// The eight-wide tree of a [`Bvh`], and the AVX2 token its test runs with.
pub struct EightWide {
    nodes: Vec<Node8>,
    simd: V3,
}

impl EightWide {
    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the tree is empty (so is the four-wide one).
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
}

impl Bvh {
    /// The eight-wide tree, if this CPU has AVX2.
    pub fn eight_wide(&self) -> Option<EightWide> {
        let simd = V3::try_new()?;
        let nodes = if self.nodes.is_empty() {
            Vec::new()
        } else {
            widen(&self.nodes)
        };
        Some(EightWide { nodes, simd })
    }

    /// As [`Bvh::closest_interleaved`], over the eight-wide tree `e` of this BVH.
    pub fn closest_interleaved_eight(
        &self,
        e: &EightWide,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        counters.rays += ids.len() as u64;
        if e.is_empty() {
            out.fill(Hit::MISS);
            return;
        }
        let rays: Vec<Ray> = ids.iter().map(|&id| rays[id as usize]).collect();
        let (simd, nodes) = (e.simd, &e.nodes[..]);
        simd.vectorize(|| self.interleave_eight(simd, nodes, &rays, out, counters, at_once));
    }

    /// The slot loop of [`Bvh::in_turn`], over eight-wide steps. Kept apart: `in_turn` taking
    /// the step as a closure traced 0.98-1.03 times the four-wide tree 8 at once here,
    /// against 1.03-1.20 times for this copy, in two alternating runs (BENCHMARKS.md).
    #[inline(always)]
    fn interleave_eight(
        &self,
        simd: V3,
        e: &[Node8],
        rays: &[Ray],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        let mut slots: Vec<(usize, PreparedRay, Descent, Hit)> = Vec::new();
        let mut next = 0;
        while slots.len() < at_once.max(1) && next < rays.len() {
            let mut d = Descent::new();
            d.start(0);
            slots.push((next, PreparedRay::new(&rays[next]), d, unfound(&rays[next])));
            next += 1;
        }
        let mut active = vec![true; slots.len()];
        let mut live = slots.len();
        while live > 0 {
            for (slot, on) in slots.iter_mut().zip(active.iter_mut()) {
                if !*on {
                    continue;
                }
                let (k, pr, d, best) = slot;
                if self.step_eight(simd, e, pr, d, counters, best) {
                    continue;
                }
                out[*k] = reported(best);
                if let Some(r) = rays.get(next) {
                    d.start(0);
                    (*pr, *best) = (PreparedRay::new(r), unfound(r));
                    *k = next;
                    next += 1;
                } else {
                    *on = false;
                    live -= 1;
                }
            }
        }
    }

    /// [`Bvh::prefetch`] for the eight-wide tree: an inner node's four cache lines.
    #[inline(always)]
    fn prefetch_eight(&self, e: &[Node8], (child, count): (u32, u16)) {
        use mem_prefetch::prefetch_read_data;
        if count > 0 {
            self.prefetch((child, count));
        } else {
            let n = &e[child as usize];
            prefetch_read_data::<_, 3>(&n.min[0]);
            prefetch_read_data::<_, 3>(&n.min[2]);
            prefetch_read_data::<_, 3>(&n.max[1]);
            prefetch_read_data::<_, 3>(&n.child);
        }
    }

    /// The four-wide test's operations, lane by lane, in eight lanes.
    #[inline(always)]
    fn enter8(simd: V3, pr: &PreparedRay, n: &Node8, t_max: f32) -> (u32, [f32; 8]) {
        let avx = simd.avx;
        let load = |v: &[f32; 8]| -> __m256 { bytemuck::cast(*v) };
        let widen = avx._mm256_set1_ps(WIDEN);
        let mut t0 = avx._mm256_setzero_ps();
        let mut t1 = avx._mm256_set1_ps(t_max);
        let mut outside = avx._mm256_setzero_ps();
        for axis in 0..3 {
            let o = avx._mm256_set1_ps(pr.origin[axis].x);
            let (min, max) = (load(&n.min[axis]), load(&n.max[axis]));
            if pr.parallel[axis] {
                let below = avx._mm256_cmp_ps::<_CMP_LT_OQ>(o, min);
                let above = avx._mm256_cmp_ps::<_CMP_GT_OQ>(o, max);
                outside = avx._mm256_or_ps(outside, avx._mm256_or_ps(below, above));
                continue;
            }
            let inv = avx._mm256_set1_ps(pr.inv_dir[axis].x);
            let a = avx._mm256_mul_ps(avx._mm256_sub_ps(min, o), inv);
            let b = avx._mm256_mul_ps(avx._mm256_sub_ps(max, o), inv);
            let near = avx._mm256_min_ps(b, a);
            let far = avx._mm256_mul_ps(avx._mm256_max_ps(a, b), widen);
            t0 = avx._mm256_max_ps(near, t0);
            t1 = avx._mm256_min_ps(far, t1);
        }
        let entered = avx._mm256_andnot_ps(
            outside,
            avx._mm256_cmp_ps::<_CMP_LE_OQ>(t0, avx._mm256_mul_ps(t1, widen)),
        );
        let mask = avx._mm256_movemask_ps(entered) as u32 & n.valid;
        (mask, bytemuck::cast(t0))
    }

    /// [`Bvh::step`] over the eight-wide tree.
    #[inline(always)]
    fn step_eight(
        &self,
        simd: V3,
        e: &[Node8],
        pr: &PreparedRay,
        d: &mut Descent,
        counters: &mut TraceCounters,
        best: &mut Hit,
    ) -> bool {
        let (child, count) = d.current;
        if count > 0 {
            self.leaf(pr, (child, count), counters, |_, _| false, best);
        } else {
            let node = &e[child as usize];
            counters.node_fetches += 1;
            counters.node_tests += u64::from(node.valid.count_ones());
            let (mask, nears) = Self::enter8(simd, pr, node, best.t);
            if mask != 0 {
                let (order, n) = wide::lanes_by(mask, nears);
                for &lane in order[1..n].iter().rev() {
                    d.stack
                        .push((node.child[lane], node.count[lane], nears[lane]));
                }
                d.current = (node.child[order[0]], node.count[order[0]]);
                self.prefetch_eight(e, d.current);
                return true;
            }
        }
        loop {
            match d.stack.pop() {
                Some((next, count, near)) if near <= best.t * WIDEN => {
                    d.current = (next, count);
                    self.prefetch_eight(e, d.current);
                    return true;
                }
                Some(_) => {}
                None => return false,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{INTERLEAVE, hard_rays};
    use super::*;
    use crate::procedural::cornell_spheres;

    /// Three hundred thousand rays that stress exactness, one, three and eight at once:
    /// every closest hit over the eight-wide tree equals per-ray traversal's of the
    /// four-wide one; the tree has at most eight lanes per node and fewer nodes.
    #[test]
    fn eight_wide_traversal_gives_exactly_the_per_ray_hits() {
        let scene = cornell_spheres(5000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let Some(e) = bvh.eight_wide() else {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        };
        assert!(!e.is_empty() && e.len() < bvh.node_count());
        assert!(e.nodes.iter().all(|n| n.valid < 1 << 8 && n.valid != 0));
        let mut per_ray = TraceCounters::default();
        for (seed, at_once) in [(0u64, 1), (1, 3), (2, INTERLEAVE)] {
            let rays = hard_rays(&scene, 100_000, seed);
            let ids: Vec<u32> = (0..rays.len() as u32).collect();
            let mut hits = vec![Hit::MISS; rays.len()];
            let mut c = TraceCounters::default();
            bvh.closest_interleaved_eight(&e, &rays, &ids, &mut hits, &mut c, at_once);
            for (k, r) in rays.iter().enumerate() {
                assert_eq!(hits[k], bvh.closest(r, &mut per_ray), "seed {seed} ray {k}");
            }
            assert!(c.node_fetches < per_ray.node_fetches, "fewer node visits");
            per_ray = TraceCounters::default();
        }
    }
}
