//! Deferred traversal by treelets (Navrátil et al. 2007, Aila and Karras 2010), measured by
//! the benchmark against per-ray traversal; no render uses it.
//!
//! The tree is cut where a subtree's nodes and triangles first fit in `limit` bytes: those
//! subtrees are the treelets. Each ray first traverses the part above the cut alone (with
//! large treelets those nodes are few and stay in cache), testing the leaves it meets there
//! and recording each treelet it enters with its entry distance. Then the recorded (ray,
//! treelet) entries are sorted by treelet and each treelet's rays descend it one after
//! another (several at once, as per-ray traversal does), so that the treelet is fetched once
//! from memory for all of them instead of once per ray. Deep in a large tree, where per-ray
//! traversal's misses are, that is the sharing a cluster of a few hundred rays cannot give:
//! its rays seldom meet in the same deep subtree.
//!
//! What it loses is order: a ray no longer visits its treelets nearest first, so it may
//! descend one that a hit found nearer would have culled. So the entries go in two passes:
//! each ray's nearest treelet first, then its others that its best hit after the first pass
//! does not cull. The closest hit is exactly the per-ray one whatever the order, by the exact
//! tests and the tie rule (the module documentation of [`super`]).

use super::{
    BLOCK, Bvh, Descent, LeafTris, PreparedRay, TraceCounters, WIDEN, in_turn, reported, unfound,
    wide,
};
use crate::ray::{Hit, Ray};

/// The cut of one tree into treelets.
pub struct Treelets {
    /// Per node, its treelet's number if it is a treelet's root.
    root_of: Vec<Option<u32>>,
    /// How many treelets there are.
    count: usize,
}

impl Treelets {
    /// Number of treelets.
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether the cut has no treelets (an empty tree, or one whose root fits the limit).
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

/// What a deferred trace did, for the benchmark.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct DeferredTally {
    /// (ray, treelet) entries traced in the first pass (at most one per ray).
    pub first_pass: u64,
    /// Entries traced in the second pass.
    pub second_pass: u64,
    /// Entries recorded but culled before the second pass by the hit of the first.
    pub culled: u64,
}

impl Bvh {
    /// Cuts the tree where a subtree's nodes and triangles first fit in `limit` bytes.
    pub fn treelets(&self, limit: usize) -> Treelets {
        let n = self.nodes.len();
        // Nodes are laid out depth first with children after their parent, so a reverse pass
        // sums each subtree's bytes from its children's.
        let mut bytes = vec![0usize; n];
        for i in (0..n).rev() {
            let node = &self.nodes[i];
            let mut b = size_of::<super::Node4>();
            for lane in 0..4 {
                if node.valid >> lane & 1 == 0 {
                    continue;
                }
                b += match node.count[lane] {
                    0 => bytes[node.child[lane] as usize],
                    // A leaf's share of the blocks it lies in: its slots.
                    c => usize::from(c) * size_of::<LeafTris>() / BLOCK,
                };
            }
            bytes[i] = b;
        }
        let mut root_of = vec![None; n];
        let mut count = 0u32;
        let mut work = if n > 0 && bytes[0] > limit {
            vec![0usize]
        } else {
            Vec::new()
        };
        while let Some(i) = work.pop() {
            let node = &self.nodes[i];
            for lane in 0..4 {
                if node.valid >> lane & 1 == 0 || node.count[lane] > 0 {
                    continue;
                }
                let c = node.child[lane] as usize;
                if bytes[c] <= limit {
                    root_of[c] = Some(count);
                    count += 1;
                } else {
                    work.push(c);
                }
            }
        }
        Treelets {
            root_of,
            count: count as usize,
        }
    }

