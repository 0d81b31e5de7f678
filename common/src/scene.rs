//! The scene as the renderer sees it: world-space triangles with their shading attributes,
//! materials, textures, cameras and punctual lights. Loaded from glTF by
//! [`crate::gltf_load`] or built in memory by [`crate::procedural`].

use glam::{Vec2, Vec3};

use crate::camera::CameraDesc;
use crate::material::{Material, SurfacePoint};
use crate::texture::Texture;

/// A punctual light of `KHR_lights_punctual`, in world space, intensity in the
/// extension's units (candela for point and spot lights, lux for directional lights).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PunctualLight {
    /// Emits in every direction from a point.
    Point {
        /// World position.
        position: Vec3,
        /// Colour times intensity.
        intensity: Vec3,
    },
    /// A point light restricted to a cone with smooth falloff.
    Spot {
        /// World position.
        position: Vec3,
        /// Unit direction the spot points to.
        direction: Vec3,
        /// Colour times intensity.
        intensity: Vec3,
        /// Cosine of the inner cone angle (full intensity inside).
        cos_inner: f32,
        /// Cosine of the outer cone angle (zero outside).
        cos_outer: f32,
    },
    /// Parallel light from infinitely far away.
    Directional {
        /// Unit direction the light travels in.
        direction: Vec3,
        /// Colour times illuminance.
        irradiance: Vec3,
    },
}

/// A renderable scene. Triangle `i` has positions `positions[i]`, shading normals
/// `normals[i]`, texture coordinates `uvs[i]` and material `materials[material_of[i]]`.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    /// Vertex positions of each triangle, counter-clockwise seen from the front.
    pub positions: Vec<[Vec3; 3]>,
    /// Shading normals at the vertices (the geometric normal where the file has none).
    pub normals: Vec<[Vec3; 3]>,
    /// Texture coordinates of set 0 (zero where the file has none).
    pub uvs: Vec<[Vec2; 3]>,
    /// Material index of each triangle.
    pub material_of: Vec<u32>,
    /// Materials.
    pub materials: Vec<Material>,
    /// Textures, decoded to linear floats.
    pub textures: Vec<Texture>,
    /// Perspective cameras, in the order of the file's camera nodes.
    pub cameras: Vec<CameraDesc>,
    /// Punctual lights.
    pub punctual_lights: Vec<PunctualLight>,
}

/// Everything shading needs to know about a hit point.
#[derive(Clone, Copy, Debug)]
pub struct HitPoint {
    /// World position.
    pub p: Vec3,
    /// Unit geometric normal (front side by winding).
    pub ng: Vec3,
    /// Unit shading normal, on the same side as `ng`.
    pub ns: Vec3,
    /// Texture coordinates.
    pub uv: Vec2,
    /// The material's values there.
    pub surface: SurfacePoint,
    /// Whether the back face of an emitter emits too.
    pub double_sided: bool,
}

/// The value at barycentrics `(b1, b2)` of a triangle whose vertices carry `[a, b, c]`,
/// `a b0 + b b1 + c b2` in that order (so every attribute of a point rounds the same way
/// wherever it is read).
#[inline]
fn blend<T>([a, b, c]: [T; 3], b1: f32, b2: f32) -> T
where
    T: std::ops::Mul<f32, Output = T> + std::ops::Add<Output = T>,
{
    let b0 = 1.0 - b1 - b2;
    a * b0 + b * b1 + c * b2
}

/// What a light sample needs to know about a point on an emitter ([`Scene::light_point`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LightPoint {
    /// World position.
    pub p: Vec3,
    /// Unit geometric normal (front side by winding).
    pub ng: Vec3,
    /// Emitted radiance.
    pub emission: Vec3,
    /// Whether the back face emits too.
    pub double_sided: bool,
}

