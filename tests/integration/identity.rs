//! Invariant 1: the same bits however computed — classic = wavefront = clustered, and one
//! thread = two threads, and any pass size.

use std::path::Path;

use clustrace_common::gltf_load;
use clustrace_common::procedural;
use clustrace_common::trace::Traversal;
use clustrace_coordinator::cluster::{ClusterParams, ClusterPolicy, KeyOrder};
use clustrace_coordinator::render::{Mode, Prepared, RenderSettings};
use clustrace_coordinator::stats::RenderStats;
use clustrace_tests::{render_film, shared_scenes};

/// The bits of the image, and of the AOVs when the film keeps them.
fn bits(film: &clustrace_common::film::Film) -> Vec<u32> {
    let mut bits: Vec<u32> = film
        .pixels()
        .iter()
        .flat_map(|p| p.map(f32::to_bits))
        .collect();
    if let Some(aov) = film.aov_image() {
        let vectors = aov.albedo.iter().chain(&aov.normal);
        bits.extend(vectors.flat_map(|v| v.to_array().map(f32::to_bits)));
        bits.extend(aov.depth.iter().map(|d| d.to_bits()));
    }
    bits
}

/// Per depth: (closest rays that hit, shadow rays found occluded).
fn found(stats: &RenderStats) -> Vec<(u64, u64)> {
    let depths = stats.depths.iter();
    depths.map(|d| (d.closest.found, d.shadow.found)).collect()
}

/// Renders `prepared` in every mode and configuration, asserting each the same bits as
/// classic mode's, and the same hits and occlusions per depth; returns classic's stats.
fn assert_all_identical(prepared: &Prepared, base: &RenderSettings) -> RenderStats {
    let reference = render_film(
        prepared,
        &RenderSettings {
            mode: Mode::Classic,
            ..base.clone()
        },
        1,
    );
    let reference_bits = bits(&reference.0);
    assert!(
        reference.0.pixels().iter().any(|p| p[0] > 0.0),
        "the reference image is black: the test would prove nothing"
    );
    let reference_found = found(&reference.1);
    assert!(
        reference_found.iter().any(|&(hit, _)| hit > 0),
        "classic mode counted no hits"
    );
    let coarse = ClusterParams {
        dir_bins: 4,
        origin_level: 1,
        min_size: 1,
        max_size: 8,
        auto_size: false,
        order: KeyOrder::Direction,
    };
    let big = ClusterParams {
        dir_bins: 2,
        origin_level: 0,
        min_size: 256,
        max_size: 100_000,
        auto_size: false,
        order: KeyOrder::Origin,
    };
    let all = base.max_paths_in_flight;
    // (mode, threads, paths in flight, passes in flight, keys, traversal)
    let variants = [
        (Mode::Classic, 2, all, 1, base.cluster, Traversal::PerRay),
        (Mode::Wavefront, 1, all, 1, base.cluster, Traversal::PerRay),
        (Mode::Wavefront, 2, 1000, 1, base.cluster, Traversal::PerRay),
        (Mode::Wavefront, 2, 1000, 3, base.cluster, Traversal::PerRay),
        (Mode::Clustered, 1, all, 1, base.cluster, Traversal::PerRay),
        (Mode::Clustered, 2, all, 1, base.cluster, Traversal::PerRay),
        (Mode::Clustered, 2, 777, 1, coarse, Traversal::PerRay),
        (Mode::Clustered, 1, all, 1, base.cluster, Traversal::Stream),
        (Mode::Clustered, 2, 777, 1, coarse, Traversal::Stream),
        (Mode::Clustered, 2, 1554, 2, coarse, Traversal::Stream),
        (Mode::Clustered, 1, 1554, 2, coarse, Traversal::Stream),
        (Mode::Clustered, 2, all, 1, big, Traversal::Stream),
    ];
    for (mode, threads, paths, passes, cluster, traversal) in variants {
        let s = RenderSettings {
            mode,
            max_paths_in_flight: paths,
            passes_in_flight: passes,
            cluster,
            traversal,
            cluster_policy: ClusterPolicy::Always,
            ..base.clone()
        };
        let (film, stats) = render_film(prepared, &s, threads);
        assert_eq!(
            bits(&film),
            reference_bits,
            "{mode:?} ({traversal:?}) with {threads} threads, {paths} paths in {passes} passes in flight differs from classic"
        );
        assert!(stats.totals.rays > 0);
        assert_eq!(
            found(&stats),
            reference_found,
            "{mode:?} ({traversal:?}) with {threads} threads, {paths} paths in {passes} passes: \
             other hits or occlusions per depth than classic's"
        );
        if mode == Mode::Clustered {
            let d1 = &stats.depths[1];
            assert!(d1.closest.clusters > 0, "clustered mode traced no clusters");
            assert_eq!(
                d1.shadow.rays > 0,
                d1.shadow.clusters > 0,
                "shadow rays without clusters"
            );
        }
    }
    reference.1
}

#[test]
fn cornell_box_is_bit_identical_across_modes_threads_and_passes() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let settings = RenderSettings {
        width: 48,
        height: 48,
        spp: 4,
        aovs: true,
        ..RenderSettings::default()
    };
    let stats = assert_all_identical(&prepared, &settings);
    // The boxes shade the floor: the camera hits' shadow rays are neither all occluded nor
    // all free, so the counts compared above carry information.
    let shadow = &stats.depths[0].shadow;
    assert!(
        0 < shadow.found && shadow.found < shadow.rays,
        "{} of {} shadow rays occluded",
        shadow.found,
        shadow.rays
    );
}

