//! Ray-stream traversal of one cluster (Wald et al. 2007, Tsakok 2009): the cluster's rays
//! descend the BVH together; at each node the rays still alive in the parent are tested
//! against the node's box and only the survivors go on, so each node is fetched at most once
//! per cluster however many of its rays visit it. Every ray keeps its own best hit and is
//! tested with the same conservative node test and watertight triangle test as per-ray
//! traversal, so the closest hit is exactly the per-ray one (tie rule included); only the
//! order of visits changes, which the exactness of the tests makes irrelevant.
//!
//! At a node each live ray is tested against the node's four child boxes at once (two rays
//! per instruction where the CPU has AVX2, `wide_avx.rs`), and each entered child gets the
//! list of its rays. By default the rays are tested a vector at a time instead (sixteen
//! with AVX-512, eight with AVX2), a ray in each lane, one child box at a time, and the
//! lists carry the rays' data (`stream/lanes.rs`). Children are visited nearer-first along
//! the cluster's mean direction.
//! The lists live in one arena: a stack entry names its child's list, and the lists of one
//! node's children are appended farthest first, after the node's own list. The entry popped
//! next is always the last list written, so a node's children's lists start at its own
//! list's end (everything beyond belongs to finished subtrees, and is overwritten).
//!
//! Two rules keep a stream from doing more work than per-ray traversal:
//! - Each list entry keeps the ray's entry distance into the child, and a ray whose best hit
//!   has since come nearer than that is dropped from the child unvisited, as per-ray
//!   traversal culls what it pops (on the 5 M-triangle benchmark scene's depth-1 rays this
//!   took node tests per ray from 65.1 to 59.4, against 57.8 per ray).
//! - A subtree reached by fewer than [`StreamScratch::solo_below`] rays is handed to per-ray
//!   traversal: below that the list bookkeeping costs more than the shared fetches save, and
//!   each ray visits the subtree nearest child first by its own entry distances. The
//!   subtree's nodes are then likely still in cache for the next ray.
//!
//! Per-ray descents wait on memory at every node, one miss after another. So the stream keeps
//! [`StreamScratch::interleave`] handed-over rays descending at once and advances them in
//! turn, one node each, which lets their misses overlap; a new hand-off waits for a free
//! slot, and the stream goes on meanwhile. Each descent prefetches the node it will visit
//! next, and the stream each child it pushes, so the fetches run while other work goes on.
//! Prefetches are hints: they change no result. A subtree handed over to a ray whose own
//! descent is still running elsewhere is left to that descent, to visit after the rest, so
//! that it is culled by the best hit found first, as per-ray traversal would cull it.
//!
//! The traversal is written over the tree ([`StreamTree`], over the descents' `Tree`), so
//! the eight-wide experiment (`eight.rs`) runs this same code with its own node test.

use std::ops::Range;

use glam::Vec3;
#[cfg(target_arch = "x86_64")]
use pulp::x86::{V3, V4};

#[cfg(target_arch = "x86_64")]
use super::wide_avx::{self, Node4x2};
use super::{
    Bvh, Descent, Node4, PreparedRay, Slices, TraceCounters, Tree, WIDEN, reported, step, unfound,
    wide,
};
use crate::ray::{Hit, Ray};

#[cfg(target_arch = "x86_64")]
mod lanes;

