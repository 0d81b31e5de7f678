//! The scene's bounding volume hierarchy: built by obvhs (PLOC BVH2 with reinsertion),
//! collapsed into four-wide nodes whose four child boxes are tested at once (`wide.rs`), and
//! traversed by our own code so that every backend shares one traversal, one node test and
//! one intersection routine, with counters.
//!
//! Exactness: the node test is conservative (the slab's far distance is widened by
//! `1 + 2·γ(3)` as in pbrt-v4) and never culls a node whose near distance equals the best hit,
//! and ties in `t` go to the smallest primitive id. Together with the watertight triangle
//! test this makes the closest hit independent of the tree's shape and of the order in which
//! nodes are visited, which is what lets clustered traversal reorder work freely.

use std::time::Duration;

use glam::{Vec3, Vec3A, Vec4};
use obvhs::{BvhBuildParams, triangle::Triangle};

#[cfg(target_arch = "x86_64")]
mod eight;
mod huge;
mod stream;
mod treelet;
mod wide;
#[cfg(target_arch = "x86_64")]
mod wide_avx;

#[cfg(target_arch = "x86_64")]
pub use eight::EightWide;
pub use stream::{INTERLEAVE, SOLO_BELOW, STREAM_INTERLEAVE, StreamScratch, StreamTally};
pub use treelet::{DeferredTally, Treelets};

use crate::ray::{Hit, Ray};
use huge::HugeSlice;
use wide::{Node4, PreparedRay, WIDEN};

/// Traversal work done, added up over any number of rays.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct TraceCounters {
    /// Rays traced.
    pub rays: u64,
    /// Child boxes tested (a four-wide node test counts one per child it holds).
    pub node_tests: u64,
    /// Ray/triangle tests, all the triangles of each leaf visited, since a leaf's triangles are
    /// tested at once (a shadow ray's leaf too, though its first hit ends the ray).
    pub tri_tests: u64,
    /// Four-wide BVH nodes fetched from memory: one per node visited in per-ray traversal,
    /// one per node and cluster in stream traversal (where one fetch serves all the
    /// cluster's rays).
    pub node_fetches: u64,
}

impl TraceCounters {
    /// Adds `other` into `self`.
    pub fn add(&mut self, other: &TraceCounters) {
        self.rays += other.rays;
        self.node_tests += other.node_tests;
        self.tri_tests += other.tri_tests;
        self.node_fetches += other.node_fetches;
    }
}

/// γ(3) of pbrt-v4: the bound on the relative error of three float operations.
const GAMMA3: f32 = 3.0 * f32::EPSILON * 0.5 / (1.0 - 3.0 * f32::EPSILON * 0.5);

/// A four-wide BVH over the scene's triangles, with the triangles stored by leaf, four to a
/// block.
pub struct Bvh {
    nodes: HugeSlice<Node4>,
    /// The leaves' triangles. A leaf lane of a node names its first slot (block · 4 +
    /// lane) and its triangle count; its triangles fill that many slots in order.
    blocks: HugeSlice<LeafTris>,
}

/// A [`Bvh`]'s nodes and leaf blocks as plain slices, taken once per traversal call, which
/// every traversal runs over. Reached through [`HugeSlice`] at each visit, they cost a
/// branch on where the array lives and a checked cast each time: 4 % of a stream's
/// instructions on the 5 M-triangle benchmark scene's depth-2 rays (callgrind, AVX2).
#[derive(Clone, Copy)]
pub(crate) struct Slices<'a> {
    nodes: &'a [Node4],
    blocks: &'a [LeafTris],
}

/// Four triangle slots, lane by lane, as the four-wide triangle test reads them
/// (`ShearedRay::intersect4`): per vertex and axis the four triangles' coordinates, and
/// beside them their indices in the scene, so that a hit needs no second fetch (a separate
/// array of indices cost a cache miss per hit found). A leaf's triangles are tested at once
/// where they share a block.
///
/// Leaves are packed in the order the nodes name them, each into the block being filled if
/// it fits there whole, else from the start of a new one. A leaf holds about two triangles,
/// so a block of its own per leaf took 60 % more memory (the nodes and triangles of the 1 M
/// benchmark scene: 117 against 73 MB); packed, those of the 5 M scene take 382 MB against
/// 363 MB one triangle at a time.
/// An unused slot repeats the block's first triangle and is never reported.
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(32))]
struct LeafTris {
    v: [[Vec4; 3]; 3],
    prim: [u32; 4],
}

/// An unused slot of a block being packed.
const UNUSED: u32 = u32::MAX;

