//! Render statistics, written by `--stats-json` (schema in the README). Per depth: rays,
//! clusters and their size histogram, traversal work per ray, and the time of each stage;
//! totals for the render and facts about the scene.

use serde::Serialize;

use clustrace_common::bvh::TraceCounters;
use clustrace_common::trace::Cluster;

/// Cluster-size histogram with power-of-two buckets: bucket `i` counts clusters of size in
/// `[2^i, 2^(i+1))`.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct SizeHistogram {
    /// Counts per bucket.
    pub counts: Vec<u64>,
}

impl SizeHistogram {
    /// Counts the sizes of `clusters`.
    pub fn add(&mut self, clusters: &[Cluster]) {
        for c in clusters {
            let b = (31 - c.len.max(1).leading_zeros()) as usize;
            if self.counts.len() <= b {
                self.counts.resize(b + 1, 0);
            }
            self.counts[b] += 1;
        }
    }

    /// Adds another histogram's counts.
    pub fn absorb(&mut self, o: &SizeHistogram) {
        if self.counts.len() < o.counts.len() {
            self.counts.resize(o.counts.len(), 0);
        }
        for (mine, &c) in self.counts.iter_mut().zip(&o.counts) {
            *mine += c;
        }
    }
}

/// One kind of ray (closest-hit or shadow) at one depth.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RayStats {
    /// Rays traced.
    pub rays: u64,
    /// Of those, the rays that found something: closest-hit rays that hit a triangle,
    /// shadow rays found occluded (the same in every mode: the same rays, the same hits).
    pub found: u64,
    /// Clusters (work units) they were traced in.
    pub clusters: u64,
    /// Sizes of those clusters.
    pub cluster_sizes: SizeHistogram,
    /// BVH node tests.
    pub node_tests: u64,
    /// Ray/triangle tests.
    pub tri_tests: u64,
    /// Four-wide BVH nodes fetched (one per node visited per ray in per-ray traversal, one
    /// per node per cluster in stream traversal).
    pub node_fetches: u64,
    /// Seconds computing keys, sorting and cutting clusters.
    pub cluster_s: f64,
    /// Seconds tracing.
    pub traverse_s: f64,
    /// Whether the rays were sorted into clusters (clustered mode), how they were traversed,
    /// and why, per pass.
    pub sorted: Vec<(bool, clustrace_common::trace::Traversal, String)>,
    /// The key sizes the sorted passes used (direction bins, ε, origin level), per sorted
    /// pass: chosen per depth from its ray count unless fixed on the command line.
    pub cluster_params: Vec<crate::cluster::ClusterParams>,
    /// On the farm: where the traverse time went (send, worker trace, receive, wait).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub remote: Option<clustrace_common::trace::RemoteSplit>,
}

impl RayStats {
    /// Adds the counters of a trace call.
    pub fn add_trace(&mut self, counters: &TraceCounters, clusters: &[Cluster]) {
        self.rays += counters.rays;
        self.node_tests += counters.node_tests;
        self.tri_tests += counters.tri_tests;
        self.node_fetches += counters.node_fetches;
        self.clusters += clusters.len() as u64;
        self.cluster_sizes.add(clusters);
    }
}

/// Everything measured at one depth (depth 0 = camera rays).
#[derive(Clone, Debug, Default, Serialize)]
pub struct DepthStats {
    /// The depth.
    pub depth: u32,
    /// Closest-hit rays of this depth.
    pub closest: RayStats,
    /// Shadow rays of next-event estimation from this depth's hits.
    pub shadow: RayStats,
    /// Node tests per closest-hit ray.
    pub node_tests_per_ray: f64,
    /// Triangle tests per closest-hit ray.
    pub tri_tests_per_ray: f64,
    /// Node fetches per closest-hit ray.
    pub node_fetches_per_ray: f64,
    /// Seconds generating this depth's rays (camera rays at depth 0; at deeper depths,
    /// sampling happens in the previous depth's shade stage and is counted there).
    pub generate_s: f64,
    /// Seconds shading this depth's hits (BSDF and light sampling included).
    pub shade_s: f64,
}

/// Facts about the scene.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SceneStats {
    /// The scene file.
    pub path: String,
    /// Triangles.
    pub triangles: u64,
    /// Lights that can be sampled (emissive triangles and punctual lights).
    pub lights: u64,
    /// Punctual lights.
    pub punctual_lights: u64,
    /// BVH nodes.
    pub bvh_nodes: u64,
    /// Bytes of the BVH and its triangles.
    pub bvh_bytes: u64,
    /// What the scene uses (emitters, lights, textures, specular and double-sided surfaces).
    pub features: clustrace_common::features::SceneFeatures,
    /// Seconds to load the scene.
    pub load_s: f64,
    /// Seconds to build the BVH.
    pub bvh_build_s: f64,
}