#[test]
fn bundled_gltf_cornell_box_is_bit_identical_across_modes() {
    let path = clustrace_tests::repo_root().join("scenes/cornell-box.gltf");
    let prepared = Prepared::new(gltf_load::load(&path).expect("load").scene);
    let settings = RenderSettings {
        width: 32,
        height: 32,
        spp: 2,
        ..RenderSettings::default()
    };
    assert_all_identical(&prepared, &settings);
}

#[test]
fn textured_model_is_bit_identical_across_modes() {
    let Some(dir) = shared_scenes() else { return };
    for model in [
        "BoxTextured/glTF-Binary/BoxTextured.glb",
        "CesiumMilkTruck/glTF/CesiumMilkTruck.gltf",
    ] {
        let loaded = gltf_load::load(Path::new(&dir.join(model))).expect("load");
        assert!(
            !loaded.scene.textures.is_empty(),
            "{model} should be textured"
        );
        let prepared = Prepared::new(loaded.scene);
        let settings = RenderSettings {
            width: 32,
            height: 32,
            spp: 2,
            background: glam::Vec3::splat(1.0),
            ..RenderSettings::default()
        };
        assert_all_identical(&prepared, &settings);
    }
}

/// Memory does not grow with the sample count: a render never holds more than
/// `max_paths_in_flight` paths, whatever the spp, and takes as many passes as needed.
#[test]
fn passes_bound_the_paths_in_flight() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    for spp in [1u32, 8] {
        let settings = RenderSettings {
            width: 20,
            height: 10,
            spp,
            max_paths_in_flight: 150,
            ..RenderSettings::default()
        };
        let (_, stats) = render_film(&prepared, &settings, 2);
        let total = 20 * 10 * u64::from(spp);
        assert_eq!(stats.totals.paths_in_flight, 150);
        assert_eq!(stats.totals.passes, total.div_ceil(150));
        assert_eq!(stats.depths[0].closest.rays, total);
        assert!(stats.totals.bytes_per_path_in_flight > 0.0);
    }
}

/// The memory reported per path in flight is that of the arrays the passes keep: a last
/// pass smaller than the others (50 paths after 150) reports the room it holds for 150,
/// about what one pass of 200 reports per path, not three times as much.
#[test]
fn a_small_last_pass_reports_the_memory_per_path_of_the_room_it_keeps() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let per_path = |paths| {
        let settings = RenderSettings {
            width: 20,
            height: 10,
            spp: 1,
            mode: Mode::Wavefront,
            max_paths_in_flight: paths,
            ..RenderSettings::default()
        };
        let (_, stats) = render_film(&prepared, &settings, 2);
        assert_eq!(stats.totals.passes, 200u64.div_ceil(paths as u64));
        stats.totals.bytes_per_path_in_flight
    };
    let (two_passes, one_pass) = (per_path(150), per_path(200));
    assert!(
        two_passes < 1.25 * one_pass && one_pass < 1.25 * two_passes,
        "{two_passes} bytes per path in passes of 150 and 50, {one_pass} in one of 200"
    );
}

/// The automatic policy over a BVH larger than the caches mixes traversals within one
/// render: camera rays as unsorted streams, small depths unsorted ray by ray, large depths
/// sorted into streams. The image is still the classic one, bit for bit.
#[test]
fn automatic_policy_mixing_per_ray_and_streams_is_bit_identical() {
    let prepared = Prepared::new(procedural::cornell_spheres(150_000).to_scene());
    assert!(
        prepared.bvh.memory_bytes()
            >= clustrace_coordinator::cluster::AUTO_MAX_UNSORTED_STREAM_BVH_BYTES,
        "the scene must be large enough for the policy to sort"
    );
    let base = RenderSettings {
        width: 128,
        height: 128,
        spp: 4,
        ..RenderSettings::default()
    };
    let classic = render_film(
        &prepared,
        &RenderSettings {
            mode: Mode::Classic,
            ..base.clone()
        },
        2,
    );
    let auto = RenderSettings {
        mode: Mode::Clustered,
        traversal: Traversal::Stream,
        cluster_policy: ClusterPolicy::Auto,
        ..base.clone()
    };
    let (film, stats) = render_film(&prepared, &auto, 2);
    assert_eq!(
        bits(&film),
        bits(&classic.0),
        "auto policy differs from classic"
    );
    let choices: Vec<(bool, Traversal)> = stats
        .depths
        .iter()
        .flat_map(|d| d.closest.sorted.iter().chain(&d.shadow.sorted))
        .map(|(sort, traversal, _)| (*sort, *traversal))
        .collect();
    assert!(
        choices.contains(&(false, Traversal::PerRay)),
        "no depth fell back to per-ray traversal: {choices:?}"
    );
    assert!(
        choices.contains(&(true, Traversal::Stream)),
        "no depth was sorted into streams: {choices:?}"
    );
    assert_eq!(
        stats.depths[0].closest.sorted.first().map(|c| (c.0, c.1)),
        Some((false, Traversal::Stream)),
        "camera rays are traced as unsorted streams"
    );
}