impl LeafTris {
    /// The block of the triangles `slots` (indices into `tris`, the first used).
    fn new(tris: &[[Vec3; 3]], slots: &[u32]) -> Self {
        let prim: [u32; 4] = std::array::from_fn(|lane| match slots[lane] {
            UNUSED => slots[0],
            p => p,
        });
        LeafTris {
            v: crate::intersect::by_lane(prim.map(|p| tris[p as usize])),
            prim,
        }
    }
}

/// Triangle slots per block.
const BLOCK: usize = 4;

/// The blocks that hold the slots `first..first + count` of a leaf.
#[inline(always)]
fn blocks_of(first: usize, count: u16) -> std::ops::Range<usize> {
    first / BLOCK..(first + usize::from(count)).div_ceil(BLOCK)
}

/// The traversal stack: (child, leaf count, entry distance) triples, on the machine stack up
/// to 128 deep, spilling to the heap only for deeper trees. Entries spill only while the
/// fixed part is full, so the spill is empty whenever the fixed part has room: the common
/// cases test the fixed part's length alone.
pub(crate) struct NodeStack {
    small: [(u32, u16, f32); 128],
    len: usize,
    spill: Vec<(u32, u16, f32)>,
}

impl NodeStack {
    pub(crate) fn new() -> Self {
        NodeStack {
            small: [(0, 0, 0.0); 128],
            len: 0,
            spill: Vec::new(),
        }
    }

    #[inline(always)]
    fn push(&mut self, entry: (u32, u16, f32)) {
        if self.len < self.small.len() {
            self.small[self.len] = entry;
            self.len += 1;
        } else {
            self.spill.push(entry);
        }
    }

    /// Pushes the first `count` of `entries` (`count` at most three), in order. While the
    /// fixed part has room it writes all three and counts only `count`, so that no branch
    /// depends on `count`. Each field is written on its own: copied as whole entries, they were
    /// first stored field by field into a temporary and loaded back in wider pieces, loads
    /// the CPU cannot forward from those stores, so each waited for them.
    #[inline(always)]
    fn push_first(&mut self, entries: [(u32, u16, f32); 3], count: usize) {
        debug_assert!(count <= 3);
        if self.len + 3 <= self.small.len() {
            let top = &mut self.small[self.len..self.len + 3];
            for k in 0..3 {
                let (child, count, near) = entries[k];
                top[k].0 = child;
                top[k].1 = count;
                top[k].2 = near;
            }
            self.len += count;
        } else {
            entries[..count].iter().for_each(|&e| self.push(e));
        }
    }

    /// Puts `entry` under every entry, so that it is popped last; on top while the fixed
    /// part is full (the spill is above it, and a deeper stack is rare).
    #[inline(always)]
    fn push_under(&mut self, entry: (u32, u16, f32)) {
        if self.len == self.small.len() {
            return self.push(entry);
        }
        self.small.copy_within(0..self.len, 1);
        self.small[0] = entry;
        self.len += 1;
    }

    fn clear(&mut self) {
        self.len = 0;
        self.spill.clear();
    }

    #[inline(always)]
    fn pop(&mut self) -> Option<(u32, u16, f32)> {
        if self.len == self.small.len()
            && let Some(e) = self.spill.pop()
        {
            return Some(e);
        }
        if self.len == 0 {
            return None;
        }
        self.len -= 1;
        Some(self.small[self.len])
    }
}

/// obvhs' medium build with leaves of at most 4 triangles and a traversal cost of 1 (one
/// four-wide node test against one watertight triangle test): on the 1 M-triangle benchmark
/// scene 0.83 against 0.67–0.77 Mrays/s for obvhs' default of 8 and 3 (BENCHMARKS.md).
fn leaf_params() -> BvhBuildParams {
    BvhBuildParams {
        max_prims_per_leaf: 4,
        collapse_traversal_cost: 1.0,
        ..BvhBuildParams::medium_build()
    }
}

/// A traversal's best hit before it starts: nothing found, and nothing accepted beyond the
/// ray's `t_max`.
#[inline(always)]
pub(crate) fn unfound(ray: &Ray) -> Hit {
    Hit {
        t: ray.t_max,
        ..Hit::MISS
    }
}

/// The hit a traversal reports from its best: [`Hit::MISS`] (its `t` infinite, not the
/// ray's `t_max`) when it found nothing.
#[inline(always)]
pub(crate) fn reported(best: &Hit) -> Hit {
    if best.is_hit() { *best } else { Hit::MISS }
}

