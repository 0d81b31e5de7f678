//! Analytic checks of the light transport: the white furnace.

use clustrace_common::procedural;
use clustrace_coordinator::render::{Mode, Prepared, RenderSettings};
use clustrace_tests::render_film;

/// A closed diffuse enclosure of albedo a that emits E everywhere has radiance E / (1 − a)
/// everywhere; with next-event estimation, MIS and Russian roulette the mean must match.
#[test]
fn furnace_mean_radiance_is_emission_over_one_minus_albedo() {
    let (albedo, emission) = (0.5f32, 1.0f32);
    let prepared = Prepared::new(procedural::furnace(albedo, emission).to_scene());
    let settings = RenderSettings {
        width: 32,
        height: 32,
        spp: 64,
        max_depth: 64,
        mode: Mode::Clustered,
        ..RenderSettings::default()
    };
    let (film, stats) = render_film(&prepared, &settings, 2);
    let pixels = film.pixels();
    let mean: f64 = pixels
        .iter()
        .map(|p| f64::from(p[0] + p[1] + p[2]) / 3.0)
        .sum::<f64>()
        / pixels.len() as f64;
    let expected = f64::from(emission / (1.0 - albedo));
    assert!(
        (mean - expected).abs() < 0.01 * expected,
        "mean {mean}, expected {expected}"
    );
    assert_eq!(stats.totals.nonfinite_samples, 0);
    assert!(
        pixels.iter().all(|p| p[3] == 1.0),
        "every camera ray hits the enclosure"
    );
}

/// Direct lighting only (max depth 1) in the furnace: E seen directly plus one bounce of E·a.
#[test]
fn furnace_direct_lighting_counts_bounces_like_pbrt() {
    let (albedo, emission) = (0.5f32, 1.0f32);
    let prepared = Prepared::new(procedural::furnace(albedo, emission).to_scene());
    for (max_depth, expected) in [(0u32, 1.0f64), (1, 1.5), (2, 1.75)] {
        let settings = RenderSettings {
            width: 16,
            height: 16,
            spp: 64,
            max_depth,
            ..RenderSettings::default()
        };
        let (film, _) = render_film(&prepared, &settings, 2);
        let pixels = film.pixels();
        let mean: f64 = pixels.iter().map(|p| f64::from(p[1])).sum::<f64>() / pixels.len() as f64;
        assert!(
            (mean - expected).abs() < 0.01 * expected,
            "max depth {max_depth}: mean {mean}, expected {expected}"
        );
    }
}

/// A white GGX metal sphere under a uniform sky of radiance 1: reflection can only lose
/// energy, so the mean may not exceed 1 (beyond noise), at any roughness. The lower bounds
/// are the single-scattering albedos: about 1 for a mirror, and at α = 1 the closed form
/// 1 − ln 2 ≈ 0.31 at normal incidence, rising toward grazing.
#[test]
fn ggx_under_uniform_light_never_gains_energy() {
    use clustrace_common::material::Material;
    use clustrace_common::procedural::{Mesh, SceneBuilder};
    for (roughness, lowest) in [(0.0f32, 0.97), (0.3, 0.85), (1.0, 0.3)] {
        let mut b = SceneBuilder::default();
        b.materials.push(Material {
            base_color: glam::Vec4::ONE,
            metallic: 1.0,
            roughness,
            ..Material::default()
        });
        let mut mesh = Mesh::default();
        mesh.sphere(glam::Vec3::ZERO, 1.0, 48, 96);
        b.meshes.push(mesh);
        let prepared = Prepared::new(b.to_scene());
        let settings = RenderSettings {
            width: 24,
            height: 24,
            spp: 64,
            background: glam::Vec3::ONE,
            ..RenderSettings::default()
        };
        let (film, _) = render_film(&prepared, &settings, 2);
        let pixels = film.pixels();
        let hit: Vec<f32> = pixels
            .iter()
            .filter(|p| p[3] == 1.0)
            .map(|p| p[1])
            .collect();
        assert!(hit.len() > 100, "the sphere is not in view");
        let mean = hit.iter().map(|&v| f64::from(v)).sum::<f64>() / hit.len() as f64;
        assert!(mean <= 1.0 + 1e-3, "roughness {roughness}: mean {mean}");
        assert!(
            mean > lowest,
            "roughness {roughness}: mean {mean} is darker than the single-scattering albedo"
        );
    }
}