/// Buffers reused from cluster to cluster (one per thread).
pub struct StreamScratch {
    /// The cluster's rays, copied in cluster order.
    gathered: Vec<Ray>,
    prepared: Vec<PreparedRay>,
    best: Vec<Hit>,
    /// (ray, entry distance into the list's subtree) pairs.
    arena: Vec<(u32, f32)>,
    /// The entered-lane mask of each ray of the list being filtered.
    masks: Vec<u8>,
    /// The entry distances of each ray of the list being filtered, one per lane.
    nears: Nears,
    /// (child, leaf count, list start, list length)
    stack: Vec<(u32, u16, u32, u32)>,
    /// The per-ray descents of rays that left the stream, advanced in turn.
    descents: Vec<Descent>,
    /// The ray (index into `prepared` and `best`) of each descent, or `None` when it is free.
    slot_rays: Vec<Option<u32>>,
    /// The free descent slots, so that a hand-off finds one without scanning them all.
    free_slots: Vec<u32>,
    /// The descent slot of each ray of the stream while it descends, else [`NO_SLOT`].
    ray_slots: Vec<u32>,
    /// Below this many rays in a subtree the stream hands each of them to per-ray traversal.
    pub solo_below: usize,
    /// How many handed-over rays descend at once, one node each in turn, so that their
    /// cache misses overlap; 1 traces each to its end before the stream goes on.
    pub interleave: usize,
    /// Whether a subtree handed over to a ray whose descent is running is left to that
    /// descent (`join`; the default) or given a descent of its own; false is for the
    /// benchmark's and the tests' comparisons. Either way the results are the same bits.
    pub defer_to_descents: bool,
    /// Where the node tests go, added up over every stream this scratch traces (the
    /// benchmark reads them from a fresh scratch).
    pub tally: StreamTally,
    /// Whether the filter tests two rays per instruction where the CPU has AVX2 (the
    /// default) and does not test a ray per lane (`ray_lanes`); false keeps the portable
    /// test, for the benchmark's comparison. Either way the results are the same bits.
    pub pair_filter: bool,
    /// The eight-lane token, when this CPU has AVX2.
    #[cfg(target_arch = "x86_64")]
    simd: Option<V3>,
    /// Whether the stream tests a ray in each lane (`stream/lanes.rs`), sixteen rays per
    /// instruction where the CPU has AVX-512, eight where it has AVX2 (the default); false
    /// keeps the filters above. Either way the results are the same bits. On a Zen 5 sixteen
    /// lanes traced 1.06-1.09 times as fast as the two-ray filter on the 5 M-triangle
    /// benchmark scene's depth-1 rays, 1.07-1.25 times on the smaller scenes (`bench
    /// --rays-only`; BENCHMARKS.md).
    pub ray_lanes: bool,
    /// Whether the ray-per-lane stream (`ray_lanes`) tests the rays of a list that reaches
    /// a leaf a ray per lane as well, a triangle at a time (the default); false tests them
    /// one by one, four triangles at a time, as the other filters do, for the benchmark's
    /// comparison. Either way the results are the same bits. On a Zen 5 sixteen lanes
    /// traced 1.01-1.08 times as fast on the 5 M-triangle benchmark scene's depth-1 rays
    /// and 0.99-1.04 on its depth-2 rays, six rounds each: the leaf lists make a third of a
    /// stream's triangle tests but a small part of its time (`bench --rays-only`;
    /// BENCHMARKS.md).
    pub leaf_lanes: bool,
    /// The sixteen-lane token, when this CPU has AVX-512.
    #[cfg(target_arch = "x86_64")]
    simd16: Option<V4>,
    /// Each ray's shear constants and, in the bits of the fourth, its shear's axes
    /// (`lanes::axes_code`), for the leaf lists of `stream/lanes.rs`.
    #[cfg(target_arch = "x86_64")]
    shears: Vec<[f32; 4]>,
    /// The lists of `stream/lanes.rs`, column by column.
    #[cfg(target_arch = "x86_64")]
    columns: lanes::Columns,
}

/// Makes `v` at least `n` long, writing `fill` only into entries it adds. The stream's
/// buffers keep what earlier nodes wrote beyond the part in use; each filter writes every
/// mask of its list and each child list every entry it keeps, so that stale part is never
/// read. Zero-filling them at every node (`Vec::resize`) was 5 % of a stream's instructions
/// (`memset`, `clustrace bench cache-misses` and `cg_annotate`).
#[inline(always)]
fn at_least<T: Clone>(v: &mut Vec<T>, n: usize, fill: T) {
    if v.len() < n {
        v.resize(n, fill);
    }
}

/// The ray of arena entry `k` if it may still hit something in the entry's subtree: it
/// enters the subtree no farther than its best hit (with the node test's margin, as per-ray
/// traversal culls what it pops), which also rules out finished rays.
#[inline(always)]
fn live(arena: &[(u32, f32)], best: &[Hit], k: usize) -> Option<usize> {
    let (ray, near) = arena[k];
    let i = ray as usize;
    (near <= best[i].t * WIDEN).then_some(i)
}

/// The entry distances of the rays of the list being filtered: four per ray for the
/// four-wide tree, eight for the eight-wide one (`eight.rs`).
#[derive(Default)]
pub(super) struct Nears {
    pub(super) four: Vec<[f32; 4]>,
    #[cfg(target_arch = "x86_64")]
    pub(super) eight: Vec<[f32; 8]>,
}

/// What a stream needs of a tree besides what descents need.
pub(super) trait StreamTree<const N: usize>: Tree<N> {
    /// Lane by lane, the dot product of each child box's centre (times two) with `d`.
    fn centre_dot(node: &Self::Node, d: Vec3) -> [f32; N];
    /// [`StreamScratch::filter`] for this tree's nodes; by default
    /// [`StreamScratch::filter_each`].
    #[inline(always)]
    fn filter(
        &self,
        s: &mut StreamScratch,
        node: &Self::Node,
        list: Range<usize>,
        counters: &mut TraceCounters,
    ) -> u32 {
        s.filter_each(self, node, list, counters)
    }
    /// The entry distances the last filter wrote, and their buffer.
    fn nears(nears: &Nears) -> &[[f32; N]];
    fn nears_mut(nears: &mut Nears) -> &mut Vec<[f32; N]>;
}