    /// Closest hits of `rays` into `out` (same length), traced by treelets (see the module
    /// documentation).
    pub fn closest_deferred(
        &self,
        rays: &[Ray],
        treelets: &Treelets,
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) -> DeferredTally {
        let mut tally = DeferredTally::default();
        let mut best: Vec<Hit> = rays.iter().map(unfound).collect();
        counters.rays += rays.len() as u64;
        if self.nodes.is_empty() {
            out.fill(Hit::MISS);
            return tally;
        }
        let tree = self.slices();
        // Above the cut, ray by ray: (ray, treelet root, entry distance) entries.
        let mut entries: Vec<(u32, u32, f32)> = Vec::new();
        let mut stack: Vec<(u32, u16, f32)> = Vec::new();
        for (i, ray) in rays.iter().enumerate() {
            let pr = PreparedRay::new(ray);
            let b = &mut best[i];
            stack.clear();
            stack.push((0, 0, 0.0));
            while let Some((child, count, near)) = stack.pop() {
                if near > b.t * WIDEN {
                    continue;
                }
                if count > 0 {
                    tree.leaf(&pr, (child, count), counters, |_, _| false, b);
                    continue;
                }
                if treelets.root_of[child as usize].is_some() {
                    entries.push((i as u32, child, near));
                    continue;
                }
                let node = &self.nodes[child as usize];
                counters.node_fetches += 1;
                counters.node_tests += u64::from(node.valid.count_ones());
                let (mask, t0) = pr.enter4(node, b.t);
                let nears = t0.to_array();
                let (order, m) = wide::lanes_by(mask, nears);
                for &lane in order[..m].iter().rev() {
                    stack.push((node.child[lane], node.count[lane], nears[lane]));
                }
            }
        }
        // Each ray's entries are consecutive: its nearest goes to the first pass.
        let mut first = Vec::new();
        let mut rest = Vec::new();
        let mut k = 0;
        while k < entries.len() {
            let ray = entries[k].0;
            let end = k + entries[k..].partition_point(|e| e.0 == ray);
            let nearest = (k..end)
                .min_by(|&a, &b| entries[a].2.total_cmp(&entries[b].2))
                .unwrap_or(k);
            first.push(entries[nearest]);
            rest.extend((k..end).filter(|&e| e != nearest).map(|e| entries[e]));
            k = end;
        }
        tally.first_pass = first.len() as u64;
        self.trace_entries(rays, treelets, &mut first, &mut best, counters, at_once);
        let before = rest.len();
        rest.retain(|&(ray, _, near)| near <= best[ray as usize].t * WIDEN);
        tally.culled = (before - rest.len()) as u64;
        tally.second_pass = rest.len() as u64;
        self.trace_entries(rays, treelets, &mut rest, &mut best, counters, at_once);
        for (o, b) in out.iter_mut().zip(&best) {
            *o = reported(b);
        }
        tally
    }

    /// Sorts `entries` by treelet (a counting sort) and traces each from its treelet's root,
    /// `at_once` descents advanced in turn, merging each result into its ray's `best`.
    fn trace_entries(
        &self,
        rays: &[Ray],
        treelets: &Treelets,
        entries: &mut Vec<(u32, u32, f32)>,
        best: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        let id = |e: &(u32, u32, f32)| treelets.root_of[e.1 as usize].map_or(0, |t| t as usize);
        let mut next = vec![0usize; treelets.count.max(1) + 1];
        for e in entries.iter() {
            next[id(e) + 1] += 1;
        }
        for t in 0..treelets.count.max(1) {
            next[t + 1] += next[t];
        }
        let mut sorted = vec![(0u32, 0u32, 0.0f32); entries.len()];
        for e in entries.iter() {
            let place = &mut next[id(e)];
            sorted[*place] = *e;
            *place += 1;
        }
        *entries = sorted;
        // Entry k's descent starts at its treelet's root with its ray's best hit so far, and
        // what it finds is merged into that best hit with the full tie rule.
        let begin = |best: &mut &mut [Hit], k: usize, d: &mut Descent| {
            let &(ray, root, _) = entries.get(k)?;
            d.start(root);
            Some((PreparedRay::new(&rays[ray as usize]), best[ray as usize]))
        };
        let merge = |best: &mut &mut [Hit], k: usize, found: &Hit| {
            let b = &mut best[entries[k].0 as usize];
            if b.yields_to(found.t, found.prim) {
                *b = *found;
            }
        };
        let mut best = best;
        in_turn(
            &self.slices(),
            at_once,
            counters,
            false,
            &mut best,
            begin,
            merge,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural::cornell_spheres;

    /// Rays that stress exactness: deferred traversal finds exactly the per-ray hits with
    /// treelets of every size, from a cut of small subtrees to none at all.
    #[test]
    fn deferred_traversal_gives_exactly_the_per_ray_hits() {
        let scene = cornell_spheres(3000).to_scene();
        let bvh = Bvh::build(&scene.positions);
        let rays = super::super::hard_rays(&scene, 20_000, 31);
        let mut counters = TraceCounters::default();
        let expected: Vec<Hit> = rays.iter().map(|r| bvh.closest(r, &mut counters)).collect();
        let mut cuts = 0;
        for limit in [0, 2 << 10, 16 << 10, 64 << 10, usize::MAX] {
            let treelets = bvh.treelets(limit);
            let mut out = vec![Hit::MISS; rays.len()];
            let tally = bvh.closest_deferred(&rays, &treelets, &mut out, &mut counters, 8);
            for (k, (got, want)) in out.iter().zip(&expected).enumerate() {
                assert_eq!(got, want, "limit {limit} ray {k}: {:?}", rays[k]);
            }
            if !treelets.is_empty() {
                cuts += 1;
                assert!(tally.first_pass > 0, "limit {limit}: rays enter treelets");
            }
        }
        assert!(cuts >= 3, "most limits cut the tree");
    }
}
