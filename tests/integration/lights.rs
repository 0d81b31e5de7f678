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

/// A Lambertian material of albedo 0.5.
fn grey() -> Material {
    Material {
        base_color: glam::Vec4::new(0.5, 0.5, 0.5, 1.0),
        metallic: 0.0,
        specular: 0.0,
        ..Material::default()
    }
}

/// A 20 × 20 plane of material 0 (grey) at y = 0, seen straight down from height 1 through
/// a field of view of `yfov_deg`.
fn grey_plane(yfov_deg: f32) -> Scene {
    let mut scene = Scene::default();
    scene.materials.push(grey());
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
        yfov: yfov_deg.to_radians(),
    });
    scene
}

fn plane_under(light: PunctualLight) -> Scene {
    let mut scene = grey_plane(4.0);
    scene.punctual_lights.push(light);
    scene
}

/// Renders `scene` with direct light only at `w`×`h` and `spp`, and pairs each pixel's value
/// with the camera ray through its centre (camera `desc`).
fn direct_pixels(
    scene: Scene,
    desc: &CameraDesc,
    (w, h): (u32, u32),
    spp: u32,
) -> Vec<(clustrace_common::ray::Ray, [f32; 4])> {
    let settings = RenderSettings {
        width: w,
        height: h,
        spp,
        max_depth: 1,
        ..RenderSettings::default()
    };
    let (film, _) = render_film(&Prepared::new(scene), &settings, 2);
    let camera = clustrace_common::camera::Camera::new(desc, w, h);
    film.pixels()
        .into_iter()
        .enumerate()
        .map(|(i, p)| {
            let (x, y) = ((i as u32 % w) as f32 + 0.5, (i as u32 / w) as f32 + 0.5);
            (camera.ray(x, y), p)
        })
        .collect()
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

/// A Lambertian plane lit by a directional light 80°, 89° and 89.9° from its normal: the
/// radiance is ρ/π · E · cos θ at every pixel. Self-intersection of the shadow rays (acne)
/// would blacken some; none may differ from the closed form by more than 1e-3 of it.
#[test]
fn a_plane_lit_at_grazing_angles_has_no_acne() {
    for theta_deg in [80.0f32, 89.0, 89.9] {
        let theta = theta_deg.to_radians();
        let travel = Vec3::new(theta.sin(), -theta.cos(), 0.3 * theta.sin()).normalize();
        let cos = f64::from(-travel.y);
        let scene = plane_under(PunctualLight::Directional {
            direction: travel,
            irradiance: Vec3::splat(3.0),
        });
        let prepared = Prepared::new(scene);
        let settings = RenderSettings {
            width: 16,
            height: 16,
            spp: 4,
            max_depth: 1,
            ..RenderSettings::default()
        };
        let (film, _) = render_film(&prepared, &settings, 2);
        let expected = f64::from(0.5 / PI) * 3.0 * cos;
        for p in film.pixels() {
            let got = f64::from(p[1]);
            assert!(
                (got - expected).abs() <= 1e-3 * expected,
                "{theta_deg}°: pixel {got} against {expected}"
            );
        }
    }
}

/// A finely tessellated Lambertian sphere lit from the side by a directional light: every
/// pixel whose centre sees the sphere where n·l > 0.3 is within 5 % of ρ/π · E · n·l at the
/// centre (acne would blacken pixels across the lit side), and the far side is black.
#[test]
fn a_sphere_lit_from_the_side_has_no_acne() {
    use clustrace_common::procedural::SceneBuilder;
    let mut b = SceneBuilder::default();
    let m = b.material(grey());
    b.mesh(m).sphere(Vec3::ZERO, 1.0, 256, 512);
    let desc = CameraDesc {
        world: Mat4::from_translation(Vec3::new(0.0, 0.0, 4.0)),
        yfov: 0.6,
    };
    b.camera = Some(desc);
    let mut scene = b.to_scene();
    let travel = Vec3::new(-1.0, -0.1, -0.25).normalize();
    scene.punctual_lights.push(PunctualLight::Directional {
        direction: travel,
        irradiance: Vec3::splat(2.0),
    });
    let (mut lit, mut dark) = (0, 0);
    for (i, (ray, p)) in direct_pixels(scene, &desc, (48, 48), 16).iter().enumerate() {
        // The ray's hit on the unit sphere, if it hits well inside the silhouette.
        let b = ray.origin.dot(ray.dir);
        let disc = b * b - (ray.origin.length_squared() - 1.0);
        if disc < 0.1 || p[3] < 1.0 {
            continue;
        }
        let n = (ray.origin + ray.dir * (-b - disc.sqrt())).normalize();
        let n_dot_l = n.dot(-travel);
        if n_dot_l > 0.3 {
            let expected = 0.5 / PI * 2.0 * n_dot_l;
            assert!(
                (p[1] - expected).abs() <= 0.05 * expected,
                "pixel {i}: {} against {expected} (n·l {n_dot_l})",
                p[1]
            );
            lit += 1;
        } else if n_dot_l < -0.3 {
            assert_eq!(p[1], 0.0, "pixel {i} on the far side");
            dark += 1;
        }
    }
    assert!(
        lit > 100 && dark > 100,
        "{lit} lit and {dark} dark pixels checked"
    );
}

/// Irradiance at `p` (surface normal `n`) from a uniform Lambertian polygon of radiance
/// `le`: Lambert's formula, E = le/2 · |n · Σ θ_i · ĉ_i| over the edges, θ_i the angle the
/// edge subtends at p and ĉ_i the unit normal of the plane through p and the edge.
fn polygon_irradiance(p: Vec3, n: Vec3, vertices: &[Vec3], le: f64) -> f64 {
    let mut sum = Vec3::ZERO;
    for i in 0..vertices.len() {
        let a = (vertices[i] - p).normalize();
        let b = (vertices[(i + 1) % vertices.len()] - p).normalize();
        sum += a.cross(b).normalize() * a.dot(b).clamp(-1.0, 1.0).acos();
    }
    le / 2.0 * f64::from(n.dot(sum).abs())
}

/// A Lambertian plane of albedo ρ under an emissive quad to one side, direct light only: each
/// pixel's radiance averages ρ/π · E with E from Lambert's polygon formula; the image mean
/// agrees with the closed form at the pixel centres within 1 %.
#[test]
fn a_quad_light_over_a_plane_matches_lamberts_formula() {
    let mut scene = grey_plane(10.0);
    let le = 4.0f32;
    scene.materials.push(Material {
        base_color: glam::Vec4::new(0.0, 0.0, 0.0, 1.0),
        metallic: 0.0,
        specular: 0.0,
        emissive: Vec3::splat(le),
        ..Material::default()
    });
    // The light: 0.4 × 0.4 at height 0.5, beside the camera's view, facing down.
    let quad = [
        Vec3::new(0.2, 0.5, -0.2),
        Vec3::new(0.6, 0.5, -0.2),
        Vec3::new(0.6, 0.5, 0.2),
        Vec3::new(0.2, 0.5, 0.2),
    ];
    scene.push_flat_triangle([quad[0], quad[1], quad[2]], 1);
    scene.push_flat_triangle([quad[0], quad[2], quad[3]], 1);
    assert!(
        scene.geometric_normal(2).y < 0.0,
        "the light faces the plane"
    );
    let desc = scene.cameras[0];
    let (mut got, mut expected) = (0.0f64, 0.0f64);
    let pixels = direct_pixels(scene, &desc, (16, 16), 256);
    for (ray, px) in &pixels {
        let p = ray.origin + ray.dir * (-ray.origin.y / ray.dir.y);
        expected += f64::from(0.5 / PI) * polygon_irradiance(p, Vec3::Y, &quad, f64::from(le));
        got += f64::from(px[1]);
    }
    let n = pixels.len() as f64;
    let (got, expected) = (got / n, expected / n);
    assert!(expected > 0.05, "the light must matter: {expected}");
    assert!(
        (got - expected).abs() < 0.01 * expected,
        "mean radiance {got} against Lambert's {expected}"
    );
}
