//! Numerical stability under stress: closed meshes let no ray out, a scene far from the
//! origin or scaled renders as it does at home (and past float32's limit is refused, not
//! rendered as garbage), degenerate geometry never puts NaN on the film, and a diffuse
//! sphere under a uniform sky matches its closed form.

use std::path::Path;

use clustrace_common::bvh::{Bvh, TraceCounters};
use clustrace_common::camera::CameraDesc;
use clustrace_common::material::Material;
use clustrace_common::procedural::{self, SceneBuilder};
use clustrace_common::ray::Ray;
use clustrace_common::rng::PathKey;
use clustrace_common::scene::Scene;
use clustrace_common::texture::{Texture, TextureRef, Wrap};
use clustrace_coordinator::bench::convergence::image_error;
use clustrace_coordinator::render::{Mode, Prepared, RenderSettings};
use clustrace_tests::render_film;
use glam::{Mat4, Vec2, Vec3};

/// Rays from inside a closed mesh (from within `radius` of `centre`), a third aimed exactly at a vertex, a third at an edge's
/// midpoint and a third at a random point of a triangle; returns how many escape.
fn escapes(tris: &[[Vec3; 3]], centre: Vec3, radius: f32, rays: u32, seed: u64) -> u32 {
    let bvh = Bvh::build(tris);
    let mut counters = TraceCounters::default();
    let mut escaped = 0;
    for i in 0..rays {
        let k = PathKey::new(seed, i, 0);
        let u = |d: u32| k.uniform(0, d) * 2.0 - 1.0;
        let origin = if i % 101 == 0 {
            centre
        } else {
            // Inside the ball of `radius` (the cube's corners are √3 out).
            centre + Vec3::new(u(0), u(1), u(2)) * (radius / 3f32.sqrt())
        };
        let tri = tris[(k.uniform(0, 3) * tris.len() as f32) as usize % tris.len()];
        let corner = (k.uniform(0, 4) * 3.0) as usize % 3;
        let target = match i % 3 {
            0 => tri[corner],
            1 => (tri[corner] + tri[(corner + 1) % 3]) * 0.5,
            _ => {
                let (a, b) = (k.uniform(0, 5), k.uniform(0, 6));
                let (a, b) = if a + b > 1.0 {
                    (1.0 - a, 1.0 - b)
                } else {
                    (a, b)
                };
                tri[0] + (tri[1] - tri[0]) * a + (tri[2] - tri[0]) * b
            }
        };
        let dir = (target - origin).normalize();
        if !dir.is_finite() {
            continue;
        }
        let ray = Ray {
            origin,
            dir,
            t_max: f32::INFINITY,
        };
        if !bvh.closest(&ray, &mut counters).is_hit() || !bvh.occluded(&ray, &mut counters) {
            escaped += 1;
        }
    }
    escaped
}

fn mesh_scene(build: impl FnOnce(&mut SceneBuilder, u32)) -> Scene {
    let mut b = SceneBuilder::default();
    let m = b.material(Material::default());
    build(&mut b, m);
    b.to_scene()
}

/// A million rays out of each of a UV sphere, a turned cube and the shared Box model, through
/// their vertices and shared edges: none escapes.
#[test]
fn no_ray_escapes_a_closed_mesh_through_its_vertices_or_edges() {
    let sphere = mesh_scene(|b, m| b.mesh(m).sphere(Vec3::new(0.3, -0.2, 0.1), 1.0, 24, 48));
    assert_eq!(
        escapes(
            &sphere.positions,
            Vec3::new(0.3, -0.2, 0.1),
            0.6,
            1_000_000,
            1
        ),
        0
    );
    let cube = mesh_scene(|b, m| {
        b.mesh(m)
            .cuboid(Vec3::new(5.0, 1.0, -2.0), Vec3::new(1.0, 0.5, 2.0), 0.3)
    });
    assert_eq!(
        escapes(
            &cube.positions,
            Vec3::new(5.0, 1.0, -2.0),
            0.4,
            1_000_000,
            2
        ),
        0
    );
    let shared =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/scenes/Box/glTF-Binary/Box.glb");
    if !shared.is_file() {
        eprintln!(
            "skipped the shared Box model: {} is absent",
            shared.display()
        );
        return;
    }
    let boxed = clustrace_common::gltf_load::load(&shared)
        .expect("Box.glb")
        .scene;
    let (lo, hi) = boxed.bounds();
    let centre = (lo + hi) * 0.5;
    let radius = (hi - lo).min_element() * 0.4;
    assert_eq!(escapes(&boxed.positions, centre, radius, 1_000_000, 3), 0);
}