impl Scene {
    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.positions.len()
    }

    /// The axis-aligned bounds of all triangles as (min, max); zero-size at the origin when
    /// the scene is empty.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for t in &self.positions {
            for p in t {
                lo = lo.min(*p);
                hi = hi.max(*p);
            }
        }
        if lo.x > hi.x {
            (Vec3::ZERO, Vec3::ZERO)
        } else {
            (lo, hi)
        }
    }

    /// How finely float32 resolves the scene where it lies: the spacing of float32 values
    /// at the scene's farthest coordinate from the origin, over the scene's largest extent.
    /// `None` for an empty or point-sized scene.
    pub fn relative_resolution(&self) -> Option<f32> {
        let (lo, hi) = self.bounds();
        let extent = (hi - lo).max_element();
        if extent <= 0.0 || !extent.is_finite() {
            return None;
        }
        let far = lo.abs().max(hi.abs()).max_element();
        let spacing = f32::from_bits(far.to_bits() + 1) - far;
        Some(spacing / extent)
    }

    /// The unit geometric normal of triangle `prim` (zero for a degenerate triangle).
    pub fn geometric_normal(&self, prim: u32) -> Vec3 {
        let [a, b, c] = self.positions[prim as usize];
        (b - a).cross(c - a).normalize_or_zero()
    }

    /// Asks the memory system for what [`Scene::hit_point`] will read of triangle `prim`:
    /// its positions, normals, texture coordinates and material index, four arrays that a
    /// wavefront's hits reach in no order. Only a hint (`prefetcht0`); out of range, nothing.
    #[inline]
    pub fn prefetch_hit(&self, prim: u32) {
        use mem_prefetch::prefetch_read_data;
        let i = prim as usize;
        let (Some(p), Some(n), Some(uv), Some(m)) = (
            self.positions.get(i),
            self.normals.get(i),
            self.uvs.get(i),
            self.material_of.get(i),
        ) else {
            return;
        };
        // Each entry may straddle two cache lines: ask for its first and its last byte.
        fn both_ends<T: bytemuck::Pod>(v: &T) {
            let bytes = bytemuck::bytes_of(v);
            prefetch_read_data::<_, 3>(&bytes[0]);
            prefetch_read_data::<_, 3>(&bytes[bytes.len() - 1]);
        }
        both_ends(p);
        both_ends(n);
        both_ends(uv);
        prefetch_read_data::<_, 3>(m);
    }

    /// The point of triangle `prim` at barycentrics `(b1, b2)` with its attributes.
    pub fn hit_point(&self, prim: u32, b1: f32, b2: f32) -> HitPoint {
        let i = prim as usize;
        let p = blend(self.positions[i], b1, b2);
        let ng = self.geometric_normal(prim);
        let ns = blend(self.normals[i], b1, b2).normalize_or_zero();
        let ns = if ns == Vec3::ZERO || !ns.is_finite() {
            ng
        } else if ns.dot(ng) < 0.0 {
            -ns
        } else {
            ns
        };
        let uv = blend(self.uvs[i], b1, b2);
        let material = &self.materials[self.material_of[i] as usize];
        HitPoint {
            p,
            ng,
            ns,
            uv,
            surface: material.at(uv, &self.textures),
            double_sided: material.double_sided,
        }
    }

    /// What a light sample needs of the point of emitting triangle `prim` at barycentrics
    /// `(b1, b2)`: [`Scene::hit_point`]'s position, geometric normal, emission and
    /// double-sidedness, the same bits, without the shading normal, the texture coordinates
    /// (unless the emission is textured) and the rest of the material.
    pub fn light_point(&self, prim: u32, b1: f32, b2: f32) -> LightPoint {
        let i = prim as usize;
        let material = &self.materials[self.material_of[i] as usize];
        let uv = match material.emissive_tex {
            Some(_) => blend(self.uvs[i], b1, b2),
            None => Vec2::ZERO,
        };
        LightPoint {
            p: blend(self.positions[i], b1, b2),
            ng: self.geometric_normal(prim),
            emission: material.emission_at(uv, &self.textures),
            double_sided: material.double_sided,
        }
    }

    /// Appends a triangle with flat normals and zero texture coordinates.
    pub fn push_flat_triangle(&mut self, tri: [Vec3; 3], material: u32) {
        let n = (tri[1] - tri[0]).cross(tri[2] - tri[0]).normalize_or_zero();
        self.positions.push(tri);
        self.normals.push([n; 3]);
        self.uvs.push([Vec2::ZERO; 3]);
        self.material_of.push(material);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A light sample's point is the hit point's position, geometric normal, emission and
    /// sidedness, bit for bit, on plain and textured emitters and on a non-emitter.
    #[test]
    fn light_points_are_the_hit_points_bits() {
        use crate::texture::{Texture, TextureRef, Wrap};
        use glam::Vec4;
        let mut scene = Scene::default();
        scene.textures.push(Texture {
            width: 3,
            height: 2,
            texels: (0..6)
                .map(|i| Vec4::new(0.1 * i as f32, 0.7 - 0.1 * i as f32, 0.3, 1.0))
                .collect(),
            wrap_s: Wrap::Repeat,
            wrap_t: Wrap::MirroredRepeat,
        });
        let emitter = |tex: Option<TextureRef>, double_sided| Material {
            emissive: Vec3::new(2.0, 1.5, 0.25),
            emissive_tex: tex,
            double_sided,
            ..Material::default()
        };
        scene.materials = vec![
            emitter(None, false),
            emitter(
                Some(TextureRef {
                    index: 0,
                    transform: [[0.5, 0.2, 0.1], [-0.3, 1.5, 0.25]],
                }),
                true,
            ),
            Material::default(),
        ];
        for m in 0..3u32 {
            let tri = [
                Vec3::new(0.3 * m as f32, -1.0, 2.0),
                Vec3::new(1.7, 0.2 + m as f32, -0.4),
                Vec3::new(-0.9, 1.1, 0.6 * m as f32),
            ];
            scene.push_flat_triangle(tri, m);
            scene.uvs[m as usize] = [
                Vec2::new(0.1, 0.9),
                Vec2::new(1.4, -0.3),
                Vec2::new(0.6, 0.2),
            ];
        }
        let mut k = 0u32;
        for prim in 0..3 {
            for _ in 0..200 {
                k += 1;
                let b1 = (k.wrapping_mul(2_654_435_761) >> 8) as f32 / (1u32 << 24) as f32;
                let b2 = (1.0 - b1) * ((k.wrapping_mul(40_503) >> 4) % 4096) as f32 / 4096.0;
                let hp = scene.hit_point(prim, b1, b2);
                let lp = scene.light_point(prim, b1, b2);
                let bits = |v: Vec3| v.to_array().map(f32::to_bits);
                assert_eq!(bits(lp.p), bits(hp.p), "prim {prim} at ({b1}, {b2})");
                assert_eq!(bits(lp.ng), bits(hp.ng));
                assert_eq!(bits(lp.emission), bits(hp.surface.emission));
                assert_eq!(lp.double_sided, hp.double_sided);
            }
        }
        // The textured emitter's emission varies over the triangle: the texture is read.
        let a = scene.light_point(1, 0.1, 0.1).emission;
        let b = scene.light_point(1, 0.8, 0.1).emission;
        assert_ne!(a, b);
        assert_eq!(scene.light_point(2, 0.3, 0.3).emission, Vec3::ZERO);
    }

    #[test]
    fn prefetching_a_hit_out_of_range_does_nothing() {
        let mut scene = Scene::default();
        scene.prefetch_hit(0);
        scene.push_flat_triangle([Vec3::ZERO, Vec3::X, Vec3::Y], 0);
        // Arrays of unequal length (a scene being built) are no reason to panic either.
        scene.uvs.clear();
        for prim in [0, 1, u32::MAX] {
            scene.prefetch_hit(prim);
        }
    }
}
