//! What a scene uses, listed at load (`render --verbose`, `scene.features` in the stats), so
//! that a reader sees which code paths a render can skip: no emitters and no background (a
//! black image, nothing traced), no GGX lobe (no GGX evaluation), no textures (no lookups).

use std::collections::BTreeSet;
use std::f32::consts::PI;

use serde::Serialize;

use crate::bsdf::specular_f90;
use crate::light::luminance;
use crate::sampling::triangle_area;
use crate::scene::Scene;

/// Roughness below which a material with a GGX lobe counts as smooth (glossy to mirror).
pub const SMOOTH_ROUGHNESS: f32 = 0.2;

/// The features of a scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SceneFeatures {
    /// Triangles that emit (positive emitted power).
    pub emissive_triangles: u64,
    /// Their total emitted power (π · area · luminance, twice for double-sided ones).
    pub emissive_power: f64,
    /// `KHR_lights_punctual` lights.
    pub punctual_lights: u64,
    /// Distinct textures the triangles' materials read.
    pub textures_used: u64,
    /// Materials used by triangles that have a GGX lobe (specular factor or metallic above 0).
    pub specular_materials: u64,
    /// Of those, the ones with roughness below [`SMOOTH_ROUGHNESS`].
    pub smooth_specular_materials: u64,
    /// Materials used by triangles that are purely Lambertian (no GGX lobe).
    pub diffuse_only_materials: u64,
    /// Triangles whose material is double-sided.
    pub double_sided_triangles: u64,
}

impl SceneFeatures {
    /// The features of `scene`.
    pub fn of(scene: &Scene) -> SceneFeatures {
        let mut f = SceneFeatures {
            punctual_lights: scene.punctual_lights.len() as u64,
            ..SceneFeatures::default()
        };
        let used: BTreeSet<u32> = scene.material_of.iter().copied().collect();
        let mut textures = BTreeSet::new();
        for &m in &used {
            let Some(mat) = scene.materials.get(m as usize) else {
                continue;
            };
            for t in [
                mat.base_color_tex,
                mat.metallic_roughness_tex,
                mat.emissive_tex,
            ]
            .into_iter()
            .flatten()
            {
                textures.insert(t.index);
            }
            if specular_f90(mat.specular, mat.metallic) > 0.0 {
                f.specular_materials += 1;
                f.smooth_specular_materials += u64::from(mat.roughness < SMOOTH_ROUGHNESS);
            } else {
                f.diffuse_only_materials += 1;
            }
        }
        f.textures_used = textures.len() as u64;
        for (tri, &m) in scene.positions.iter().zip(&scene.material_of) {
            let Some(mat) = scene.materials.get(m as usize) else {
                continue;
            };
            f.double_sided_triangles += u64::from(mat.double_sided);
            if mat.is_emissive() {
                let sides = if mat.double_sided { 2.0 } else { 1.0 };
                let l = luminance(mat.emissive);
                let power = f64::from(PI * triangle_area(tri[0], tri[1], tri[2]) * l * sides);
                if power.is_finite() && power > 0.0 {
                    f.emissive_triangles += 1;
                    f.emissive_power += power;
                }
            }
        }
        f
    }

    /// One line for the log.
    pub fn summary(&self) -> String {
        format!(
            "{} emissive triangles (power {:.3}), {} punctual lights, {} textures used, {} specular materials ({} smooth), {} diffuse-only, {} double-sided triangles",
            self.emissive_triangles,
            self.emissive_power,
            self.punctual_lights,
            self.textures_used,
            self.specular_materials,
            self.smooth_specular_materials,
            self.diffuse_only_materials,
            self.double_sided_triangles
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural;

    #[test]
    fn the_cornell_box_has_one_light_and_no_textures() {
        let f = SceneFeatures::of(&procedural::cornell_box().to_scene());
        assert_eq!(f.emissive_triangles, 2);
        assert!(f.emissive_power > 0.0);
        assert_eq!((f.textures_used, f.punctual_lights), (0, 0));
        assert!(
            f.specular_materials > 0,
            "glTF's default specular factor is 1"
        );
        let dark = SceneFeatures::of(&procedural::furnace(0.5, 0.0).to_scene());
        assert_eq!((dark.emissive_triangles, dark.emissive_power), (0, 0.0));
    }
}