impl StreamTree<4> for Slices<'_> {
    #[inline(always)]
    fn centre_dot(node: &Node4, d: Vec3) -> [f32; 4] {
        node.centre_dot(d).to_array()
    }

    #[inline(always)]
    fn filter(
        &self,
        s: &mut StreamScratch,
        node: &Node4,
        list: Range<usize>,
        counters: &mut TraceCounters,
    ) -> u32 {
        s.filter(self, node, list, counters)
    }

    #[inline(always)]
    fn nears(nears: &Nears) -> &[[f32; 4]] {
        &nears.four
    }

    #[inline(always)]
    fn nears_mut(nears: &mut Nears) -> &mut Vec<[f32; 4]> {
        &mut nears.four
    }
}

/// Node and triangle tests of stream traversal by where they are made. The rest of a
/// stream's tests (`TraceCounters::node_tests`, `tri_tests`) are made by the per-ray descents
/// of handed-over rays.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct StreamTally {
    /// Made while filtering a list of rays at a node fetched once for all of them.
    pub filter_node_tests: u64,
    /// Of those, made at nodes where the list's rays entered at most one child between
    /// them. Only these could a test of the whole cluster's bounding volume (box of origins,
    /// cone of directions) have replaced, as an entry-point search does: where rays part
    /// ways, each must still be tested to know which way it goes.
    pub unsplit_node_tests: u64,
    /// Leaves the stream reached with a list holding at least one live ray (the rest of a
    /// stream's leaves are reached by the descents of handed-over rays).
    pub leaf_lists: u64,
    /// The live rays of those lists, each tested against its leaf's triangles.
    pub leaf_rays: u64,
    /// Their triangle tests (the rest of `TraceCounters::tri_tests` are the descents').
    pub leaf_tri_tests: u64,
    /// Subtrees that the stream left to the running descent of a ray that entered them
    /// (`join`) instead of handing the ray a new descent there.
    pub deferred: u64,
}

/// The default [`StreamScratch::solo_below`]. On 1 M depth-1 rays of the 5 M-triangle
/// benchmark scene a threshold of 8 traced 1.41 times as fast as unsorted per-ray traversal
/// (median of three rounds), against 1.29 times for a stream that never hands over, and
/// thresholds up to 64 were within the noise of whole sets traced in turn (`bench
/// --solo-sweep`). Traced cluster by cluster in turn on a Zen 5 (`bench`'s paired passes),
/// with [`STREAM_INTERLEAVE`] descents at once, 12 was within 0.4 % of 8 on 5 M triangles at
/// depths 1 and 2, but 8 was 4 % faster on 10 k triangles and 1 % on 1 M and on the real
/// model, so 8 stays (BENCHMARKS.md, twenty-ninth session).
pub const SOLO_BELOW: usize = 8;

/// The number of rays per-ray traversal advances at once (`trace.rs`). Descents advanced in
/// turn overlap their cache misses, and since each descent prefetches its next node
/// (`Slices::prefetch`) more of them pay: on 1 M depth-1 rays of the 5 M-triangle benchmark
/// scene, one thread, per-ray traversal 8 at once traced 1.16-1.24 M rays/s in four runs
/// where 4 at once traced 0.76-1.10 (`bench --rays-only`, `--interleave-sweep`;
/// BENCHMARKS.md). On a Zen 5, alternated six times, 12 at once traced 1.89-2.19 M rays/s per
/// ray against 1.48-1.90 at 8. Swept again there on 5 M depth-1 and depth-2 rays, three
/// rounds each, per-ray traversal 24 at once traced 2.57-2.68 and 2.23-2.28 M rays/s against
/// 2.39-2.45 and 1.99-2.00 at 12 (32 was within 2 % of 24); on the 10 k scene and the Cornell
/// box neither moved. Before the prefetch, 4 was best: 1.16-1.27 times one by one.
pub const INTERLEAVE: usize = 24;

/// The default [`StreamScratch::interleave`]: fewer than per-ray traversal's [`INTERLEAVE`].
/// A stream's descents are short (about three node visits each) and start in subtrees its
/// filter has prefetched. Traced cluster by cluster in turn on a Zen 5 (`bench`'s paired
/// passes, hand-off below 12), 16 was 0.7 % faster than 12 and than 24 on 5 M depth-1 and
/// depth-2 rays, and 8 slower still; 24 was 0.6-1.2 % slower on the Cornell box, 1 M
/// triangles and the real model, as fast on 10 k. With 24 at once and hand-off below 8, the
/// former defaults, the 5 M streams took 1.7-3.3 % longer at depth 1 (BENCHMARKS.md,
/// twenty-ninth session).
pub const STREAM_INTERLEAVE: usize = 16;

