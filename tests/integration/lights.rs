//! Punctual lights against closed forms: a Lambertian plane of albedo ρ under a light seen
//! straight down has radiance ρ/π · E, with E = I/h² for a point or spot light at height h
//! and E the illuminance of a directional light.

use std::f32::consts::{FRAC_PI_2, PI};

use clustrace_common::camera::CameraDesc;
use clustrace_common::material::Material;
use clustrace_common::scene::{PunctualLight, Scene};
use clustrace_coordinator::render::{Prepared, RenderSettings};
use clustrace_tests::render_film;
use glam::{Mat4, Quat, Vec3};

fn plane_under(light: PunctualLight) -> Scene {
    let mut scene = Scene::default();
    scene.materials.push(Material {
        base_color: glam::Vec4::new(0.5, 0.5, 0.5, 1.0),
        metallic: 0.0,
        specular: 0.0,
        ..Material::default()
    });
    let (a, b, c, d) = (
        Vec3::new(-10., 0., 10.),
        Vec3::new(10., 0., 10.),
        Vec3::new(10., 0., -10.),
        Vec3::new(-10., 0., -10.),
    );
    scene.push_flat_triangle([a, b, c], 0);
    scene.push_flat_triangle([a, c, d], 0);
    scene.cameras.push(CameraDesc {
        world: Mat4::from_rotation_translation(
            Quat::from_rotation_x(-FRAC_PI_2),
            Vec3::new(0.0, 1.0, 0.0),
        ),
        yfov: 4f32.to_radians(),
    });
    scene.punctual_lights.push(light);
    scene
}

fn mean_radiance(scene: Scene) -> f64 {
    let prepared = Prepared::new(scene);
    let settings = RenderSettings {
        width: 16,
        height: 16,
        spp: 4,
        max_depth: 1,
        ..RenderSettings::default()
    };
    let (film, _) = render_film(&prepared, &settings, 2);
    let px = film.pixels();
    px.iter().map(|p| f64::from(p[1])).sum::<f64>() / px.len() as f64
}

#[test]
fn point_spot_and_directional_lights_match_the_closed_form() {
    let rho_over_pi = f64::from(0.5 / PI);
    let point = PunctualLight::Point {
        position: Vec3::new(0.0, 2.0, 0.0),
        intensity: Vec3::splat(10.0),
    };
    let spot = PunctualLight::Spot {
        position: Vec3::new(0.0, 2.0, 0.0),
        direction: -Vec3::Y,
        intensity: Vec3::splat(10.0),
        cos_inner: 0.5f32.cos(),
        cos_outer: 0.8f32.cos(),
    };
    let sun = PunctualLight::Directional {
        direction: -Vec3::Y,
        irradiance: Vec3::splat(3.0),
    };
    for (name, light, expected) in [
        ("point", point, rho_over_pi * 2.5),
        ("spot", spot, rho_over_pi * 2.5),
        ("directional", sun, rho_over_pi * 3.0),
    ] {
        let got = mean_radiance(plane_under(light));
        assert!(
            (got - expected).abs() < 2e-3 * expected,
            "{name}: {got} vs {expected}"
        );
    }
    // A spot pointing away lights nothing.
    let away = PunctualLight::Spot {
        position: Vec3::new(0.0, 2.0, 0.0),
        direction: Vec3::Y,
        intensity: Vec3::splat(10.0),
        cos_inner: 0.5f32.cos(),
        cos_outer: 0.8f32.cos(),
    };
    assert_eq!(mean_radiance(plane_under(away)), 0.0);
}
