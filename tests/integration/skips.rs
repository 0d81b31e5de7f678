//! Skipping what a scene does not need: counters prove each skip, and the image does not
//! change when the skip is forced off (`no_skip`).

use clustrace_common::procedural;
use clustrace_coordinator::render::{Mode, Prepared, RenderSettings};
use clustrace_tests::render_film;

fn settings(mode: Mode, no_skip: bool) -> RenderSettings {
    RenderSettings {
        width: 24,
        height: 24,
        spp: 8,
        max_depth: 5,
        mode,
        no_skip,
        ..RenderSettings::default()
    }
}

fn rgb_bits(film: &clustrace_common::film::Film) -> Vec<u32> {
    film.pixels()
        .iter()
        .flat_map(|p| p[..3].iter().map(|v| v.to_bits()))
        .collect()
}

/// The furnace's walls are purely Lambertian (specular factor 0) and untextured: no shading
/// point evaluates GGX or reads a texture; forced off, the image is the same bits.
#[test]
fn an_all_diffuse_untextured_scene_evaluates_no_ggx_and_reads_no_texture() {
    let prepared = Prepared::new(procedural::furnace(0.5, 1.0).to_scene());
    for mode in [Mode::Classic, Mode::Clustered] {
        let (_, stats) = render_film(&prepared, &settings(mode, false), 2);
        let w = stats.totals.work;
        assert_eq!(w.ggx_points, 0, "{mode:?}: {w:?}");
        assert!(w.ggx_skipped > 1000, "{mode:?}: {w:?}");
        assert_eq!(w.texture_lookups, 0, "{mode:?}: {w:?}");
    }
    // Forced off, GGX is evaluated at every point, multiplied by zero: the same bits.
    for mode in [Mode::Classic, Mode::Clustered] {
        let (skipped, _) = render_film(&prepared, &settings(mode, false), 2);
        let (forced, stats) = render_film(&prepared, &settings(mode, true), 2);
        assert_eq!(stats.totals.work.ggx_skipped, 0, "{mode:?}");
        assert!(stats.totals.work.ggx_points > 1000, "{mode:?}");
        assert_eq!(rgb_bits(&skipped), rgb_bits(&forced), "{mode:?}");
    }
    // The Cornell box's materials have glTF's default specular lobe: GGX is evaluated.
    let cornell = Prepared::new(procedural::cornell_box().to_scene());
    let (_, stats) = render_film(&cornell, &settings(Mode::Clustered, false), 2);
    assert!(stats.totals.work.ggx_points > 0);
}

/// Nothing emits and the background is black: nothing is traced, and the image equals the
/// fully traced one (black); forced off, the same render traces every path.
#[test]
fn a_dark_scene_renders_black_without_tracing() {
    let prepared = Prepared::new(procedural::furnace(0.5, 0.0).to_scene());
    let (film, stats) = render_film(&prepared, &settings(Mode::Clustered, false), 2);
    assert_eq!(stats.totals.rays + stats.totals.shadow_rays, 0);
    assert_eq!(stats.totals.dark_scene_paths_skipped, 24 * 24 * 8);
    let (traced, traced_stats) = render_film(&prepared, &settings(Mode::Clustered, true), 2);
    assert!(traced_stats.totals.rays >= 24 * 24 * 8);
    assert_eq!(traced_stats.totals.dark_scene_paths_skipped, 0);
    assert_eq!(rgb_bits(&film), rgb_bits(&traced));
    assert!(rgb_bits(&film).iter().all(|&b| b == 0), "black");
}

