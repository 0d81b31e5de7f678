//! Every model of ../shared/scenes loads and renders a small image with finite pixels, and
//! the loader features they exercise behave as the glTF specification says.

use std::path::{Path, PathBuf};

use clustrace_common::gltf_load;
use clustrace_coordinator::render::{Prepared, RenderSettings};
use clustrace_tests::{render_film, shared_scenes};

fn models(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for model in std::fs::read_dir(dir)
        .expect("scenes")
        .filter_map(Result::ok)
    {
        for variant in std::fs::read_dir(model.path())
            .into_iter()
            .flatten()
            .filter_map(Result::ok)
        {
            for file in std::fs::read_dir(variant.path())
                .into_iter()
                .flatten()
                .filter_map(Result::ok)
            {
                let p = file.path();
                if matches!(p.extension().and_then(|e| e.to_str()), Some("gltf" | "glb")) {
                    out.push(p);
                }
            }
        }
    }
    out.sort();
    out
}

#[test]
fn every_shared_model_loads_and_renders_finite_pixels() {
    let Some(dir) = shared_scenes() else { return };
    let all = models(&dir);
    assert!(all.len() >= 20, "found only {} models", all.len());
    for path in all {
        let loaded = match gltf_load::load(&path) {
            Ok(l) => l,
            Err(e) => panic!("{}: {e}", path.display()),
        };
        assert!(
            loaded.scene.triangle_count() > 0,
            "{}: no triangles",
            path.display()
        );
        let prepared = Prepared::new(loaded.scene);
        let settings = RenderSettings {
            width: 24,
            height: 16,
            spp: 1,
            max_depth: 3,
            background: glam::Vec3::splat(0.5),
            ..RenderSettings::default()
        };
        let (film, stats) = render_film(&prepared, &settings, 2);
        let pixels = film.pixels();
        assert!(
            pixels.iter().all(|p| p.iter().all(|c| c.is_finite())),
            "{}: non-finite pixel",
            path.display()
        );
        assert_eq!(stats.totals.nonfinite_samples, 0, "{}", path.display());
        assert!(
            pixels.iter().any(|p| p[3] > 0.0),
            "{}: the camera sees nothing",
            path.display()
        );
    }
}

#[test]
fn loader_follows_the_specification_on_the_sample_models() {
    let Some(dir) = shared_scenes() else { return };
    let load = |p: &str| gltf_load::load(&dir.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    // The same cube in three containers gives the same triangles.
    let a = load("Box/glTF/Box.gltf").scene;
    for other in ["Box/glTF-Binary/Box.glb", "Box/glTF-Embedded/Box.gltf"] {
        assert_eq!(load(other).scene.positions, a.positions, "{other}");
    }
    assert_eq!(a.triangle_count(), 12);
    // Points and lines are skipped with one warning each; triangles, strips and fans count.
    let modes = load("MeshPrimitiveModes/glTF/MeshPrimitiveModes.gltf");
    assert!(
        modes.warnings.iter().any(|w| w.contains("Points")),
        "{:?}",
        modes.warnings
    );
    assert!(modes.warnings.iter().any(|w| w.contains("Lines")));
    assert!(modes.scene.triangle_count() >= 6);
    // Instancing through nodes and the default scene.
    assert_eq!(
        load("SimpleMeshes/glTF/SimpleMeshes.gltf")
            .scene
            .triangle_count(),
        2
    );
    assert_eq!(
        load("MultipleScenes/glTF/MultipleScenes.gltf")
            .scene
            .triangle_count(),
        2
    );
    // The sparse accessor moves three vertices up.
    let sparse = load("SimpleSparseAccessor/glTF/SimpleSparseAccessor.gltf").scene;
    let (_, hi) = sparse.bounds();
    assert!(hi.y > 1.5, "sparse values not applied: {hi}");
    // Mirrored nodes flip winding: geometric normals still agree with the file's normals.
    let neg = load("NegativeScaleTest/glTF-Binary/NegativeScaleTest.glb").scene;
    assert_eq!(neg.triangle_count(), 7724);
    let agree = (0..neg.triangle_count() as u32)
        .filter(|&i| {
            let ng = neg.geometric_normal(i);
            let ns = neg.normals[i as usize][0];
            ng != glam::Vec3::ZERO && ng.dot(ns) > 0.0
        })
        .count();
    assert!(
        agree as f64 > 0.95 * neg.triangle_count() as f64,
        "only {agree} normals agree with the winding"
    );
    // Cameras: one perspective; the orthographic one is skipped with a warning.
    let cams = load("Cameras/glTF/Cameras.gltf");
    assert_eq!(cams.scene.cameras.len(), 1);
    assert!(cams.warnings.iter().any(|w| w.contains("orthographic")));
    // Emissive strength multiplies the factor.
    let em = load("EmissiveStrengthTest/glTF/EmissiveStrengthTest.gltf").scene;
    let max = em
        .materials
        .iter()
        .map(|m| m.emissive.max_element())
        .fold(0.0, f32::max);
    assert!(max > 4.0, "emissive strength not applied: {max}");
    // Texture transforms are read.
    let tt = load("TextureTransformTest/glTF/TextureTransformTest.gltf").scene;
    assert!(
        tt.materials
            .iter()
            .filter_map(|m| m.base_color_tex)
            .any(|t| t.transform != clustrace_common::texture::TextureRef::IDENTITY)
    );
    // Unsupported features warn once per feature and material.
    let alpha = load("AlphaBlendModeTest/glTF-Binary/AlphaBlendModeTest.glb");
    assert!(alpha.warnings.iter().any(|w| w.contains("alpha")));
    let unique: std::collections::BTreeSet<_> = alpha.warnings.iter().collect();
    assert_eq!(unique.len(), alpha.warnings.len());
}