impl Bvh {
    /// Builds the BVH of `tris` (triangle `i` is primitive `i`).
    pub fn build(tris: &[[Vec3; 3]]) -> Bvh {
        if tris.is_empty() {
            return Bvh {
                nodes: HugeSlice::new(Vec::new()),
                blocks: HugeSlice::new(Vec::new()),
            };
        }
        let obvhs_tris: Vec<Triangle> = tris
            .iter()
            .map(|t| Triangle {
                v0: Vec3A::from(t[0]),
                v1: Vec3A::from(t[1]),
                v2: Vec3A::from(t[2]),
            })
            .collect();
        let bvh2 = obvhs::bvh2::builder::build_bvh2_from_tris(
            &obvhs_tris,
            leaf_params(),
            &mut Duration::default(),
        );
        let mut nodes = wide::collapse(&bvh2.nodes);
        // Each leaf lane is pointed at its slots, packed in the order the nodes name them.
        let mut slots = Vec::new();
        for node in &mut nodes {
            for lane in 0..4 {
                let count = usize::from(node.count[lane]);
                if node.valid >> lane & 1 == 0 || count == 0 {
                    continue;
                }
                if slots.len() % BLOCK + count > BLOCK {
                    slots.resize(slots.len().next_multiple_of(BLOCK), UNUSED);
                }
                let first = node.child[lane] as usize;
                node.child[lane] = u32::try_from(slots.len()).expect("fewer than 2^32 triangles");
                slots.extend_from_slice(&bvh2.primitive_indices[first..first + count]);
            }
        }
        slots.resize(slots.len().next_multiple_of(BLOCK), UNUSED);
        let blocks = slots
            .chunks(BLOCK)
            .map(|b| LeafTris::new(tris, b))
            .collect();
        Bvh {
            nodes: HugeSlice::new(nodes),
            blocks: HugeSlice::new(blocks),
        }
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Bytes held by the nodes and the leaves' triangles.
    pub fn memory_bytes(&self) -> usize {
        self.nodes.len() * size_of::<Node4>() + self.blocks.len() * size_of::<LeafTris>()
    }

    /// The closest hit of `ray` in `(0, ray.t_max]`, ties going to the smallest primitive id.
    pub fn closest(&self, ray: &Ray, counters: &mut TraceCounters) -> Hit {
        let mut best = unfound(ray);
        self.traverse(ray, counters, |_, _| false, &mut best);
        reported(&best)
    }

    /// Whether anything lies on `ray` in `(0, ray.t_max]`; stops at the first hit found.
    pub fn occluded(&self, ray: &Ray, counters: &mut TraceCounters) -> bool {
        let mut best = unfound(ray);
        self.traverse(ray, counters, |_, _| true, &mut best);
        best.is_hit()
    }

    /// Closest hits of the rays `ids` (indices into `rays`; `out[k]` receives the hit of
    /// `rays[ids[k]]`), each traced alone from the root as by [`Bvh::closest`] but `at_once`
    /// of them at a time, one node each in turn, so that their cache misses overlap: the
    /// memory-level parallelism of the streams' hand-off, without any sharing.
    pub fn closest_interleaved(
        &self,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        let tree = self.slices();
        interleaved(&tree, rays, ids, counters, at_once, false, |k, best| {
            out[k] = reported(best);
        });
    }

    /// Occlusion of the rays `ids`, as [`Bvh::occluded`] but `at_once` of them at a time (see
    /// [`Bvh::closest_interleaved`]).
    pub fn occluded_interleaved(
        &self,
        rays: &[Ray],
        ids: &[u32],
        out: &mut [bool],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        let tree = self.slices();
        interleaved(&tree, rays, ids, counters, at_once, true, |k, best| {
            out[k] = best.is_hit();
        });
    }

    /// Depth-first traversal, nearest child first; `stop(best, prim)` ends it after a hit.
    #[inline(always)]
    fn traverse(
        &self,
        ray: &Ray,
        counters: &mut TraceCounters,
        stop: impl Fn(&Hit, u32) -> bool,
        best: &mut Hit,
    ) {
        counters.rays += 1;
        if self.nodes.is_empty() {
            return;
        }
        // The root is inner node 0.
        let mut d = Descent::new();
        d.start(0);
        let (tree, pr) = (self.slices(), PreparedRay::new(ray));
        while step(&tree, &pr, &mut d, counters, &stop, best) {}
    }

    /// The nodes and leaf blocks as plain slices.
    #[inline(always)]
    pub(crate) fn slices(&self) -> Slices<'_> {
        Slices {
            nodes: &self.nodes,
            blocks: &self.blocks,
        }
    }
}