/// `scene` moved by `m` (a translation and a uniform scale): positions, cameras and punctual
/// lights; directions and normals do not change.
fn transformed(scene: &Scene, m: Mat4) -> Scene {
    let mut s = scene.clone();
    for t in &mut s.positions {
        *t = t.map(|p| m.transform_point3(p));
    }
    for c in &mut s.cameras {
        c.world = m * c.world;
    }
    s
}

fn cornell_settings(seed: u64) -> RenderSettings {
    RenderSettings {
        width: 32,
        height: 32,
        spp: 128,
        max_depth: 5,
        seed,
        mode: Mode::Clustered,
        ..RenderSettings::default()
    }
}

/// The Cornell box translated by 1e3, 1e4 and 3e4 units and scaled by 1e-3 and 1e3, its
/// camera moved with it, renders the image it renders at home within half its own noise (the
/// error between two seeds at home) and without bias; at 1e5 and 1e7 units float32 resolves
/// the box too coarsely (1e5 gave a mean bias of −0.066) and the render is refused with an
/// error that says so.
#[test]
fn far_from_the_origin_or_scaled_the_image_stays_within_noise_and_past_the_limit_is_refused() {
    let home = procedural::cornell_box().to_scene();
    let render = |scene: Scene, seed: u64| {
        let (film, stats) = render_film(&Prepared::new(scene), &cornell_settings(seed), 2);
        assert_eq!(stats.totals.nonfinite_samples, 0);
        film.pixels()
    };
    let reference = render(home.clone(), 0);
    let noise = image_error(&render(home.clone(), 1), &reference).rel_rmse;
    assert!(noise > 0.01, "the noise level must be measurable: {noise}");
    for (name, m) in [
        (
            "translated by 1e3",
            Mat4::from_translation(Vec3::new(1e3, -1e3, 1e3)),
        ),
        (
            "translated by 1e4",
            Mat4::from_translation(Vec3::splat(1e4)),
        ),
        (
            "translated by 3e4",
            Mat4::from_translation(Vec3::splat(3e4)),
        ),
        ("scaled by 1e-3", Mat4::from_scale(Vec3::splat(1e-3))),
        ("scaled by 1e3", Mat4::from_scale(Vec3::splat(1e3))),
        (
            "scaled by 1e3 and translated by 1e6",
            Mat4::from_translation(Vec3::splat(1e6)) * Mat4::from_scale(Vec3::splat(1e3)),
        ),
    ] {
        let moved = render(transformed(&home, m), 0);
        let e = image_error(&moved, &reference);
        assert!(
            e.rel_rmse < 0.5 * noise && e.bias.abs() < 0.01,
            "{name}: relative RMSE {:.4} against a noise of {noise:.4}, bias {:+.4}",
            e.rel_rmse,
            e.bias
        );
    }
    for offset in [1e5f32, 1e7] {
        let far = Prepared::new(transformed(
            &home,
            Mat4::from_translation(Vec3::splat(offset)),
        ));
        let err = cornell_settings(0)
            .validate(&far.scene)
            .expect_err("must be refused");
        let msg = err.to_string();
        assert!(
            msg.contains("float32") && msg.contains("from the origin"),
            "offset {offset}: {msg}"
        );
    }
}

