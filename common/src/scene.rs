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
        let b0 = 1.0 - b1 - b2;
        let [a, b, c] = self.positions[i];
        let p = a * b0 + b * b1 + c * b2;
        let ng = self.geometric_normal(prim);
        let [na, nb, nc] = self.normals[i];
        let ns = (na * b0 + nb * b1 + nc * b2).normalize_or_zero();
        let ns = if ns == Vec3::ZERO || !ns.is_finite() {
            ng
        } else if ns.dot(ng) < 0.0 {
            -ns
        } else {
            ns
        };
        let [ua, ub, uc] = self.uvs[i];
        let uv = ua * b0 + ub * b1 + uc * b2;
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
