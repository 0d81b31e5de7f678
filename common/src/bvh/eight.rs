//! Eight-wide nodes, measured by the benchmark against the four-wide tree; no render uses
//! them yet.
//!
//! The tree is made from the four-wide one by opening inner children into their parent
//! while it has room for all their lanes (largest surface area first), so it has the same
//! leaves and about half the nodes, and a ray visits about a third fewer. A node is tested
//! in the eight lanes of AVX2 with exactly the operations of the four-wide test
//! ([`PreparedRay::enter4`]) lane by lane, so each box gets the same conservative answer and
//! the closest hit is exactly the per-ray one (the module documentation of [`super`]).
//! Descents and streams are written once over the `Tree` trait (`mod.rs`, `stream.rs`);
//! over this tree the benchmark runs closest hits per ray (one ray or several at once) and
//! as streams, and the tests also occlusion as streams. Its node test and the whole
//! traversal around it run compiled for AVX2 ([`EightRun`]).

use std::arch::x86_64::{__m256, _CMP_GT_OQ, _CMP_LE_OQ, _CMP_LT_OQ};

use glam::Vec3;
use pulp::x86::V3;

use super::stream::{self, Nears, StreamScratch, StreamTree};
use super::wide::{Node4, PreparedRay, WIDEN};
use super::{Bvh, Slices, TraceCounters, Tree, interleaved, reported};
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
        self.run_eight(e, rays, ids, counters, Job::Interleaved { out, at_once });
    }

    /// As [`Bvh::closest_stream`], over the eight-wide tree `e` of this BVH.
    pub fn closest_stream_eight(
        &self,
        e: &EightWide,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        scratch: &mut StreamScratch,
    ) {
        let job = Job::Stream {
            scratch: &mut *scratch,
            any_hit: false,
        };
        self.run_eight(e, rays, ids, counters, job);
        for (o, b) in out.iter_mut().zip(scratch.best()) {
            *o = reported(b);
        }
    }

    /// As [`Bvh::occluded_stream`], over the eight-wide tree `e` of this BVH.
    pub fn occluded_stream_eight(
        &self,
        e: &EightWide,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [bool],
        counters: &mut TraceCounters,
        scratch: &mut StreamScratch,
    ) {
        let job = Job::Stream {
            scratch: &mut *scratch,
            any_hit: true,
        };
        self.run_eight(e, rays, ids, counters, job);
        for (o, b) in out.iter_mut().zip(scratch.best()) {
            *o = b.is_hit();
        }
    }

    /// Runs `job` over the eight-wide tree `e` of this BVH, compiled for AVX2.
    fn run_eight(
        &self,
        e: &EightWide,
        rays: &[Ray],
        ids: &[u32],
        counters: &mut TraceCounters,
        job: Job<'_>,
    ) {
        let tree = Eight {
            bvh: self.slices(),
            nodes: &e.nodes,
            simd: e.simd,
        };
        tree.simd.vectorize(EightRun {
            tree,
            rays,
            ids,
            counters,
            job,
        });
    }
}

/// A traversal of the eight-wide tree, as the function pulp's `vectorize` compiles for
/// AVX2. A closure would not do: its body is a function of its own, which the compiler may
/// leave uninlined and then compile without AVX2, making every intrinsic in it a call (the
/// streams traced a seventh as fast). `call` is always inlined.
struct EightRun<'a> {
    tree: Eight<'a>,
    rays: &'a [Ray],
    ids: &'a [u32],
    counters: &'a mut TraceCounters,
    job: Job<'a>,
}

/// What an [`EightRun`] traces.
enum Job<'a> {
    /// Closest hits, per ray, `at_once` at a time.
    Interleaved { out: &'a mut [Hit], at_once: usize },
    /// Closest hits or occlusion as one stream, into the scratch's best hits.
    Stream {
        scratch: &'a mut StreamScratch,
        any_hit: bool,
    },
}

impl pulp::NullaryFnOnce for EightRun<'_> {
    type Output = ();

    #[inline(always)]
    fn call(self) {
        let EightRun {
            tree,
            rays,
            ids,
            counters,
            job,
        } = self;
        match job {
            Job::Interleaved { out, at_once } => {
                interleaved(&tree, rays, ids, counters, at_once, false, |k, best| {
                    out[k] = reported(best);
                });
            }
            Job::Stream { scratch, any_hit } => {
                stream::stream(&tree, rays, ids, counters, scratch, any_hit);
            }
        }
    }
}

/// The eight-wide tree as traversal sees it: its nodes, the BVH whose leaves (triangles) it
/// shares, and the AVX2 token its test runs with.
#[derive(Clone, Copy)]
struct Eight<'a> {
    bvh: Slices<'a>,
    nodes: &'a [Node8],
    simd: V3,
}