/// Zero-area, collinear and duplicate-vertex triangles, zero-length shading normals and NaN
/// and infinite texture coordinates in the Cornell box: every mode renders, no sample is
/// non-finite and the film holds only finite values.
#[test]
fn degenerate_triangles_normals_and_uvs_never_reach_the_film_as_nan() {
    let mut scene = procedural::cornell_box().to_scene();
    let p = Vec3::new(0.0, 1.0, 0.0);
    for tri in [
        [p, p, p],
        [p, p + Vec3::X * 0.3, p + Vec3::X * 0.6],
        [p, p, p + Vec3::Z * 0.4],
        [p - Vec3::X * 1e-30, p, p + Vec3::Y * 1e-30],
    ] {
        scene.positions.push(tri);
        scene.normals.push([Vec3::ZERO; 3]);
        scene.uvs.push([Vec2::NAN; 3]);
        scene.material_of.push(0);
    }
    // A texture on the walls' material, so the non-finite UVs are sampled.
    scene.textures.push(Texture {
        width: 2,
        height: 2,
        texels: vec![
            glam::Vec4::ONE,
            glam::Vec4::splat(0.5),
            glam::Vec4::splat(0.2),
            glam::Vec4::ONE,
        ],
        wrap_s: Wrap::Repeat,
        wrap_t: Wrap::MirroredRepeat,
    });
    for m in &mut scene.materials {
        m.base_color_tex = Some(TextureRef {
            index: 0,
            transform: TextureRef::IDENTITY,
        });
    }
    // Zero-length normals and non-finite UVs on visible walls.
    for i in 0..6 {
        scene.normals[i] = [Vec3::ZERO, Vec3::NAN, Vec3::ZERO];
        scene.uvs[i] = [Vec2::NAN, Vec2::INFINITY, Vec2::NEG_INFINITY];
    }
    for mode in [Mode::Classic, Mode::Wavefront, Mode::Clustered] {
        let settings = RenderSettings {
            mode,
            ..cornell_settings(0)
        };
        let (film, stats) = render_film(&Prepared::new(scene.clone()), &settings, 2);
        assert_eq!(stats.totals.nonfinite_samples, 0, "{mode:?}");
        assert!(
            stats.totals.work.texture_lookups > 0,
            "{mode:?}: the texture is read"
        );
        let pixels = film.pixels();
        assert!(pixels.iter().flatten().all(|v| v.is_finite()), "{mode:?}");
        assert!(
            pixels.iter().any(|p| p[0] > 0.0),
            "{mode:?}: the box is lit"
        );
    }
}

/// Samples whose radiance overflows to infinity (a light of emission f32::MAX) are counted
/// and left out:
/// the film stays finite.
#[test]
fn non_finite_samples_are_counted_and_never_accumulated() {
    let mut scene = procedural::cornell_box().to_scene();
    for m in &mut scene.materials {
        if m.emissive.max_element() > 0.0 {
            m.emissive = Vec3::splat(f32::MAX);
        }
    }
    let settings = RenderSettings {
        spp: 1,
        ..cornell_settings(0)
    };
    let (film, stats) = render_film(&Prepared::new(scene), &settings, 2);
    assert!(
        stats.totals.nonfinite_samples > 0,
        "the overflow must happen"
    );
    assert!(film.pixels().iter().flatten().all(|v| v.is_finite()));
}

/// A Lambertian sphere of albedo a under a uniform sky of radiance L, lit by nothing else:
/// every point of a convex object sees only sky, so its radiance is a·L exactly (cosine
/// sampling makes each sample's estimate a·L, without noise), and the sky is L. The sphere
/// is finely tessellated: on a coarse one (32 rings) about one sample in 4000 is lost, a
/// direction cosine-sampled about the smooth normal that dips under its flat facet and
/// re-enters the sphere (the shading-normal terminator, not a numerical fault).
#[test]
fn a_diffuse_sphere_under_a_uniform_sky_has_radiance_albedo_times_sky() {
    let (albedo, sky) = (0.6f32, 2.0f32);
    let mut b = SceneBuilder::default();
    let m = b.material(Material {
        base_color: Vec3::splat(albedo).extend(1.0),
        metallic: 0.0,
        specular: 0.0,
        ..Material::default()
    });
    b.mesh(m).sphere(Vec3::ZERO, 1.0, 128, 256);
    b.camera = Some(CameraDesc {
        world: Mat4::from_translation(Vec3::new(0.0, 0.0, 4.0)),
        yfov: 0.7,
    });
    let settings = RenderSettings {
        width: 32,
        height: 32,
        spp: 8,
        max_depth: 8,
        background: Vec3::splat(sky),
        ..RenderSettings::default()
    };
    let (film, _) = render_film(&Prepared::new(b.to_scene()), &settings, 2);
    let (mut on, mut off) = (0, 0);
    for p in film.pixels() {
        let expected = match p[3] {
            1.0 => albedo * sky,
            0.0 => sky,
            _ => continue,
        };
        for c in &p[..3] {
            assert!(
                (c - expected).abs() < 1e-4 * expected,
                "pixel {p:?}, expected {expected}"
            );
        }
        if p[3] == 1.0 { on += 1 } else { off += 1 }
    }
    assert!(
        on > 100 && off > 100,
        "{on} pixels on the sphere, {off} of sky"
    );
}
