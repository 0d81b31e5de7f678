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

/// Light sampling only, BSDF sampling only and MIS are three unbiased estimators of the same
/// image: on the Cornell box their means agree within 2 %, and each is within noise of MIS
/// (relative RMSE against MIS at most 1.5 times the larger of the two's own noise).
#[test]
fn nee_only_bsdf_only_and_mis_renders_agree_within_noise() {
    use clustrace_coordinator::bench::convergence::image_error;
    use clustrace_coordinator::render::LightSampling;
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let render = |light_sampling, seed| {
        let settings = RenderSettings {
            width: 16,
            height: 16,
            spp: 512,
            max_depth: 5,
            seed,
            light_sampling,
            ..RenderSettings::default()
        };
        render_film(&prepared, &settings, 2).0.pixels()
    };
    let mean = |px: &[[f32; 4]]| {
        px.iter()
            .map(|p| f64::from(p[0] + p[1] + p[2]))
            .sum::<f64>()
            / (3 * px.len()) as f64
    };
    let mis = render(LightSampling::Mis, 0);
    let mis_noise = image_error(&render(LightSampling::Mis, 1), &mis).rel_rmse;
    for strategy in [LightSampling::Nee, LightSampling::Bsdf] {
        let img = render(strategy, 2);
        let own_noise = image_error(&render(strategy, 3), &img).rel_rmse;
        let (m, m_mis) = (mean(&img), mean(&mis));
        assert!(
            (m - m_mis).abs() < 0.02 * m_mis,
            "{strategy:?}: mean {m:.4} against MIS {m_mis:.4}"
        );
        let e = image_error(&img, &mis).rel_rmse;
        assert!(
            e < 1.5 * own_noise.max(mis_noise),
            "{strategy:?}: {e:.4} from MIS, noise {own_noise:.4} (MIS {mis_noise:.4})"
        );
    }
}
