//! Materials: glTF's metallic-roughness model with emission, and what a surface point reads
//! from its textures.
//!
//! Fallbacks for what glTF allows and clustrace does not render (each warned about once per
//! material at load): alpha blending and masking render opaque, transmission and volume
//! render as the opaque base material, normal and occlusion maps are ignored, unlit
//! materials render as diffuse, `KHR_materials_ior` keeps the default dielectric F0 of 0.04;
//! of `KHR_materials_specular` only `specularFactor` is used (0 makes a dielectric purely
//! Lambertian, as the white-furnace tests need).

use glam::{Vec2, Vec3, Vec4};

use crate::texture::{Texture, TextureRef, srgb_to_linear};

/// The smallest GGX α: roughness 0 renders as a near-mirror of α = 1e-3 so that every lobe
/// keeps a finite pdf and MIS stays valid.
pub const MIN_ALPHA: f32 = 1e-3;

/// A material as loaded, factors and textures.
#[derive(Clone, Debug)]
pub struct Material {
    /// The material's name (for messages).
    pub name: String,
    /// Linear base colour factor, RGBA.
    pub base_color: Vec4,
    /// Base colour texture (sRGB-decoded at load).
    pub base_color_tex: Option<TextureRef>,
    /// Metallic factor in [0, 1].
    pub metallic: f32,
    /// Perceptual roughness factor in [0, 1].
    pub roughness: f32,
    /// Metallic (blue) and roughness (green) texture.
    pub metallic_roughness_tex: Option<TextureRef>,
    /// Emitted radiance factor, emissive strength included.
    pub emissive: Vec3,
    /// Emissive texture (sRGB-decoded at load).
    pub emissive_tex: Option<TextureRef>,
    /// Whether the back face emits too.
    pub double_sided: bool,
    /// `KHR_materials_specular` specularFactor: scales the dielectric F0 (0.04) and F90 (1).
    pub specular: f32,
}

impl Default for Material {
    /// The glTF specification's default material: white, metallic 1, roughness 1.
    fn default() -> Self {
        Material {
            name: "default".into(),
            base_color: Vec4::ONE,
            base_color_tex: None,
            metallic: 1.0,
            roughness: 1.0,
            metallic_roughness_tex: None,
            emissive: Vec3::ZERO,
            emissive_tex: None,
            double_sided: false,
            specular: 1.0,
        }
    }
}

/// What the BSDF and the emitter need at one surface point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    /// Linear base colour.
    pub base_color: Vec3,
    /// Metallic in [0, 1].
    pub metallic: f32,
    /// Perceptual roughness in [0, 1].
    pub roughness: f32,
    /// Emitted radiance.
    pub emission: Vec3,
    /// Dielectric specular factor (`KHR_materials_specular`).
    pub specular: f32,
}

impl Material {
    /// Whether this material emits light anywhere.
    pub fn is_emissive(&self) -> bool {
        self.emissive.max_element() > 0.0
    }

    /// How many textures a shading point of this material reads (0 to 3).
    pub fn texture_count(&self) -> u32 {
        let emissive = self.is_emissive() && self.emissive_tex.is_some();
        u32::from(self.base_color_tex.is_some())
            + u32::from(self.metallic_roughness_tex.is_some())
            + u32::from(emissive)
    }

    /// The radiance the material emits at texture coordinates `uv` (zero where it does not
    /// emit): [`Material::at`]'s `emission`, for a light sample, which needs nothing else.
    pub fn emission_at(&self, uv: Vec2, textures: &[Texture]) -> Vec3 {
        if !self.is_emissive() {
            return Vec3::ZERO;
        }
        let texel = self.emissive_tex.map_or(Vec3::ONE, |r| {
            textures[r.index as usize].sample(r.apply(uv)).truncate()
        });
        self.emissive * texel
    }

    /// The material's values at texture coordinates `uv`.
    pub fn at(&self, uv: Vec2, textures: &[Texture]) -> SurfacePoint {
        let read =
            |r: &Option<TextureRef>| r.map(|r| textures[r.index as usize].sample(r.apply(uv)));
        let base = self.base_color * read(&self.base_color_tex).unwrap_or(Vec4::ONE);
        let mr = read(&self.metallic_roughness_tex).unwrap_or(Vec4::ONE);
        SurfacePoint {
            base_color: base.truncate().clamp(Vec3::ZERO, Vec3::ONE),
            metallic: (self.metallic * mr.z).clamp(0.0, 1.0),
            roughness: (self.roughness * mr.y).clamp(0.0, 1.0),
            emission: self.emission_at(uv, textures),
            specular: self.specular.clamp(0.0, 1.0),
        }
    }
}

/// Decodes an sRGB-encoded texel in place (colour textures only; alpha stays linear).
pub fn decode_srgb(texel: Vec4) -> Vec4 {
    Vec4::new(
        srgb_to_linear(texel.x),
        srgb_to_linear(texel.y),
        srgb_to_linear(texel.z),
        texel.w,
    )
}