/// Totals of a render.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Totals {
    /// Closest-hit rays.
    pub rays: u64,
    /// Shadow rays.
    pub shadow_rays: u64,
    /// BVH node tests of all rays.
    pub node_tests: u64,
    /// Triangle tests of all rays.
    pub tri_tests: u64,
    /// Seconds rendering (loading and BVH build excluded).
    pub render_s: f64,
    /// (closest + shadow rays) / render seconds.
    pub rays_per_s: f64,
    /// Passes (bounded batches of paths).
    pub passes: u64,
    /// Most paths in flight at once (over the passes in flight).
    pub paths_in_flight: u64,
    /// Bytes of the pass buffers per path in flight (path state, rays, hits, shadow rays,
    /// cluster order), measured from the buffers' capacities.
    pub bytes_per_path_in_flight: f64,
    /// Peak resident memory of the process (VmHWM), if the OS reports it.
    pub peak_rss_bytes: Option<u64>,
    /// Samples whose radiance was NaN or infinite: counted, never accumulated.
    pub nonfinite_samples: u64,
    /// Shading work done and skipped (GGX evaluations, texture reads, shadow rays).
    pub work: crate::render::path::ShadeWork,
    /// Paths not traced because the scene is dark (nothing emits, black background).
    pub dark_scene_paths_skipped: u64,
    /// Paths already in the film when the render resumed from a checkpoint (0 if it did
    /// not): the other counters cover only the work since.
    pub resumed_at_paths: u64,
    /// Adaptive sampling's rounds and savings (only with `--adaptive`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adaptive: Option<crate::render::adaptive::AdaptiveStats>,
}

/// The statistics of one render.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RenderStats {
    /// Schema version of this document.
    pub schema: u32,
    /// The mode: classic, wavefront or clustered.
    pub mode: String,
    /// The scene.
    pub scene: SceneStats,
    /// Per depth.
    pub depths: Vec<DepthStats>,
    /// Totals.
    pub totals: Totals,
    /// The farm's counters, when the render ran on one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub farm: Option<crate::farm::FarmStats>,
}

impl RayStats {
    /// Adds another pass's entry for the same depth and kind.
    pub fn absorb(&mut self, o: RayStats) {
        self.rays += o.rays;
        self.found += o.found;
        self.clusters += o.clusters;
        self.cluster_sizes.absorb(&o.cluster_sizes);
        self.node_tests += o.node_tests;
        self.tri_tests += o.tri_tests;
        self.node_fetches += o.node_fetches;
        self.cluster_s += o.cluster_s;
        self.traverse_s += o.traverse_s;
        self.sorted.extend(o.sorted);
        self.cluster_params.extend(o.cluster_params);
        if let Some(r) = o.remote {
            self.remote.get_or_insert_default().add(&r);
        }
    }
}

impl RenderStats {
    /// Adds the statistics of one pass (rendered with its own, as passes in flight are):
    /// per-depth counters and stage seconds (summed: with passes in flight they overlap in
    /// time), shading work and the buffers' bytes per path.
    pub fn absorb(&mut self, pass: RenderStats) {
        for d in pass.depths {
            let mine = self.depth(d.depth);
            mine.closest.absorb(d.closest);
            mine.shadow.absorb(d.shadow);
            mine.generate_s += d.generate_s;
            mine.shade_s += d.shade_s;
        }
        self.totals.work.add(&pass.totals.work);
        self.totals.bytes_per_path_in_flight = self
            .totals
            .bytes_per_path_in_flight
            .max(pass.totals.bytes_per_path_in_flight);
    }

    /// The entry of `depth`, created on first use.
    pub fn depth(&mut self, depth: u32) -> &mut DepthStats {
        while self.depths.len() <= depth as usize {
            let d = self.depths.len() as u32;
            self.depths.push(DepthStats {
                depth: d,
                ..DepthStats::default()
            });
        }
        &mut self.depths[depth as usize]
    }

    /// Fills in the per-ray ratios and totals from the per-depth entries.
    pub fn finish(&mut self, render_s: f64) {
        let t = &mut self.totals;
        t.rays = 0;
        t.shadow_rays = 0;
        t.node_tests = 0;
        t.tri_tests = 0;
        for d in &mut self.depths {
            let rays = d.closest.rays.max(1) as f64;
            d.node_tests_per_ray = d.closest.node_tests as f64 / rays;
            d.tri_tests_per_ray = d.closest.tri_tests as f64 / rays;
            d.node_fetches_per_ray = d.closest.node_fetches as f64 / rays;
            t.rays += d.closest.rays;
            t.shadow_rays += d.shadow.rays;
            t.node_tests += d.closest.node_tests + d.shadow.node_tests;
            t.tri_tests += d.closest.tri_tests + d.shadow.tri_tests;
        }
        t.render_s = render_s;
        t.rays_per_s = (t.rays + t.shadow_rays) as f64 / render_s.max(1e-9);
        t.peak_rss_bytes = peak_rss_bytes();
    }
}

/// The process's peak resident set size from /proc (Linux), if available.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
