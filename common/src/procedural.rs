//! Scenes made by code: the bundled Cornell box (written out as glTF by
//! `clustrace scene cornell`), the white furnace of the tests, and the scalable scenes of
//! the benchmark. Everything here is deterministic: the same call gives the same bytes.

use base64::Engine;
use glam::{Mat4, Quat, Vec2, Vec3, Vec4};
use serde_json::json;

use crate::camera::CameraDesc;
use crate::material::Material;
use crate::scene::Scene;

/// An indexed triangle mesh of one material, before it becomes glTF or a [`Scene`].
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Vertex normals.
    pub normals: Vec<Vec3>,
    /// Triangles, counter-clockwise seen from the front.
    pub indices: Vec<u32>,
    /// Index into the materials of the scene being built.
    pub material: u32,
}

impl Mesh {
    fn new(material: u32) -> Mesh {
        Mesh {
            material,
            ..Mesh::default()
        }
    }

    /// Adds the quad `a, b, c, d` (counter-clockwise seen from the front) with flat normals.
    pub fn quad(&mut self, a: Vec3, b: Vec3, c: Vec3, d: Vec3) {
        let n = (b - a).cross(c - a).normalize();
        let base = self.positions.len() as u32;
        self.positions.extend([a, b, c, d]);
        self.normals.extend([n; 4]);
        self.indices
            .extend([base, base + 1, base + 2, base, base + 2, base + 3]);
    }

    /// Adds a box of half-extents `half` centred at `center`, turned by `yaw` radians about
    /// +Y, faces outward.
    pub fn cuboid(&mut self, center: Vec3, half: Vec3, yaw: f32) {
        let m = Mat4::from_rotation_translation(Quat::from_rotation_y(yaw), center);
        let p = |x: f32, y: f32, z: f32| {
            m.transform_point3(Vec3::new(x * half.x, y * half.y, z * half.z))
        };
        self.quad(
            p(-1., -1., 1.),
            p(1., -1., 1.),
            p(1., 1., 1.),
            p(-1., 1., 1.),
        ); // +z
        self.quad(
            p(1., -1., -1.),
            p(-1., -1., -1.),
            p(-1., 1., -1.),
            p(1., 1., -1.),
        ); // -z
        self.quad(
            p(1., -1., 1.),
            p(1., -1., -1.),
            p(1., 1., -1.),
            p(1., 1., 1.),
        ); // +x
        self.quad(
            p(-1., -1., -1.),
            p(-1., -1., 1.),
            p(-1., 1., 1.),
            p(-1., 1., -1.),
        ); // -x
        self.quad(
            p(-1., 1., 1.),
            p(1., 1., 1.),
            p(1., 1., -1.),
            p(-1., 1., -1.),
        ); // +y
        self.quad(
            p(-1., -1., -1.),
            p(1., -1., -1.),
            p(1., -1., 1.),
            p(-1., -1., 1.),
        ); // -y
    }

    /// Adds a UV sphere of `rings`×`segments` quads (two triangles each) with smooth normals.
    /// It is closed: the seam's last column repeats the first one's positions bit for bit
    /// (φ = 2π is computed as φ = 0) and each pole's vertices coincide exactly (sin θ = 0),
    /// so the watertight triangle test lets no ray through.
    pub fn sphere(&mut self, center: Vec3, radius: f32, rings: u32, segments: u32) {
        let base = self.positions.len() as u32;
        for r in 0..=rings {
            let theta = std::f32::consts::PI * r as f32 / rings as f32;
            let (sin_t, cos_t) = match r {
                0 => (0.0, 1.0),
                _ if r == rings => (0.0, -1.0),
                _ => theta.sin_cos(),
            };
            for s in 0..=segments {
                let phi = 2.0 * std::f32::consts::PI * (s % segments) as f32 / segments as f32;
                let n = Vec3::new(sin_t * phi.cos(), cos_t, sin_t * phi.sin());
                self.positions.push(center + n * radius);
                self.normals.push(n);
            }
        }
        let row = segments + 1;
        for r in 0..rings {
            for s in 0..segments {
                let a = base + r * row + s;
                let (b, c, d) = (a + 1, a + row + 1, a + row);
                self.indices.extend([a, b, c, a, c, d]);
            }
        }
    }
}