/// The descent slot of a ray that has none running.
const NO_SLOT: u32 = u32::MAX;

/// The best distance of an occlusion ray that has found its hit: no subtree is live for it,
/// since entry distances are never negative.
const FINISHED: f32 = f32::NEG_INFINITY;

impl StreamScratch {
    /// The best hits of the last stream traced, in cluster order.
    pub(super) fn best(&self) -> &[Hit] {
        &self.best
    }

    /// [`live`] over this scratch's arena and best hits.
    #[inline(always)]
    fn live(&self, k: usize) -> Option<usize> {
        live(&self.arena, &self.best, k)
    }

    /// Filters the rays of arena entries `list` through `node`'s four child boxes: sets
    /// each entry's entered-lane mask and entry distances (`masks`, `nears`, by position in
    /// the list; zero for a ray no longer live) and returns the lanes entered by any.
    fn filter(
        &mut self,
        tree: &Slices,
        node: &Node4,
        list: Range<usize>,
        counters: &mut TraceCounters,
    ) -> u32 {
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = self.simd.filter(|_| self.pair_filter) {
            at_least(&mut self.masks, list.len(), 0);
            at_least(&mut self.nears.four, list.len(), [0.0; 4]);
            return simd.vectorize(|| self.filter_pairs(simd, node, list, counters));
        }
        self.filter_each(tree, node, list, counters)
    }

    /// Filters the rays of arena entries `list` through `tree`'s `node` one at a time, by
    /// the tree's node test: sets each entry's entered-lane mask and entry distances (by
    /// position in the list; zero for a ray no longer live) and returns the lanes entered by
    /// any.
    #[inline(always)]
    pub(super) fn filter_each<const N: usize, T: StreamTree<N>>(
        &mut self,
        tree: &T,
        node: &T::Node,
        list: Range<usize>,
        counters: &mut TraceCounters,
    ) -> u32 {
        let tests = u64::from(T::valid(node).count_ones());
        at_least(&mut self.masks, list.len(), 0);
        let nears = T::nears_mut(&mut self.nears);
        at_least(nears, list.len(), [0.0; N]);
        let mut entered = 0;
        for (j, k) in list.enumerate() {
            self.masks[j] = 0;
            if let Some(i) = live(&self.arena, &self.best, k) {
                counters.node_tests += tests;
                let (mask, near) = tree.enter(&self.prepared[i], node, self.best[i].t);
                self.masks[j] = mask as u8;
                nears[j] = near;
                entered |= mask;
            }
        }
        entered
    }

    /// The portable node test of ray `i`, written at list position `j`; its mask.
    #[inline(always)]
    fn enter(&mut self, j: usize, i: usize, node: &Node4) -> u32 {
        let (mask, near) = self.prepared[i].enter4(node, self.best[i].t);
        self.write(j, mask, near.to_array())
    }

    /// Writes a node test's mask and entry distances at list position `j`; the mask.
    #[inline(always)]
    fn write(&mut self, j: usize, mask: u32, near: [f32; 4]) -> u32 {
        self.masks[j] = mask as u8;
        self.nears.four[j] = near;
        mask
    }

    /// [`StreamScratch::filter`] with the live rays tested two at a time in eight lanes
    /// (`wide_avx.rs`): the same masks and distances, bit for bit.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn filter_pairs(
        &mut self,
        simd: V3,
        node: &Node4,
        list: Range<usize>,
        counters: &mut TraceCounters,
    ) -> u32 {
        let both = Node4x2::new(simd, node);
        let tests = u64::from(node.valid.count_ones());
        let mut entered = 0;
        // A live ray waiting for a second one: (list position, ray).
        let mut waiting = None;
        for (j, k) in list.enumerate() {
            let Some(i) = self.live(k) else {
                self.masks[j] = 0;
                continue;
            };
            counters.node_tests += tests;
            if !self.prepared[i].pairs() {
                entered |= self.enter(j, i, node);
                continue;
            }
            let Some((j0, i0)) = waiting.take() else {
                waiting = Some((j, i));
                continue;
            };
            let (first, second) = (&self.prepared[i0], &self.prepared[i]);
            let [a, b] = first.enter4_pair(second, simd, &both, self.best[i0].t, self.best[i].t);
            for (j, (mask, near)) in [(j0, a), (j, b)] {
                entered |= self.write(j, mask, near);
            }
        }
        if let Some((j, i)) = waiting {
            entered |= self.enter(j, i, node);
        }
        entered
    }
}