impl Slices<'_> {
    /// Tests `pr` against the leaf `(first slot, triangle count)`, improving `best` (ties
    /// to the smallest primitive id); true as soon as `stop(best, prim)` ends the traversal
    /// after a hit. Every traversal tests its leaves through this.
    ///
    /// The leaf's triangles in a block are tested at once against the best distance on
    /// entry, then taken in order as testing them one by one would: a hit counts only if it
    /// is still no farther than the best, which an earlier triangle may have improved.
    #[inline(always)]
    fn leaf(
        &self,
        pr: &PreparedRay,
        (first, count): (u32, u16),
        counters: &mut TraceCounters,
        stop: impl Fn(&Hit, u32) -> bool,
        best: &mut Hit,
    ) -> bool {
        let (first, end) = (first as usize, first as usize + usize::from(count));
        counters.tri_tests += u64::from(count);
        let blocks = blocks_of(first, count);
        for (b, block) in blocks.clone().zip(&self.blocks[blocks]) {
            // The leaf's slots in this block: lanes `lo..hi`.
            let (lo, hi) = (
                first.saturating_sub(b * BLOCK),
                (end - b * BLOCK).min(BLOCK),
            );
            let valid = (1u32 << hi) - (1u32 << lo);
            let (mut hits, t, b1, b2) = pr.sheared.intersect4(&block.v, valid, best.t);
            // Arrays, not `Vec4`s: glam indexes a `Vec4` through a jump table on the lane,
            // an indirect branch per hit that the lane's variety makes hard to predict.
            let (t, b1, b2) = (t.to_array(), b1.to_array(), b2.to_array());
            while hits != 0 {
                let lane = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                let (t, prim) = (t[lane], block.prim[lane]);
                if best.yields_to(t, prim) {
                    *best = Hit {
                        t,
                        prim,
                        u: b1[lane],
                        v: b2[lane],
                    };
                    if stop(best, prim) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Asks for the subtree `(child, leaf count)` ahead of its visit: an inner node's two
    /// cache lines, or a leaf's blocks. Only a hint to the memory system (`prefetcht0` on
    /// x86_64): it changes no result, but a descent advanced among others (see
    /// [`Bvh::closest_interleaved`]) then finds its next node arrived instead of waiting
    /// for it, and the wait does not hold back the instructions behind it as a load would.
    #[inline(always)]
    fn prefetch(&self, (child, count): (u32, u16)) {
        use mem_prefetch::prefetch_read_data;
        let first = child as usize;
        if count > 0 {
            // A block's 160 bytes: addresses 64 bytes apart from its start, and its end, touch
            // every cache line it spans.
            for block in &self.blocks[blocks_of(first, count)] {
                prefetch_read_data::<_, 3>(&block.v[0][0]);
                prefetch_read_data::<_, 3>(&block.v[1][1]);
                prefetch_read_data::<_, 3>(&block.v[2][2]);
                prefetch_read_data::<_, 3>(&block.prim[3]);
            }
        } else {
            let node = &self.nodes[first];
            prefetch_read_data::<_, 3>(&node.min);
            prefetch_read_data::<_, 3>(&node.child);
        }
    }
}

/// What traversal needs of a tree whose nodes have `N` lanes: the four-wide tree of a
/// [`Bvh`], or its eight-wide copy (`eight.rs`). Both name the BVH's leaves. Descents
/// ([`step`], [`in_turn`], [`interleaved`]) and streams (`stream.rs`) are written once, over
/// this.
trait Tree<const N: usize>: Sized {
    type Node;
    /// The BVH arrays whose leaves (triangles) the tree's leaf lanes name.
    fn leaves(&self) -> Slices<'_>;
    fn is_empty(&self) -> bool;
    /// Inner node `index` (the root is 0).
    fn node(&self, index: u32) -> &Self::Node;
    /// A node's children and leaf counts, by lane.
    fn lanes(node: &Self::Node) -> (&[u32; N], &[u16; N]);
    /// Bit `i` set when lane `i` of `node` holds a child.
    fn valid(node: &Self::Node) -> u32;
    /// The node test: which of `node`'s children `pr` enters within `[0, t_max]` (bit per
    /// lane), and each lane's entry distance.
    fn enter(&self, pr: &PreparedRay, node: &Self::Node, t_max: f32) -> (u32, [f32; N]);
    /// Asks for the subtree `(child, leaf count)` ahead of its visit ([`Slices::prefetch`]).
    fn prefetch(&self, subtree: (u32, u16));
}

impl Tree<4> for Slices<'_> {
    type Node = Node4;

    #[inline(always)]
    fn leaves(&self) -> Slices<'_> {
        *self
    }

    #[inline(always)]
    fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    #[inline(always)]
    fn node(&self, index: u32) -> &Node4 {
        &self.nodes[index as usize]
    }

    #[inline(always)]
    fn lanes(node: &Node4) -> (&[u32; 4], &[u16; 4]) {
        (&node.child, &node.count)
    }

    #[inline(always)]
    fn valid(node: &Node4) -> u32 {
        node.valid
    }

    #[inline(always)]
    fn enter(&self, pr: &PreparedRay, node: &Node4, t_max: f32) -> (u32, [f32; 4]) {
        let (mask, near) = pr.enter4(node, t_max);
        (mask, near.to_array())
    }

    #[inline(always)]
    fn prefetch(&self, subtree: (u32, u16)) {
        Slices::prefetch(self, subtree);
    }
}

/// Advances the depth-first descent `d` of `tree` (nearest child first, improving `best`)
/// by one node or leaf; false once it is done, or when `stop(best, prim)` ends it after a
/// hit. Ray-stream traversal hands its rays to such descents once few of them share a
/// subtree, and advances several at once (see `stream.rs`).
#[inline(always)]
fn step<const N: usize, T: Tree<N>>(
    tree: &T,
    pr: &PreparedRay,
    d: &mut Descent,
    counters: &mut TraceCounters,
    stop: impl Fn(&Hit, u32) -> bool,
    best: &mut Hit,
) -> bool {
    let (child, count) = d.current;
    if count > 0 {
        if tree.leaves().leaf(pr, (child, count), counters, stop, best) {
            return false;
        }
    } else {
        let node = tree.node(child);
        counters.node_fetches += 1;
        counters.node_tests += u64::from(T::valid(node).count_ones());
        let (mask, nears) = tree.enter(pr, node, best.t);
        if mask != 0 {
            let (children, counts) = T::lanes(node);
            if let Ok(nears4) = <[f32; 4]>::try_from(&nears[..]) {
                // Four lanes: pushed farthest first without a branch on the order.
                let (far, n) = wide::far_to_near4(mask, nears4);
                let entry = |lane: usize| (children[lane], counts[lane], nears[lane]);
                d.stack
                    .push_first([entry(far[0]), entry(far[1]), entry(far[2])], n - 1);
                d.current = (children[far[n - 1]], counts[far[n - 1]]);
                tree.prefetch(d.current);
                return true;
            }
            let (order, n) = wide::lanes_by(mask, nears);
            for &lane in order[1..n].iter().rev() {
                d.stack.push((children[lane], counts[lane], nears[lane]));
            }
            d.current = (children[order[0]], counts[order[0]]);
            tree.prefetch(d.current);
            return true;
        }
    }
    // Pop the next subtree that can still hold a hit no farther than the best one.
    loop {
        match d.stack.pop() {
            // The same error margin as the node test: a near distance computed a few ulps
            // too far must not cull a hit at the best distance.
            Some((next, count, near)) if near <= best.t * WIDEN => {
                d.current = (next, count);
                tree.prefetch(d.current);
                return true;
            }
            Some(_) => {}
            None => return false,
        }
    }
}

/// Traces the rays `ids` of `rays` down `tree` `at_once` at a time, calling `done(k, best)`
/// as the ray of `ids[k]` ends; `any_hit` ends a ray at its first hit.
#[inline(always)]
fn interleaved<const N: usize, T: Tree<N>, F: FnMut(usize, &Hit)>(
    tree: &T,
    rays: &[Ray],
    ids: &[u32],
    counters: &mut TraceCounters,
    at_once: usize,
    any_hit: bool,
    mut done: F,
) {
    counters.rays += ids.len() as u64;
    if tree.is_empty() {
        (0..ids.len()).for_each(|k| done(k, &Hit::MISS));
        return;
    }
    // Gathered first, as a stream gathers its rays (see `stream.rs`).
    let rays: Vec<Ray> = ids.iter().map(|&id| rays[id as usize]).collect();
    // Ray k's descent restarts at the root, with its prepared ray and no hit yet.
    let begin = |_: &mut F, k: usize, d: &mut Descent| {
        let r = rays.get(k)?;
        d.start(0);
        Some((PreparedRay::new(r), unfound(r)))
    };
    let finish = |done: &mut F, k: usize, best: &Hit| done(k, best);
    in_turn(tree, at_once, counters, any_hit, &mut done, begin, finish);
}

/// Runs descents 0, 1, 2, ... of `tree`, `at_once` of them advanced in turn one node each,
/// so that their cache misses overlap. `begin(state, k, d)` starts the k-th in `d` and gives
/// its prepared ray and best hit so far, or `None` when there is no k-th;
/// `finish(state, k, best)` takes its best hit when it ends. Slots are refilled in place,
/// since a descent holds its whole stack.
#[inline(always)]
fn in_turn<const N: usize, T: Tree<N>, S>(
    tree: &T,
    at_once: usize,
    counters: &mut TraceCounters,
    any_hit: bool,
    state: &mut S,
    begin: impl Fn(&mut S, usize, &mut Descent) -> Option<(PreparedRay, Hit)>,
    mut finish: impl FnMut(&mut S, usize, &Hit),
) {
    let mut slots: Vec<(usize, PreparedRay, Descent, Hit)> = Vec::new();
    while slots.len() < at_once.max(1) {
        let (k, mut d) = (slots.len(), Descent::new());
        let Some((pr, best)) = begin(state, k, &mut d) else {
            break;
        };
        slots.push((k, pr, d, best));
    }
    let mut next = slots.len();
    let mut live = slots.len();
    let mut active = vec![true; slots.len()];
    while live > 0 {
        for (slot, on) in slots.iter_mut().zip(active.iter_mut()) {
            if !*on {
                continue;
            }
            let (k, pr, d, best) = slot;
            if step(tree, pr, d, counters, |_, _| any_hit, best) {
                continue;
            }
            finish(state, *k, best);
            if let Some(started) = begin(state, next, d) {
                (*pr, *best) = started;
                *k = next;
                next += 1;
            } else {
                *on = false;
                live -= 1;
            }
        }
    }
}

/// One ray's depth-first descent in progress: the subtree to visit next and the stack of
/// those left for later.
pub(crate) struct Descent {
    /// (child, leaf count) of the next visit.
    current: (u32, u16),
    stack: NodeStack,
}

impl Descent {
    pub(crate) fn new() -> Self {
        Descent {
            current: (0, 0),
            stack: NodeStack::new(),
        }
    }

    /// Starts a descent of the subtree under inner node `root`.
    pub(crate) fn start(&mut self, root: u32) {
        self.stack.clear();
        self.current = (root, 0);
    }

    /// Gives this descent the subtree `(child, leaf count)`, entered at distance `near`, to
    /// visit after every subtree it has already (so with the best hit they lead to; next
    /// instead in the rare case its stack is past the fixed part), culled as they are when
    /// its turn comes.
    #[inline(always)]
    pub(crate) fn defer(&mut self, subtree: (u32, u16), near: f32) {
        self.stack.push_under((subtree.0, subtree.1, near));
    }
}

/// Rays that stress exactness (for the tests of every traversal): through vertices, through
/// edge midpoints, random, some with finite t_max, in clusters of varied coherence.
#[cfg(test)]
pub(crate) fn hard_rays(scene: &crate::scene::Scene, n: u32, seed: u64) -> Vec<Ray> {
    (0..n)
        .filter_map(|i| {
            let k = crate::rng::PathKey::new(seed, i, 0);
            // Origins in small groups so that clusters are somewhat coherent.
            let g = crate::rng::PathKey::new(seed, i / 16, 1);
            let origin = Vec3::new(
                g.uniform(0, 0) * 1.8 - 0.9,
                g.uniform(0, 1) * 1.8 + 0.1,
                g.uniform(0, 2) * 1.8 - 0.9,
            ) + Vec3::new(k.uniform(0, 0), k.uniform(0, 1), k.uniform(0, 2)) * 0.01;
            let tri = scene.positions[(k.uniform(0, 3) * scene.triangle_count() as f32) as usize];
            let target = match i % 3 {
                0 => tri[0],
                1 => (tri[1] + tri[2]) * 0.5,
                _ => Vec3::new(k.uniform(0, 4), k.uniform(0, 5), k.uniform(0, 6)) * 2.0 - Vec3::ONE,
            };
            let dir = (target - origin).normalize();
            let t_max = if i % 7 == 0 {
                (target - origin).length()
            } else {
                f32::INFINITY
            };
            dir.is_finite().then_some(Ray { origin, dir, t_max })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intersect::ShearedRay;
    use crate::procedural::cornell_spheres;
    use crate::ray::NO_HIT;

    /// The closest hit by testing every triangle, with the same tie rule.
    fn brute_force(tris: &[[Vec3; 3]], ray: &Ray) -> Hit {
        let sheared = ShearedRay::new(ray);
        let mut best = Hit {
            t: ray.t_max,
            ..Hit::MISS
        };
        for (i, [a, b, c]) in tris.iter().enumerate() {
            if let Some((t, u, v)) = sheared.intersect(*a, *b, *c, best.t)
                && (t < best.t || (i as u32) < best.prim)
            {
                best = Hit {
                    t,
                    prim: i as u32,
                    u,
                    v,
                };
            }
        }
        if best.prim == NO_HIT { Hit::MISS } else { best }
    }

    #[test]
    fn traversal_finds_exactly_the_brute_force_hit_including_edges_and_vertices() {
        let scene = cornell_spheres(3000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let mut counters = TraceCounters::default();
        // A third of the rays aim exactly at a vertex, a third at an edge midpoint.
        let rays = hard_rays(&scene, 20_000, 4);
        let mut expects = Vec::new();
        for (i, ray) in rays.iter().enumerate() {
            let expected = brute_force(&scene.positions, ray);
            assert_eq!(bvh.closest(ray, &mut counters), expected, "ray {i}");
            assert_eq!(
                bvh.occluded(ray, &mut counters),
                expected.is_hit(),
                "ray {i}"
            );
            expects.push(expected);
        }
        assert!(counters.node_tests > 0 && counters.tri_tests > 0);
        let ids: Vec<u32> = (0..rays.len() as u32).collect();
        for at_once in [1, 3, 4, INTERLEAVE] {
            let mut hits = vec![Hit::MISS; rays.len()];
            bvh.closest_interleaved(&rays, &ids, &mut hits, &mut counters, at_once);
            assert!(hits == expects, "{at_once} at once");
            let mut blocked = vec![false; rays.len()];
            bvh.occluded_interleaved(&rays, &ids, &mut blocked, &mut counters, at_once);
            let expected: Vec<bool> = expects.iter().map(Hit::is_hit).collect();
            assert!(blocked == expected, "{at_once} at once, occlusion");
        }
    }

    /// Every leaf a run of slots can be (any first slot, any count, within one block or
    /// across blocks), its triangles at three depths so that hits tie and later slots hold
    /// smaller primitive ids: the leaf test finds what testing its triangles one by one in
    /// slot order finds, and with early exit ends exactly when that finds a hit.
    #[test]
    fn a_leaf_is_tested_in_whichever_slots_it_holds() {
        let tris: Vec<[Vec3; 3]> = (0..12)
            .map(|j| {
                let (x, z) = ((j % 4) as f32 * 0.25 - 1.0, -((j % 3) as f32));
                [
                    Vec3::new(x, -1.0, z),
                    Vec3::new(x + 1.5, -1.0, z),
                    Vec3::new(x, 1.0, z),
                ]
            })
            .collect();
        let slots: Vec<u32> = (0..12).rev().collect();
        let bvh = Bvh {
            nodes: HugeSlice::new(Vec::new()),
            blocks: HugeSlice::new(
                slots
                    .chunks(BLOCK)
                    .map(|b| LeafTris::new(&tris, b))
                    .collect(),
            ),
        };
        let leaves = bvh.slices();
        let mut counters = TraceCounters::default();
        let (mut found, mut tests) = (0, 0);
        for first in 0..12 {
            for count in 1..=12 - first {
                for i in 0..16u32 {
                    let k = crate::rng::PathKey::new(41, i, 0);
                    let ray = Ray {
                        origin: Vec3::new(k.uniform(0, 0) * 2.0 - 1.0, k.uniform(0, 1) - 0.5, 1.0),
                        dir: -Vec3::Z,
                        t_max: [f32::INFINITY, 2.0][i as usize % 2],
                    };
                    let sheared = ShearedRay::new(&ray);
                    let mut expected = unfound(&ray);
                    for &prim in &slots[first..first + count] {
                        let [a, b, c] = tris[prim as usize];
                        if let Some((t, u, v)) = sheared.intersect(a, b, c, expected.t)
                            && (t < expected.t || prim < expected.prim)
                        {
                            expected = Hit { t, prim, u, v };
                        }
                    }
                    let pr = PreparedRay::new(&ray);
                    let leaf = (first as u32, count as u16);
                    let mut best = unfound(&ray);
                    assert!(!leaves.leaf(&pr, leaf, &mut counters, |_, _| false, &mut best));
                    assert_eq!(best, expected, "slots {first}+{count}, ray {i}");
                    let mut any = unfound(&ray);
                    let stopped = leaves.leaf(&pr, leaf, &mut counters, |_, _| true, &mut any);
                    assert_eq!(stopped, expected.is_hit(), "slots {first}+{count}, ray {i}");
                    found += usize::from(expected.is_hit());
                    tests += 2 * count as u64;
                }
            }
        }
        assert_eq!(counters.tri_tests, tests, "every slot of a leaf is counted");
        assert!(found > 500, "enough hits to compare: {found}");
    }

    /// Packing leaves into blocks leaves few slots unused, so the blocks take little more
    /// memory than the triangles would one by one.
    #[test]
    fn leaves_are_packed_into_blocks() {
        let scene = cornell_spheres(5000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let n = scene.triangle_count();
        let slots = bvh.blocks.len() * BLOCK;
        assert!(
            slots >= n && slots * 4 < n * 5,
            "{slots} slots for {n} triangles"
        );
    }

    #[test]
    fn ties_go_to_the_smallest_primitive_id() {
        let t = [
            Vec3::new(-1.0, -1.0, 0.0),
            Vec3::new(1.0, -1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        let other = [
            Vec3::new(5.0, 5.0, 5.0),
            Vec3::new(6.0, 5.0, 5.0),
            Vec3::new(5.0, 6.0, 5.0),
        ];
        // The same triangle three times, in different places of the input.
        for tris in [
            vec![other, t, t, t],
            vec![t, other, t, t],
            vec![t, t, other, t],
        ] {
            let first = tris.iter().position(|x| *x == t).expect("present") as u32;
            let bvh = Bvh::build(&tris);
            let ray = Ray {
                origin: Vec3::new(0.0, 0.0, 2.0),
                dir: -Vec3::Z,
                t_max: f32::INFINITY,
            };
            let hit = bvh.closest(&ray, &mut TraceCounters::default());
            assert_eq!((hit.t, hit.prim), (2.0, first));
        }
    }

    #[test]
    fn a_ray_in_a_slab_plane_still_finds_the_edge_it_runs_into() {
        // The ray runs in the plane x = 1, the box's max x, with dir.x = 0: 0 · ∞ on that axis.
        let tri = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
        ];
        let bvh = Bvh::build(&[tri]);
        let expected = brute_force(
            &[tri],
            &Ray {
                origin: Vec3::new(1.0, 0.5, 5.0),
                dir: -Vec3::Z,
                t_max: f32::INFINITY,
            },
        );
        assert!(expected.is_hit(), "the watertight test counts the edge");
        for origin in [Vec3::new(1.0, 0.5, 5.0), Vec3::new(0.5, 0.0, 5.0)] {
            let ray = Ray {
                origin,
                dir: -Vec3::Z,
                t_max: f32::INFINITY,
            };
            assert_eq!(
                bvh.closest(&ray, &mut TraceCounters::default()),
                brute_force(&[tri], &ray),
                "origin {origin}"
            );
        }
    }

    /// Pushed past its fixed part, by one and by up to three at a time, pushed under, and
    /// popped in between, the stack gives back what a `Vec` used as a stack gives back
    /// (with entries pushed under inserted at its start while the fixed part has room).
    #[test]
    fn the_stack_spills_and_pops_as_a_vec_would() {
        let mut stack = NodeStack::new();
        let mut model = Vec::new();
        for i in 0..2000u32 {
            let k = crate::rng::PathKey::new(31, i, 0);
            let e = |j: u32| (i * 4 + j, (i % 5) as u16, i as f32);
            match (k.uniform(0, 0) * 5.0) as u32 {
                0 => {
                    stack.push(e(0));
                    model.push(e(0));
                }
                1 => assert_eq!(stack.pop(), model.pop(), "step {i}"),
                2 => {
                    stack.push_under(e(0));
                    if model.len() < stack.small.len() {
                        model.insert(0, e(0));
                    } else {
                        model.push(e(0));
                    }
                }
                _ => {
                    let count = (k.uniform(0, 1) * 4.0) as usize;
                    stack.push_first([e(0), e(1), e(2)], count);
                    model.extend_from_slice(&[e(0), e(1), e(2)][..count]);
                }
            }
            assert!(stack.spill.is_empty() || stack.len == stack.small.len());
        }
        assert!(
            model.len() > 300,
            "the fixed part overflowed: {}",
            model.len()
        );
        while let Some(e) = model.pop() {
            assert_eq!(stack.pop(), Some(e));
        }
        assert_eq!(stack.pop(), None);
    }

    #[test]
    fn empty_scene_misses() {
        let bvh = Bvh::build(&[]);
        let ray = Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
            t_max: f32::INFINITY,
        };
        assert_eq!(bvh.closest(&ray, &mut TraceCounters::default()), Hit::MISS);
        assert!(!bvh.occluded(&ray, &mut TraceCounters::default()));
    }
}