/// In the Cornell box many light samples land on the light's back or behind the surface:
/// they make no shadow ray. Forced off, exactly those rays are traced, and the image is the
/// same bits.
#[test]
fn culled_light_samples_make_no_shadow_ray_and_change_nothing() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    for mode in [Mode::Classic, Mode::Wavefront, Mode::Clustered] {
        let (film, stats) = render_film(&prepared, &settings(mode, false), 2);
        let (forced, forced_stats) = render_film(&prepared, &settings(mode, true), 2);
        let skipped = stats.totals.work.shadow_rays_skipped;
        assert!(skipped > 1000, "{mode:?}: {skipped} skipped");
        assert_eq!(
            forced_stats.totals.shadow_rays,
            stats.totals.shadow_rays + skipped - forced_stats.totals.work.shadow_rays_skipped,
            "{mode:?}: forced off, the skipped shadow rays are traced"
        );
        assert_eq!(rgb_bits(&film), rgb_bits(&forced), "{mode:?}");
        assert_eq!(stats.totals.rays, forced_stats.totals.rays, "{mode:?}");
    }
}

/// Adaptive sampling takes each pixel's samples in the uniform render's order: with a target
/// of 0 no pixel stops and the image is the uniform one, bit for bit; with a real target
/// every pixel equals the uniform render at the spp where it stopped (so it is within that
/// render's noise), fewer samples are taken, and flat regions stop early.
#[test]
fn adaptive_pixels_equal_the_uniform_render_at_the_spp_where_they_stopped() {
    use clustrace_coordinator::render::adaptive::Adaptive;
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let uniform_at = |spp: u32| {
        let s = RenderSettings {
            spp,
            ..settings(Mode::Clustered, false)
        };
        render_film(&prepared, &s, 2).0
    };
    let adaptive = |target_error: f32| {
        let s = RenderSettings {
            spp: 64,
            adaptive: Some(Adaptive {
                target_error,
                min_spp: 4,
            }),
            ..settings(Mode::Clustered, false)
        };
        render_film(&prepared, &s, 2)
    };
    let bits = |f: &clustrace_common::film::Film| -> Vec<u32> {
        f.pixels().iter().flatten().map(|v| v.to_bits()).collect()
    };
    let (never, _) = adaptive(0.0);
    assert_eq!(bits(&never), bits(&uniform_at(64)));

    let (film, stats) = adaptive(0.3);
    let a = stats.totals.adaptive.expect("adaptive stats");
    assert!(a.samples_saved > 0 && a.pixels_stopped_early > 0, "{a:?}");
    assert_eq!(a.samples + a.samples_saved, 24 * 24 * 64);
    let mut by_spp = std::collections::BTreeMap::new();
    for p in 0..24 * 24 {
        by_spp
            .entry(film.samples(p))
            .or_insert_with(Vec::new)
            .push(p);
    }
    assert!(
        by_spp.len() >= 2,
        "pixels stopped at different counts: {:?}",
        by_spp.keys()
    );
    let pixels = film.pixels();
    for (spp, list) in by_spp {
        let reference = uniform_at(spp).pixels();
        for p in list {
            assert_eq!(
                pixels[p as usize], reference[p as usize],
                "pixel {p} at {spp} spp"
            );
        }
    }
}

/// Emitters of zero emission are not in the light set, so no light sample goes to them: a
/// Cornell box with one more "light" of emission 0 has the same lights, samples the same
/// points and renders the same bits.
#[test]
fn zero_emission_lights_are_never_sampled() {
    use clustrace_common::material::Material;
    let base = procedural::cornell_box().to_scene();
    let mut dim = base.clone();
    dim.materials.push(Material {
        emissive: glam::Vec3::ZERO,
        ..Material::default()
    });
    let m = (dim.materials.len() - 1) as u32;
    // Far outside the box, where no path can reach it.
    dim.push_flat_triangle(
        [
            glam::Vec3::new(50.0, 50.0, 50.0),
            glam::Vec3::new(51.0, 50.0, 50.0),
            glam::Vec3::new(50.0, 51.0, 50.0),
        ],
        m,
    );
    let (a, b) = (Prepared::new(base), Prepared::new(dim));
    assert_eq!(a.lights.len(), b.lights.len());
    let (fa, _) = render_film(&a, &settings(Mode::Clustered, false), 2);
    let (fb, _) = render_film(&b, &settings(Mode::Clustered, false), 2);
    assert_eq!(rgb_bits(&fa), rgb_bits(&fb));
}