impl Default for StreamScratch {
    fn default() -> Self {
        StreamScratch {
            gathered: Vec::new(),
            prepared: Vec::new(),
            best: Vec::new(),
            arena: Vec::new(),
            masks: Vec::new(),
            nears: Nears::default(),
            stack: Vec::new(),
            descents: Vec::new(),
            slot_rays: Vec::new(),
            free_slots: Vec::new(),
            ray_slots: Vec::new(),
            solo_below: SOLO_BELOW,
            interleave: STREAM_INTERLEAVE,
            defer_to_descents: true,
            pair_filter: true,
            #[cfg(target_arch = "x86_64")]
            simd: wide_avx::token(),
            ray_lanes: true,
            leaf_lanes: true,
            #[cfg(target_arch = "x86_64")]
            simd16: lanes::token(),
            #[cfg(target_arch = "x86_64")]
            shears: Vec::new(),
            #[cfg(target_arch = "x86_64")]
            columns: lanes::Columns::default(),
            tally: StreamTally::default(),
        }
    }
}

/// The vector unit a stream with a ray per lane runs on.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum LaneUnit {
    Sixteen(V4),
    Eight(V3),
}

impl StreamScratch {
    /// The unit this scratch's streams test a ray per lane on: the widest the CPU has, or
    /// `None` where `ray_lanes` is off or the CPU has neither AVX-512 nor AVX2.
    #[cfg(target_arch = "x86_64")]
    fn lane_unit(&self) -> Option<LaneUnit> {
        if !self.ray_lanes {
            return None;
        }
        self.simd16
            .map(LaneUnit::Sixteen)
            .or(self.simd.map(LaneUnit::Eight))
    }

    /// How many rays this scratch's streams test per instruction, a ray per lane: 16 where
    /// the CPU has AVX-512, 8 where it has AVX2, 0 where `ray_lanes` is off or the CPU has
    /// neither.
    pub fn ray_lanes_width(&self) -> usize {
        #[cfg(target_arch = "x86_64")]
        match self.lane_unit() {
            Some(LaneUnit::Sixteen(_)) => return 16,
            Some(LaneUnit::Eight(_)) => return 8,
            None => {}
        }
        0
    }
}

impl Bvh {
    /// Closest hits of the rays `ids` (indices into `rays`), traced as one stream; `out[k]`
    /// receives the hit of `rays[ids[k]]`.
    pub fn closest_stream(
        &self,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        scratch: &mut StreamScratch,
    ) {
        self.stream(rays, ids, counters, scratch, false);
        for (o, b) in out.iter_mut().zip(&scratch.best) {
            *o = reported(b);
        }
    }

    /// Occlusion of the rays `ids`, traced as one stream; a ray leaves the stream at its
    /// first hit.
    pub fn occluded_stream(
        &self,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [bool],
        counters: &mut TraceCounters,
        scratch: &mut StreamScratch,
    ) {
        self.stream(rays, ids, counters, scratch, true);
        for (o, b) in out.iter_mut().zip(&scratch.best) {
            *o = b.is_hit();
        }
    }

    /// [`stream`] with the scratch's filter: a ray in each of sixteen lanes where the CPU has
    /// AVX-512 and the scratch asks for it, in each of eight where it has AVX2, else a ray's
    /// four boxes in the lanes of one test.
    fn stream(
        &self,
        rays: &[Ray],
        ids: &[u32],
        counters: &mut TraceCounters,
        s: &mut StreamScratch,
        any_hit: bool,
    ) {
        let tree = self.slices();
        #[cfg(target_arch = "x86_64")]
        match s.lane_unit() {
            Some(LaneUnit::Sixteen(simd)) => {
                return lanes::stream(simd, &tree, rays, ids, counters, s, any_hit);
            }
            Some(LaneUnit::Eight(simd)) => {
                return lanes::stream(simd, &tree, rays, ids, counters, s, any_hit);
            }
            None => {}
        }
        stream(&tree, rays, ids, counters, s, any_hit);
    }
}