/// Meshes, materials and a camera: a scene that can become glTF or a [`Scene`].
#[derive(Clone, Debug, Default)]
pub struct SceneBuilder {
    /// Meshes, one material each.
    pub meshes: Vec<Mesh>,
    /// Materials.
    pub materials: Vec<Material>,
    /// The camera.
    pub camera: Option<CameraDesc>,
}

fn diffuse(name: &str, color: Vec3) -> Material {
    Material {
        name: name.into(),
        base_color: color.extend(1.0),
        metallic: 0.0,
        roughness: 1.0,
        ..Material::default()
    }
}

impl SceneBuilder {
    /// A new, empty mesh of `material`, to fill.
    pub fn mesh(&mut self, material: u32) -> &mut Mesh {
        self.meshes.push(Mesh::new(material));
        self.meshes.last_mut().expect("just pushed")
    }

    /// Adds a material; returns its index.
    pub fn material(&mut self, m: Material) -> u32 {
        self.materials.push(m);
        (self.materials.len() - 1) as u32
    }

    /// The scene in memory, as the glTF loader would produce it.
    pub fn to_scene(&self) -> Scene {
        let mut scene = Scene {
            materials: self.materials.clone(),
            ..Scene::default()
        };
        for mesh in &self.meshes {
            for t in mesh.indices.chunks_exact(3) {
                let v = |k: usize| t[k] as usize;
                scene.positions.push([
                    mesh.positions[v(0)],
                    mesh.positions[v(1)],
                    mesh.positions[v(2)],
                ]);
                scene
                    .normals
                    .push([mesh.normals[v(0)], mesh.normals[v(1)], mesh.normals[v(2)]]);
                scene.uvs.push([Vec2::ZERO; 3]);
                scene.material_of.push(mesh.material);
            }
        }
        scene.cameras.extend(self.camera);
        scene
    }