impl Eight<'_> {
    /// [`Slices::prefetch`] for the eight-wide tree: an inner node's four cache lines.
    #[inline(always)]
    fn prefetch(&self, (child, count): (u32, u16)) {
        use mem_prefetch::prefetch_read_data;
        if count > 0 {
            self.bvh.prefetch((child, count));
        } else {
            let n = &self.nodes[child as usize];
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
}

impl Tree<8> for Eight<'_> {
    type Node = Node8;

    #[inline(always)]
    fn leaves(&self) -> Slices<'_> {
        self.bvh
    }

    #[inline(always)]
    fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    #[inline(always)]
    fn node(&self, index: u32) -> &Node8 {
        &self.nodes[index as usize]
    }

    #[inline(always)]
    fn lanes(node: &Node8) -> (&[u32; 8], &[u16; 8]) {
        (&node.child, &node.count)
    }

    #[inline(always)]
    fn valid(node: &Node8) -> u32 {
        node.valid
    }

    /// One ray per instruction, its eight lanes the node's eight boxes.
    #[inline(always)]
    fn enter(&self, pr: &PreparedRay, node: &Node8, t_max: f32) -> (u32, [f32; 8]) {
        Self::enter8(self.simd, pr, node, t_max)
    }

    #[inline(always)]
    fn prefetch(&self, subtree: (u32, u16)) {
        Eight::prefetch(self, subtree);
    }
}

impl StreamTree<8> for Eight<'_> {
    #[inline(always)]
    fn centre_dot(n: &Node8, d: Vec3) -> [f32; 8] {
        std::array::from_fn(|l| {
            (n.min[0][l] + n.max[0][l]) * d.x
                + (n.min[1][l] + n.max[1][l]) * d.y
                + (n.min[2][l] + n.max[2][l]) * d.z
        })
    }

    #[inline(always)]
    fn nears(nears: &Nears) -> &[[f32; 8]] {
        &nears.eight
    }

    #[inline(always)]
    fn nears_mut(nears: &mut Nears) -> &mut Vec<[f32; 8]> {
        &mut nears.eight
    }
}

#[cfg(test)]
mod tests {
    use super::super::{INTERLEAVE, SOLO_BELOW, hard_rays};
    use super::*;
    use crate::procedural::cornell_spheres;

    /// Three hundred thousand rays that stress exactness, one, three and `INTERLEAVE` (24)
    /// at once: every closest hit over the eight-wide tree equals per-ray traversal's of the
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

    /// Four hundred thousand rays (every 29th along an axis, so the test's exact branch for
    /// parallel axes runs too), in clusters of 1 to 292, with four hand-off thresholds and
    /// one to `INTERLEAVE` (24) descents at once: closest hits and occlusion of eight-wide
    /// streams equal per-ray traversal's of the four-wide tree.
    #[test]
    fn eight_wide_streams_give_exactly_the_per_ray_hits() {
        let scene = cornell_spheres(5000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let Some(e) = bvh.eight_wide() else {
            eprintln!("skipped: this CPU has no AVX2");
            return;
        };
        let mut scratch = StreamScratch::default();
        let (mut per_ray, mut streamed) = (TraceCounters::default(), TraceCounters::default());
        let mut axis_rays = 0;
        for seed in 0..4u64 {
            scratch.solo_below = [0, SOLO_BELOW, 64, usize::MAX][seed as usize];
            scratch.interleave = [1, INTERLEAVE, 1, 3][seed as usize];
            let mut rays = hard_rays(&scene, 100_000, seed);
            for r in rays.iter_mut().step_by(29) {
                let axis = r.dir.abs().max_position();
                let mut along = Vec3::ZERO;
                along[axis] = r.dir[axis].signum();
                r.dir = along;
                axis_rays += 1;
            }
            let ids: Vec<u32> = (0..rays.len() as u32).collect();
            for (c, chunk) in ids.chunks(1 + 97 * seed as usize).enumerate() {
                let mut hits = vec![Hit::MISS; chunk.len()];
                bvh.closest_stream_eight(&e, &rays, chunk, &mut hits, &mut streamed, &mut scratch);
                let mut blocked = vec![false; chunk.len()];
                bvh.occluded_stream_eight(
                    &e,
                    &rays,
                    chunk,
                    &mut blocked,
                    &mut streamed,
                    &mut scratch,
                );
                for (k, &id) in chunk.iter().enumerate() {
                    let r = &rays[id as usize];
                    let at = format!("seed {seed} cluster {c} ray {id}");
                    assert_eq!(hits[k], bvh.closest(r, &mut per_ray), "{at}");
                    assert_eq!(blocked[k], bvh.occluded(r, &mut per_ray), "{at}");
                }
            }
        }
        assert!(axis_rays > 10_000);
        assert!(
            streamed.node_fetches < streamed.node_tests,
            "streams share node fetches"
        );
    }
}