/// Traces the rays `ids` of `rays` as one stream down `tree`, leaving each ray's best hit in
/// `s.best`; `any_hit` ends a ray at its first hit.
#[inline(always)]
pub(super) fn stream<const N: usize, T: StreamTree<N>>(
    tree: &T,
    rays: &[Ray],
    ids: &[u32],
    counters: &mut TraceCounters,
    s: &mut StreamScratch,
    any_hit: bool,
) {
    let Some(mean) = prepare(tree, rays, ids, counters, s) else {
        return;
    };
    let n = ids.len();
    let solo = s.solo_below;
    s.arena.extend((0..n as u32).map(|i| (i, 0.0)));
    s.stack.push((0, 0, 0, n as u32));
    while let Some((child, count, start, len)) = s.stack.pop() {
        let (start, len) = (start as usize, len as usize);
        if count > 0 {
            let mut any = false;
            for k in start..start + len {
                if let Some(i) = s.live(k) {
                    leaf(tree, s, counters, any_hit, (child, count), i);
                    any = true;
                }
            }
            s.tally.leaf_lists += u64::from(any);
            continue;
        }
        if len < solo {
            for k in start..start + len {
                if let Some(i) = s.live(k) {
                    hand_off(tree, s, counters, any_hit, child, s.arena[k].1, i);
                }
            }
            continue;
        }
        let node = tree.node(child);
        counters.node_fetches += 1;
        let tests_before = counters.node_tests;
        let entered = tree.filter(s, node, start..start + len, counters);
        unsplit(s, counters.node_tests - tests_before, entered);
        // Children's lists are appended farthest first along the cluster's mean
        // direction, so the nearest is on top of the stack and at the arena's end.
        let (lanes, m) = wide::lanes_by(entered, T::centre_dot(node, mean).map(|c| -c));
        let (children, counts) = T::lanes(node);
        // Each child's list is written without a branch per ray: every ray is written at
        // the list's end, which moves on only for a ray that entered the child (which
        // ray enters is close to a coin toss, so a branch would often be mispredicted).
        let end = start + len;
        at_least(&mut s.arena, end + m * len + 1, (0, 0.0));
        let (parent, lists) = s.arena.split_at_mut(end);
        let parent = &parent[start..];
        let mut pos = 0;
        for &lane in &lanes[..m] {
            let list_start = pos;
            for ((&(ray, _), mask), near) in parent.iter().zip(&s.masks).zip(T::nears(&s.nears)) {
                lists[pos] = (ray, near[lane]);
                pos += usize::from(mask >> lane & 1);
            }
            tree.prefetch((children[lane], counts[lane]));
            s.stack.push((
                children[lane],
                counts[lane],
                (end + list_start) as u32,
                (pos - list_start) as u32,
            ));
        }
    }
    advance(tree, s, counters, any_hit, false);
}

/// Starts a stream: copies the rays `ids` of `rays` in, prepares them, clears their best
/// hits and the lists, and frees every descent slot; the sum of the rays' directions, or
/// `None` when there is nothing to trace.
#[inline(always)]
fn prepare<const N: usize, T: StreamTree<N>>(
    tree: &T,
    rays: &[Ray],
    ids: &[u32],
    counters: &mut TraceCounters,
    s: &mut StreamScratch,
) -> Option<Vec3> {
    counters.rays += ids.len() as u64;
    s.prepared.clear();
    s.best.clear();
    s.arena.clear();
    s.stack.clear();
    let mut mean = Vec3::ZERO;
    // The cluster's rays are gathered first, in a loop of nothing but loads: gathered by
    // id from a large array, each is likely a cache miss, and only a short loop keeps
    // many of those misses in flight at once.
    s.gathered.clear();
    s.gathered.extend(ids.iter().map(|&id| rays[id as usize]));
    s.ray_slots.clear();
    s.ray_slots.resize(ids.len(), NO_SLOT);
    for r in &s.gathered {
        s.prepared.push(PreparedRay::new(r));
        s.best.push(unfound(r));
        mean += r.dir;
    }
    if tree.is_empty() || ids.is_empty() {
        return None;
    }
    let slots = s.interleave.max(1);
    s.slot_rays.clear();
    s.slot_rays.resize(slots, None);
    // Slot 0 is taken first.
    s.free_slots.clear();
    s.free_slots.extend((0..slots as u32).rev());
    s.descents
        .resize_with(slots.max(s.descents.len()), Descent::new);
    Some(mean)
}

/// Tests ray `i` against the leaf `(first slot, count)`; an occlusion ray that hits is
/// finished.
#[inline(always)]
fn leaf<const N: usize, T: StreamTree<N>>(
    tree: &T,
    s: &mut StreamScratch,
    counters: &mut TraceCounters,
    any_hit: bool,
    subtree: (u32, u16),
    i: usize,
) {
    s.tally.leaf_rays += 1;
    s.tally.leaf_tri_tests += u64::from(subtree.1);
    let best = &mut s.best[i];
    if tree
        .leaves()
        .leaf(&s.prepared[i], subtree, counters, |_, _| any_hit, best)
    {
        best.t = FINISHED;
    }
}