    /// The scene as one self-contained glTF 2.0 JSON document (buffer embedded in base64).
    pub fn to_gltf(&self) -> String {
        let mut bin: Vec<u8> = Vec::new();
        let mut views = Vec::new();
        let mut accessors = Vec::new();
        let mut primitives = Vec::new();
        let mut push_view = |bin: &mut Vec<u8>, bytes: &[u8], target: u32| {
            let offset = bin.len();
            bin.extend_from_slice(bytes);
            while !bin.len().is_multiple_of(4) {
                bin.push(0);
            }
            views.push(json!({"buffer": 0, "byteOffset": offset, "byteLength": bytes.len(), "target": target}));
            views.len() - 1
        };
        for mesh in &self.meshes {
            let floats = |v: &[Vec3]| {
                v.iter()
                    .flat_map(|p| p.to_array())
                    .flat_map(f32::to_le_bytes)
                    .collect::<Vec<u8>>()
            };
            let (lo, hi) = mesh.positions.iter().fold(
                (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
                |(l, h), p| (l.min(*p), h.max(*p)),
            );
            let pv = push_view(&mut bin, &floats(&mesh.positions), 34962);
            accessors.push(json!({"bufferView": pv, "componentType": 5126, "count": mesh.positions.len(), "type": "VEC3",
                "min": lo.to_array(), "max": hi.to_array()}));
            let nv = push_view(&mut bin, &floats(&mesh.normals), 34962);
            accessors.push(json!({"bufferView": nv, "componentType": 5126, "count": mesh.normals.len(), "type": "VEC3"}));
            let idx: Vec<u8> = mesh.indices.iter().flat_map(|i| i.to_le_bytes()).collect();
            let iv = push_view(&mut bin, &idx, 34963);
            accessors.push(json!({"bufferView": iv, "componentType": 5125, "count": mesh.indices.len(), "type": "SCALAR"}));
            let a = accessors.len();
            primitives.push(json!({"attributes": {"POSITION": a - 3, "NORMAL": a - 2}, "indices": a - 1, "material": mesh.material}));
        }
        let materials: Vec<_> = self
            .materials
            .iter()
            .map(|m| {
                let strength = m.emissive.max_element();
                let mut j = json!({
                    "name": m.name,
                    "pbrMetallicRoughness": {"baseColorFactor": m.base_color.to_array(), "metallicFactor": m.metallic, "roughnessFactor": m.roughness},
                });
                let mut extensions = serde_json::Map::new();
                if strength > 1.0 {
                    j["emissiveFactor"] = json!((m.emissive / strength).to_array());
                    extensions.insert("KHR_materials_emissive_strength".into(), json!({"emissiveStrength": strength}));
                } else if strength > 0.0 {
                    j["emissiveFactor"] = json!(m.emissive.to_array());
                }
                if m.specular != 1.0 {
                    extensions.insert("KHR_materials_specular".into(), json!({"specularFactor": m.specular}));
                }
                if !extensions.is_empty() {
                    j["extensions"] = serde_json::Value::Object(extensions);
                }
                j
            })
            .collect();
        let mut nodes = vec![json!({"name": "geometry", "mesh": 0})];
        let mut cameras = Vec::new();
        if let Some(c) = self.camera {
            let (_, r, t) = c.world.to_scale_rotation_translation();
            nodes.push(json!({"name": "camera", "camera": 0, "translation": t.to_array(), "rotation": r.to_array()}));
            cameras.push(
                json!({"type": "perspective", "perspective": {"yfov": c.yfov, "znear": 0.01}}),
            );
        }
        let mut used = Vec::new();
        if self
            .materials
            .iter()
            .any(|m| m.emissive.max_element() > 1.0)
        {
            used.push("KHR_materials_emissive_strength");
        }
        if self.materials.iter().any(|m| m.specular != 1.0) {
            used.push("KHR_materials_specular");
        }
        let mut doc = json!({
            "asset": {"version": "2.0", "generator": "clustrace procedural"},
            "scene": 0,
            "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>()}],
            "nodes": nodes,
            "meshes": [{"name": "geometry", "primitives": primitives}],
            "materials": materials,
            "accessors": accessors,
            "bufferViews": views,
            "buffers": [{"byteLength": bin.len(), "uri": format!("data:application/octet-stream;base64,{}", base64::engine::general_purpose::STANDARD.encode(&bin))}],
        });
        if !cameras.is_empty() {
            doc["cameras"] = json!(cameras);
        }
        if !used.is_empty() {
            doc["extensionsUsed"] = json!(used);
        }
        let mut text = serde_json::to_string_pretty(&doc).expect("a JSON value always serializes");
        text.push('\n');
        text
    }
}

/// The Cornell box: white floor, ceiling and back wall, red left and green right walls, a
/// tall and a short box, a quad light just under the ceiling, and a camera in front of the
/// open side. The box spans x, z in [−1, 1] and y in [0, 2].
pub fn cornell_box() -> SceneBuilder {
    let mut b = SceneBuilder::default();
    let white = b.material(diffuse("white", Vec3::new(0.73, 0.73, 0.73)));
    let red = b.material(diffuse("red", Vec3::new(0.65, 0.05, 0.05)));
    let green = b.material(diffuse("green", Vec3::new(0.12, 0.45, 0.15)));
    let light = b.material(Material {
        emissive: Vec3::new(1.0, 0.75, 0.4) * 17.0,
        ..diffuse("light", Vec3::new(0.78, 0.78, 0.78))
    });
    let v = Vec3::new;
    let walls = b.mesh(white);
    walls.quad(
        v(-1., 0., 1.),
        v(1., 0., 1.),
        v(1., 0., -1.),
        v(-1., 0., -1.),
    ); // floor, up
    walls.quad(
        v(-1., 2., -1.),
        v(1., 2., -1.),
        v(1., 2., 1.),
        v(-1., 2., 1.),
    ); // ceiling, down
    walls.quad(
        v(-1., 0., -1.),
        v(1., 0., -1.),
        v(1., 2., -1.),
        v(-1., 2., -1.),
    ); // back, +z
    walls.cuboid(v(-0.33, 0.6, -0.3), v(0.3, 0.6, 0.3), 0.3); // tall box
    walls.cuboid(v(0.35, 0.3, 0.35), v(0.3, 0.3, 0.3), -0.3); // short box
    b.mesh(red).quad(
        v(-1., 0., 1.),
        v(-1., 0., -1.),
        v(-1., 2., -1.),
        v(-1., 2., 1.),
    ); // left, +x
    b.mesh(green)
        .quad(v(1., 0., -1.), v(1., 0., 1.), v(1., 2., 1.), v(1., 2., -1.)); // right, -x
    b.mesh(light).quad(
        v(-0.25, 1.99, -0.2),
        v(0.25, 1.99, -0.2),
        v(0.25, 1.99, 0.2),
        v(-0.25, 1.99, 0.2),
    ); // down
    let eye = v(0.0, 1.0, 3.9);
    b.camera = Some(CameraDesc {
        world: Mat4::from_translation(eye),
        yfov: 0.6,
    });
    b
}

/// The white furnace: a closed cube seen from inside whose walls all have diffuse albedo
/// `albedo` and emit `emission`; every pixel's expected radiance is `emission / (1 − albedo)`.
pub fn furnace(albedo: f32, emission: f32) -> SceneBuilder {
    let mut b = SceneBuilder::default();
    // specularFactor 0: a purely Lambertian glTF material, so the albedo is exactly `albedo`.
    let m = b.material(Material {
        emissive: Vec3::splat(emission),
        specular: 0.0,
        ..diffuse("furnace", Vec3::splat(albedo))
    });
    let mut mesh = Mesh::new(m);
    mesh.cuboid(Vec3::ZERO, Vec3::ONE, 0.0);
    // Turn the faces inward: the walls face the camera inside.
    for t in mesh.indices.chunks_exact_mut(3) {
        t.swap(1, 2);
    }
    mesh.normals.iter_mut().for_each(|n| *n = -*n);
    b.meshes.push(mesh);
    b.camera = Some(CameraDesc {
        world: Mat4::IDENTITY,
        yfov: 1.2,
    });
    b
}

/// The Cornell box filled with a grid of UV spheres, about `target_triangles` triangles in
/// all: the benchmark's scalable scene (same light, same camera, ever finer geometry).
pub fn cornell_spheres(target_triangles: usize) -> SceneBuilder {
    let mut b = cornell_box();
    let glossy = b.material(Material {
        name: "glossy".into(),
        base_color: Vec4::new(0.8, 0.8, 0.8, 1.0),
        metallic: 0.0,
        roughness: 0.5,
        ..Material::default()
    });
    let grid = 6u32;
    let per_sphere = (target_triangles.saturating_sub(36) / (grid * grid * grid) as usize).max(8);
    // rings × segments × 2 triangles, with segments about 2 × rings.
    let rings = ((per_sphere as f32 / 4.0).sqrt() as u32).max(2);
    let segments = ((per_sphere as f32 / (2.0 * rings as f32)).round() as u32).max(3);
    let mesh = b.mesh(glossy);
    let step = 1.6 / grid as f32;
    for i in 0..grid {
        for j in 0..grid {
            for k in 0..grid {
                let c = Vec3::new(
                    -0.8 + step * (i as f32 + 0.5),
                    0.15 + step * (j as f32 + 0.5),
                    -0.8 + step * (k as f32 + 0.5),
                );
                mesh.sphere(c, step * 0.3, rings, segments);
            }
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_grid_has_about_the_requested_size() {
        for target in [10_000usize, 1_000_000] {
            let n = cornell_spheres(target).to_scene().triangle_count();
            let ratio = n as f64 / target as f64;
            assert!((0.8..1.25).contains(&ratio), "{target}: {n}");
        }
    }

    #[test]
    fn cornell_box_is_closed_on_five_sides_and_lit() {
        let s = cornell_box().to_scene();
        assert_eq!(s.triangle_count(), 2 * (6 + 12));
        assert!(s.materials.iter().any(Material::is_emissive));
        let (lo, hi) = s.bounds();
        assert_eq!((lo, hi), (Vec3::new(-1., 0., -1.), Vec3::new(1., 2., 1.)));
    }
}