/// Leaves the subtree under inner node `child`, which ray `i` enters at `near`, to the
/// ray's descent if one is running; whether one was. That descent visits it after the
/// subtrees it already has, and culls it if the best hit they lead to is nearer, as per-ray
/// traversal would. Tested at once instead, the ray meets it with a best hit its descent
/// has not yet found: on the 5 M-triangle benchmark scene's depth-2 rays, 12 descents at
/// once made 67.8 node tests and 4.85 triangle tests per ray against 64.9 and 4.77 one at a
/// time; left to the descents, 65.6 and 4.78 (`bench --trace-once streams`). Left to them
/// too, the rays of a list long enough to filter made 69.3: they lose the shared fetches.
/// Leaves are tested at once: left to the descents as well, they changed the counts by less
/// than 0.2 %.
#[inline(always)]
fn join(s: &mut StreamScratch, child: u32, near: f32, i: usize) -> bool {
    let slot = s.ray_slots[i];
    if slot == NO_SLOT || !s.defer_to_descents {
        return false;
    }
    s.descents[slot as usize].defer((child, 0), near);
    s.tally.deferred += 1;
    true
}

/// Hands ray `i`, which enters the subtree under inner node `child` at `near`, to a
/// per-ray descent: to its own if it has one running ([`join`]), else to a new one in a
/// free slot once there is one (advancing the others until one ends).
#[inline(always)]
fn hand_off<const N: usize, T: StreamTree<N>>(
    tree: &T,
    s: &mut StreamScratch,
    counters: &mut TraceCounters,
    any_hit: bool,
    child: u32,
    near: f32,
    i: usize,
) {
    if join(s, child, near, i) {
        return;
    }
    let slot = match s.free_slots.pop() {
        Some(free) => free as usize,
        None => advance(tree, s, counters, any_hit, true),
    };
    s.descents[slot].start(child);
    s.slot_rays[slot] = Some(i as u32);
    s.ray_slots[i] = slot as u32;
    if s.slot_rays.len() == 1 {
        advance(tree, s, counters, any_hit, false);
    }
}

/// Adds a filter's `tests` to the tally, and to its unsplit part when the rays `entered`
/// at most one child between them.
#[inline(always)]
fn unsplit(s: &mut StreamScratch, tests: u64, entered: u32) {
    s.tally.filter_node_tests += tests;
    if entered.count_ones() <= 1 {
        s.tally.unsplit_node_tests += tests;
    }
}

/// Advances the handed-over descents in turn, one node or leaf each, until one ends
/// (`until_one`; a free slot is returned, taken from the free list) or until all have (0 is
/// returned). A ray may be in a descent while the stream, or another of its descents, tests
/// it elsewhere: each reads and improves the same best hit, and the exact tests make the
/// closest hit independent of that order.
#[inline(always)]
fn advance<const N: usize, T: StreamTree<N>>(
    tree: &T,
    s: &mut StreamScratch,
    counters: &mut TraceCounters,
    any_hit: bool,
    until_one: bool,
) -> usize {
    loop {
        let mut busy = false;
        for (slot, (ray, d)) in s.slot_rays.iter_mut().zip(&mut s.descents).enumerate() {
            let Some(i) = *ray else {
                continue;
            };
            let (i, best) = (i as usize, &mut s.best[i as usize]);
            if step(tree, &s.prepared[i], d, counters, |_, _| any_hit, best) {
                busy = true;
                continue;
            }
            if any_hit && best.is_hit() {
                best.t = FINISHED;
            }
            *ray = None;
            s.ray_slots[i] = NO_SLOT;
            s.free_slots.push(slot as u32);
        }
        if until_one && let Some(slot) = s.free_slots.pop() {
            return slot as usize;
        }
        if !busy {
            return 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::hard_rays;
    use super::*;
    use crate::procedural::cornell_spheres;

    /// A million and a quarter rays (five seeds of 250 k, one in eleven moving along only
    /// two axes), in clusters of 1 to 389 rays, with four hand-off thresholds, one to
    /// `INTERLEAVE` (24) descents at once (so with subtrees left to running descents) and
    /// every filter: closest hits and occlusion of the stream equal the per-ray ones.
    #[test]
    fn stream_traversal_gives_exactly_the_per_ray_hits() {
        let scene = cornell_spheres(5000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let mut scratch = StreamScratch::default();
        let (mut per_ray, mut streamed) = (TraceCounters::default(), TraceCounters::default());
        for seed in 0..5u64 {
            // A pure stream, the default hand-off, a late one, per-ray from the root and the
            // default again, with handed-over rays traced one by one or several at once.
            scratch.solo_below = [0, SOLO_BELOW, 64, usize::MAX, SOLO_BELOW][seed as usize];
            scratch.interleave = [1, INTERLEAVE, 1, 3, INTERLEAVE][seed as usize];
            // A ray per lane (sixteen where the CPU has AVX-512, then eight where it has
            // AVX2), two rays at once (AVX2) and one at a time.
            scratch.ray_lanes = seed < 2;
            #[cfg(target_arch = "x86_64")]
            if seed == 1 {
                scratch.simd16 = None;
            }
            scratch.pair_filter = seed != 2;
            let mut rays = hard_rays(&scene, 250_000, seed);
            for r in rays.iter_mut().step_by(11) {
                r.dir[(r.origin.x.to_bits() % 3) as usize] = 0.0;
                r.dir = r.dir.normalize();
            }
            rays.retain(|r| r.dir.is_finite());
            for (c, chunk) in (0..rays.len() as u32)
                .collect::<Vec<_>>()
                .chunks(1 + 97 * seed as usize)
                .enumerate()
            {
                let mut hits = vec![Hit::MISS; chunk.len()];
                bvh.closest_stream(&rays, chunk, &mut hits, &mut streamed, &mut scratch);
                let mut blocked = vec![false; chunk.len()];
                bvh.occluded_stream(&rays, chunk, &mut blocked, &mut streamed, &mut scratch);
                for (k, &id) in chunk.iter().enumerate() {
                    let r = &rays[id as usize];
                    let expected = bvh.closest(r, &mut per_ray);
                    assert_eq!(hits[k], expected, "seed {seed} cluster {c} ray {id}");
                    assert_eq!(
                        blocked[k],
                        bvh.occluded(r, &mut per_ray),
                        "seed {seed} cluster {c} ray {id}"
                    );
                }
            }
        }
        assert!(
            streamed.node_fetches < streamed.node_tests,
            "streams share node fetches"
        );
        assert!(
            scratch.tally.deferred > 0,
            "some subtrees were left to running descents"
        );
    }

    /// A stream that never hands over makes all its node tests filtering and all its
    /// triangle tests at the leaves its lists reach; one that hands over at the root makes
    /// none; in between each share lies strictly between, and the unsplit tests are a part
    /// of the filter's. Only a stream that hands over leaves subtrees to descents, and
    /// doing so makes fewer node and triangle tests than testing the rays there at once.
    #[test]
    fn the_tally_splits_node_and_triangle_tests_by_where_they_are_made() {
        let scene = cornell_spheres(2000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let rays = hard_rays(&scene, 4096, 7);
        let ids: Vec<u32> = (0..rays.len() as u32).collect();
        let mut hits = vec![Hit::MISS; ids.len()];
        let mut trace = |solo_below: usize, defer_to_descents: bool| {
            let mut scratch = StreamScratch {
                solo_below,
                defer_to_descents,
                ..StreamScratch::default()
            };
            let mut counters = TraceCounters::default();
            for chunk in ids.chunks(256) {
                bvh.closest_stream(
                    &rays,
                    chunk,
                    &mut hits[..chunk.len()],
                    &mut counters,
                    &mut scratch,
                );
            }
            (scratch.tally, counters)
        };
        let (pure, counters) = trace(0, true);
        assert_eq!(pure.filter_node_tests, counters.node_tests);
        assert_eq!(pure.leaf_tri_tests, counters.tri_tests);
        assert!(0 < pure.leaf_lists && pure.leaf_lists < pure.leaf_rays);
        let (per_ray, _) = trace(usize::MAX, true);
        assert_eq!(per_ray, StreamTally::default());
        let (handed, counters) = trace(SOLO_BELOW, true);
        let tests = counters.node_tests;
        assert!(0 < handed.filter_node_tests && handed.filter_node_tests < tests);
        assert!(
            0 < handed.unsplit_node_tests && handed.unsplit_node_tests < handed.filter_node_tests
        );
        assert!(0 < handed.leaf_tri_tests && handed.leaf_tri_tests < counters.tri_tests);
        assert!(handed.leaf_lists <= handed.leaf_rays && handed.leaf_rays < pure.leaf_rays);
        // Subtrees are left only to running descents, and cut the tests made.
        assert!(pure.deferred == 0 && handed.deferred > 0);
        let (at_once, tested_at_once) = trace(SOLO_BELOW, false);
        assert_eq!(at_once.deferred, 0);
        assert!(
            tests < tested_at_once.node_tests && counters.tri_tests < tested_at_once.tri_tests,
            "left to descents {tests} node tests, {} triangle tests; tested at once {}, {}",
            counters.tri_tests,
            tested_at_once.node_tests,
            tested_at_once.tri_tests
        );
    }
}
