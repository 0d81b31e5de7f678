//! Loading glTF 2.0 scenes (`.gltf` with external or embedded buffers, and `.glb`) into a
//! [`Scene`]: the default scene (or the first), node hierarchies with TRS or matrix
//! transforms, triangles, strips and fans (points and lines skipped with a warning),
//! positions, normals and texture coordinates (sparse and normalized accessors through the
//! `gltf` reader), metallic-roughness materials with emission, perspective cameras and
//! `KHR_lights_punctual`.
//!
//! Every accessor is checked against its buffer before it is read, every index against the
//! vertex count and every position for finiteness: a bad file gives an [`Error`] naming the
//! file and the element, never a panic. What a file may make the loader read (URIs) and
//! allocate (sizes, counts) is checked first, by [`crate::gltf_guard`].

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use glam::{Mat3, Mat4, Vec2, Vec3, Vec4};
use gltf::mesh::Mode;

use crate::camera::CameraDesc;
use crate::error::{Error, Result};
use crate::gltf_guard::{self, LoadLimits};
use crate::material::{Material, decode_srgb};
use crate::scene::{PunctualLight, Scene};
use crate::texture::{Texture, TextureRef, Wrap};

/// A loaded scene with the warnings the load produced (one per unsupported feature and
/// material, each also logged).
#[derive(Debug)]
pub struct Loaded {
    /// The scene.
    pub scene: Scene,
    /// What was not supported and how it was rendered instead.
    pub warnings: Vec<String>,
}

struct Loader<'a> {
    path: &'a Path,
    buffers: Vec<gltf::buffer::Data>,
    images: Vec<gltf::image::Data>,
    scene: Scene,
    warnings: BTreeSet<String>,
    /// (glTF texture index, sRGB) → index into `scene.textures`.
    texture_map: HashMap<(usize, bool), u32>,
    /// glTF material index (None = default) → index into `scene.materials`.
    material_map: HashMap<Option<usize>, u32>,
    limits: LoadLimits,
}

/// Deepest node hierarchy read: deeper is refused (the recursion would exhaust the stack,
/// and a cycle would never end).
pub const MAX_NODE_DEPTH: u32 = 256;

/// Loads the glTF or GLB file at `path` within the default [`LoadLimits`].
pub fn load(path: &Path) -> Result<Loaded> {
    load_with(path, &LoadLimits::default())
}

/// Loads the glTF or GLB file at `path` within `limits`.
pub fn load_with(path: &Path, limits: &LoadLimits) -> Result<Loaded> {
    gltf_guard::check_file_size(path, limits)?;
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let base = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    load_bytes(path, base, &bytes, limits)
}

/// Loads the glTF or GLB document `bytes`, named `path` in messages, whose relative URIs
/// are read from the folder `base` (within the rules of [`crate::gltf_guard`]).
pub fn load_bytes(path: &Path, base: &Path, bytes: &[u8], limits: &LoadLimits) -> Result<Loaded> {
    let gltf_err = |e: gltf::Error| Error::Gltf {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let unchecked = gltf::Gltf::from_slice_without_validation(bytes).map_err(gltf_err)?;
    gltf_guard::check_before_validation(path, &unchecked.document)?;
    let gltf = match gltf::Gltf::from_slice(bytes) {
        Err(gltf::Error::Validation(errors)) if only_quantization_unsupported(&errors) => {
            // KHR_mesh_quantization is not known to the gltf crate: accept it and dequantize
            // attributes ourselves (see `read_attribute`).
            gltf::Gltf::from_slice_without_validation(bytes).map_err(gltf_err)?
        }
        other => other.map_err(gltf_err)?,
    };
    gltf_guard::check_buffers(path, base, &gltf.document, limits)?;
    let buffers = gltf::import_buffers(&gltf.document, Some(base), gltf.blob.clone())
        .map_err(|e| buffer_error(path, base, &gltf.document, e))?;
    gltf_guard::check_images(path, base, &gltf.document, &buffers, limits)?;
    let images = gltf::import_images(&gltf.document, Some(base), &buffers).map_err(gltf_err)?;
    let mut loader = Loader {
        path,
        buffers,
        images,
        scene: Scene::default(),
        warnings: BTreeSet::new(),
        texture_map: HashMap::new(),
        material_map: HashMap::new(),
        limits: *limits,
    };
    let document = &gltf.document;
    for ext in document.extensions_required() {
        if !gltf::json::extensions::ENABLED_EXTENSIONS.contains(&ext)
            && ext != "KHR_mesh_quantization"
        {
            loader.warn(format!(
                "required extension {ext} is not supported: rendered without it"
            ));
        }
    }
    let Some(gscene) = document
        .default_scene()
        .or_else(|| document.scenes().next())
    else {
        loader.warn("the file has no scene: nothing to render".to_string());
        return Ok(loader.finish());
    };
    for node in gscene.nodes() {
        loader.visit(&node, Mat4::IDENTITY, 0)?;
    }
    Ok(loader.finish())
}

/// Whether the only validation errors are "KHR_mesh_quantization is unsupported".
fn only_quantization_unsupported(
    errors: &[(gltf::json::Path, gltf::json::validation::Error)],
) -> bool {
    !errors.is_empty()
        && errors.iter().all(|(path, e)| {
            path.as_str().starts_with("extensionsRequired")
                && matches!(e, gltf::json::validation::Error::Unsupported)
        })
}

/// An error for buffers that could not be loaded, naming each external buffer that is
/// missing or shorter than its declared length.
fn buffer_error(path: &Path, base: &Path, document: &gltf::Document, e: gltf::Error) -> Error {
    let mut problems = Vec::new();
    for buffer in document.buffers() {
        if let gltf::buffer::Source::Uri(uri) = buffer.source()
            && !uri.starts_with("data:")
        {
            let file = base.join(uri);
            match std::fs::metadata(&file) {
                Err(err) => problems.push(format!("buffer {} ({uri}): {err}", buffer.index())),
                Ok(m) if (m.len() as usize) < buffer.length() => problems.push(format!(
                    "buffer {} ({uri}): {} bytes, shorter than its byteLength {}",
                    buffer.index(),
                    m.len(),
                    buffer.length()
                )),
                Ok(_) => {}
            }
        }
    }
    let message = if problems.is_empty() {
        format!("cannot load buffers: {e}")
    } else {
        problems.join("; ")
    };
    Error::Gltf {
        path: path.to_path_buf(),
        message,
    }
}

/// Decodes one component of an accessor (glTF's normalized-integer rules).
fn component(data: &[u8], ty: gltf::accessor::DataType, normalized: bool) -> f32 {
    use gltf::accessor::DataType as D;
    match (ty, normalized) {
        (D::F32, _) => f32::from_le_bytes([data[0], data[1], data[2], data[3]]),
        (D::I8, true) => (f32::from(data[0] as i8) / 127.0).max(-1.0),
        (D::U8, true) => f32::from(data[0]) / 255.0,
        (D::I16, true) => (f32::from(i16::from_le_bytes([data[0], data[1]])) / 32767.0).max(-1.0),
        (D::U16, true) => f32::from(u16::from_le_bytes([data[0], data[1]])) / 65535.0,
        (D::I8, false) => f32::from(data[0] as i8),
        (D::U8, false) => f32::from(data[0]),
        (D::I16, false) => f32::from(i16::from_le_bytes([data[0], data[1]])),
        (D::U16, false) => f32::from(u16::from_le_bytes([data[0], data[1]])),
        (D::U32, _) => u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as f32,
    }
}

fn wrap(mode: gltf::texture::WrappingMode) -> Wrap {
    match mode {
        gltf::texture::WrappingMode::Repeat => Wrap::Repeat,
        gltf::texture::WrappingMode::MirroredRepeat => Wrap::MirroredRepeat,
        gltf::texture::WrappingMode::ClampToEdge => Wrap::ClampToEdge,
    }
}

/// Converts decoded image data to linear RGBA floats (before any sRGB decoding).
fn texels(image: &gltf::image::Data) -> Option<Vec<Vec4>> {
    use gltf::image::Format;
    // (channels, bytes per channel): 1 = u8, 2 = u16 (both normalized), 4 = f32.
    let (channels, bytes) = match image.format {
        Format::R8 => (1, 1),
        Format::R8G8 => (2, 1),
        Format::R8G8B8 => (3, 1),
        Format::R8G8B8A8 => (4, 1),
        Format::R16 => (1, 2),
        Format::R16G16 => (2, 2),
        Format::R16G16B16 => (3, 2),
        Format::R16G16B16A16 => (4, 2),
        Format::R32G32B32FLOAT => (3, 4),
        Format::R32G32B32A32FLOAT => (4, 4),
    };
    let channel = |t: &[u8], i: usize| -> f32 {
        let b = &t[i * bytes..];
        match bytes {
            1 => f32::from(b[0]) / 255.0,
            2 => f32::from(u16::from_le_bytes([b[0], b[1]])) / 65535.0,
            _ => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        }
    };
    // Grey and grey-alpha images spread over RGB, as glTF samples them.
    let v: Vec<Vec4> = image
        .pixels
        .chunks_exact(channels * bytes)
        .map(|t| {
            let f = |i| channel(t, i);
            match channels {
                1 => Vec4::new(f(0), f(0), f(0), 1.0),
                2 => Vec4::new(f(0), f(0), f(0), f(1)),
                3 => Vec4::new(f(0), f(1), f(2), 1.0),
                _ => Vec4::new(f(0), f(1), f(2), f(3)),
            }
        })
        .collect();
    (v.len() == image.width as usize * image.height as usize && !v.is_empty()).then_some(v)
}

impl Loader<'_> {
    fn warn(&mut self, message: String) {
        if self.warnings.insert(message.clone()) {
            tracing::warn!("{}: {message}", self.path.display());
        }
    }

    fn invalid(&self, what: String) -> Error {
        Error::InvalidScene {
            path: self.path.to_path_buf(),
            what,
        }
    }

    fn finish(mut self) -> Loaded {
        if self.scene.materials.is_empty() {
            self.scene.materials.push(Material::default());
        }
        Loaded {
            scene: self.scene,
            warnings: self.warnings.into_iter().collect(),
        }
    }

    fn visit(&mut self, node: &gltf::Node, parent: Mat4, depth: u32) -> Result<()> {
        if depth >= MAX_NODE_DEPTH {
            return Err(self.invalid(format!(
                "node {}: the node hierarchy is deeper than {MAX_NODE_DEPTH} (or a cycle)",
                node.index()
            )));
        }
        let local = Mat4::from_cols_array_2d(&node.transform().matrix());
        let world = parent * local;
        if !world.is_finite() {
            return Err(self.invalid(format!("node {}: transform is not finite", node.index())));
        }
        if let Some(mesh) = node.mesh() {
            self.add_mesh(&mesh, world)?;
        }
        if let Some(camera) = node.camera() {
            match camera.projection() {
                gltf::camera::Projection::Perspective(p) => {
                    let yfov = p.yfov();
                    if yfov.is_nan() || yfov <= 0.0 || yfov >= std::f32::consts::PI {
                        return Err(self.invalid(format!(
                            "camera {}: yfov {yfov} is not in (0, π)",
                            camera.index()
                        )));
                    }
                    self.scene.cameras.push(CameraDesc {
                        world: world_without_scale(world),
                        yfov,
                    });
                }
                gltf::camera::Projection::Orthographic(_) => {
                    self.warn(format!(
                        "camera {}: orthographic cameras are not supported: skipped",
                        camera.index()
                    ));
                }
            }
        }
        if let Some(light) = node.light() {
            self.add_light(&light, world);
        }
        for child in node.children() {
            self.visit(&child, world, depth + 1)?;
        }
        Ok(())
    }

    fn add_light(&mut self, light: &gltf::khr_lights_punctual::Light, world: Mat4) {
        use gltf::khr_lights_punctual::Kind;
        let intensity = Vec3::from(light.color()) * light.intensity();
        let position = world.transform_point3(Vec3::ZERO);
        let direction = world.transform_vector3(-Vec3::Z).normalize_or_zero();
        if light.range().is_some() {
            self.warn(format!(
                "light {}: range is ignored (lights fall off with the inverse square)",
                light.index()
            ));
        }
        let l = match light.kind() {
            Kind::Point => PunctualLight::Point {
                position,
                intensity,
            },
            Kind::Spot {
                inner_cone_angle,
                outer_cone_angle,
            } => PunctualLight::Spot {
                position,
                direction,
                intensity,
                cos_inner: inner_cone_angle.cos(),
                cos_outer: outer_cone_angle.cos(),
            },
            Kind::Directional => PunctualLight::Directional {
                direction,
                irradiance: intensity,
            },
        };
        self.scene.punctual_lights.push(l);
    }

    /// Checks that `accessor` can be read in full from its buffer view and buffer.
    fn check_accessor(&self, what: &str, accessor: &gltf::Accessor) -> Result<()> {
        let name = format!("{what} (accessor {})", accessor.index());
        if accessor.count() == 0 {
            return Err(self.invalid(format!("{name}: count is 0")));
        }
        let check_view =
            |view: &gltf::buffer::View, offset: usize, count: usize, size: usize| -> Result<()> {
                let stride = view.stride().unwrap_or(size);
                if stride < size {
                    return Err(self.invalid(format!(
                        "{name}: byte stride {stride} is smaller than the element size {size}"
                    )));
                }
                let data_len = self
                    .buffers
                    .get(view.buffer().index())
                    .map_or(0, |b| b.0.len());
                let view_end = view.offset().checked_add(view.length());
                let need = stride
                    .checked_mul(count - 1)
                    .and_then(|x| x.checked_add(size))
                    .and_then(|x| x.checked_add(offset));
                match (view_end, need) {
                (Some(end), Some(need)) if end <= data_len && need <= view.length() => Ok(()),
                _ => Err(self.invalid(format!(
                    "{name}: reads past the end of buffer {} (truncated or missing buffer data)",
                    view.buffer().index()
                ))),
            }
            };
        if let Some(view) = accessor.view() {
            check_view(&view, accessor.offset(), accessor.count(), accessor.size())?;
        } else if accessor.sparse().is_none() {
            return Err(self.invalid(format!(
                "{name}: has neither a buffer view nor sparse values"
            )));
        }
        if let Some(sparse) = accessor.sparse() {
            let n = sparse.count();
            if n == 0 || n > accessor.count() {
                return Err(self.invalid(format!(
                    "{name}: sparse count {n} is not in 1..={}",
                    accessor.count()
                )));
            }
            let idx = sparse.indices();
            check_view(&idx.view(), idx.offset(), n, idx.index_type().size())?;
            let vals = sparse.values();
            check_view(&vals.view(), vals.offset(), n, accessor.size())?;
        }
        Ok(())
    }

    /// Reads a float attribute of `dims` components, whatever its component type (floats,
    /// normalized or plain integers as `KHR_mesh_quantization` allows), sparse or not. The
    /// accessor must have passed [`Loader::check_accessor`].
    fn read_attribute(
        &self,
        what: &str,
        accessor: &gltf::Accessor,
        dims: usize,
    ) -> Result<Vec<[f32; 4]>> {
        let found = accessor.dimensions().multiplicity();
        if found != dims {
            return Err(self.invalid(format!(
                "{what} (accessor {}): has {found} components, expected {dims}",
                accessor.index()
            )));
        }
        let ty = accessor.data_type();
        let size = ty.size();
        let normalized = accessor.normalized();
        let view_bytes = |view: &gltf::buffer::View| {
            let data = &self.buffers[view.buffer().index()].0;
            &data[view.offset()..view.offset() + view.length()]
        };
        let element = |bytes: &[u8], at: usize| {
            let mut v = [0f32; 4];
            for (k, c) in v.iter_mut().enumerate().take(dims) {
                *c = component(&bytes[at + k * size..], ty, normalized);
            }
            v
        };
        let mut out = vec![[0f32; 4]; accessor.count()];
        if let Some(view) = accessor.view() {
            let bytes = view_bytes(&view);
            let stride = view.stride().unwrap_or(size * dims);
            for (i, v) in out.iter_mut().enumerate() {
                *v = element(bytes, accessor.offset() + i * stride);
            }
        }
        if let Some(sparse) = accessor.sparse() {
            let idx = sparse.indices();
            let idx_bytes = view_bytes(&idx.view());
            let isize = idx.index_type().size();
            let vals = sparse.values();
            let val_bytes = view_bytes(&vals.view());
            for k in 0..sparse.count() {
                let at = idx.offset() + k * isize;
                let i = match isize {
                    1 => usize::from(idx_bytes[at]),
                    2 => usize::from(u16::from_le_bytes([idx_bytes[at], idx_bytes[at + 1]])),
                    _ => u32::from_le_bytes([
                        idx_bytes[at],
                        idx_bytes[at + 1],
                        idx_bytes[at + 2],
                        idx_bytes[at + 3],
                    ]) as usize,
                };
                let slot = out.get_mut(i).ok_or_else(|| {
                    self.invalid(format!(
                        "{what} (accessor {}): sparse index {i} is out of range",
                        accessor.index()
                    ))
                })?;
                *slot = element(val_bytes, vals.offset() + k * size * dims);
            }
        }
        Ok(out)
    }

    fn add_mesh(&mut self, mesh: &gltf::Mesh, world: Mat4) -> Result<()> {
        let normal_matrix = Mat3::from_mat4(world).inverse().transpose();
        let flip = world.determinant() < 0.0;
        for primitive in mesh.primitives() {
            let label = format!("mesh {} primitive {}", mesh.index(), primitive.index());
            let mode = primitive.mode();
            if !matches!(
                mode,
                Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
            ) {
                self.warn(format!(
                    "{label}: {mode:?} primitives are not rendered: skipped"
                ));
                continue;
            }
            for (semantic, accessor) in primitive.attributes() {
                if matches!(
                    semantic,
                    gltf::Semantic::Positions
                        | gltf::Semantic::Normals
                        | gltf::Semantic::TexCoords(0)
                ) {
                    self.check_accessor(&format!("{label} {semantic:?}"), &accessor)?;
                }
            }
            if let Some(indices) = primitive.indices() {
                self.check_accessor(&format!("{label} indices"), &indices)?;
                // The gltf reader panics on other index types (files loaded without
                // validation, as KHR_mesh_quantization ones are, can have them).
                use gltf::accessor::{DataType, Dimensions};
                if !matches!(
                    indices.data_type(),
                    DataType::U8 | DataType::U16 | DataType::U32
                ) || indices.dimensions() != Dimensions::Scalar
                {
                    return Err(self.invalid(format!(
                        "{label} indices (accessor {}): must be unsigned integer scalars",
                        indices.index()
                    )));
                }
            }
            // The triangle budget, from the counts, before any vertex is read.
            let corners = primitive.indices().map_or_else(
                || {
                    primitive
                        .get(&gltf::Semantic::Positions)
                        .map_or(0, |a| a.count())
                },
                |i| i.count(),
            ) as u64;
            let triangles = match mode {
                Mode::Triangles => corners / 3,
                _ => corners.saturating_sub(2),
            };
            let vertices = primitive.attributes().map(|(_, a)| a.count() as u64).max();
            let total = self.scene.positions.len() as u64 + triangles;
            if total > self.limits.max_triangles
                || vertices.unwrap_or(0) > 3 * self.limits.max_triangles
            {
                return Err(self.invalid(format!(
                    "{label}: {triangles} triangles ({} vertices) would bring the scene to {total}, over the limit of {} (--max-triangles)",
                    vertices.unwrap_or(0),
                    self.limits.max_triangles
                )));
            }
            let attribute = |sem: &gltf::Semantic| {
                primitive
                    .attributes()
                    .find(|(k, _)| k == sem)
                    .map(|(_, a)| a)
            };
            let position_accessor = attribute(&gltf::Semantic::Positions)
                .ok_or_else(|| self.invalid(format!("{label}: has no POSITION attribute")))?;
            let positions: Vec<Vec3> = self
                .read_attribute(&format!("{label} POSITION"), &position_accessor, 3)?
                .into_iter()
                .map(|v| Vec3::new(v[0], v[1], v[2]))
                .collect();
            if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
                return Err(self.invalid(format!(
                    "{label}: position {i} is not finite ({})",
                    positions[i]
                )));
            }
            let normals: Option<Vec<Vec3>> = match attribute(&gltf::Semantic::Normals) {
                Some(a) => Some(
                    self.read_attribute(&format!("{label} NORMAL"), &a, 3)?
                        .into_iter()
                        .map(|v| Vec3::new(v[0], v[1], v[2]))
                        .collect(),
                ),
                None => None,
            };
            let uvs: Option<Vec<Vec2>> = match attribute(&gltf::Semantic::TexCoords(0)) {
                Some(a) => Some(
                    self.read_attribute(&format!("{label} TEXCOORD_0"), &a, 2)?
                        .into_iter()
                        .map(|v| Vec2::new(v[0], v[1]))
                        .collect(),
                ),
                None => None,
            };
            let buffers = &self.buffers;
            let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| d.0.as_slice()));
            let vertex_count = positions.len();
            if normals.as_ref().is_some_and(|n| n.len() != vertex_count)
                || uvs.as_ref().is_some_and(|u| u.len() != vertex_count)
            {
                return Err(self.invalid(format!(
                    "{label}: attribute counts differ from the POSITION count {vertex_count}"
                )));
            }
            let indices: Vec<u32> = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None if primitive.indices().is_some() => {
                    return Err(self.invalid(format!("{label}: indices cannot be read")));
                }
                None => (0..vertex_count as u32).collect(),
            };
            if let Some(&bad) = indices.iter().find(|&&i| i as usize >= vertex_count) {
                return Err(self.invalid(format!(
                    "{label}: index {bad} is out of range (vertex count {vertex_count})"
                )));
            }
            let triangles = triangle_list(mode, &indices);
            let material = self.material(primitive.material())?;
            let world_p: Vec<Vec3> = positions
                .iter()
                .map(|&p| world.transform_point3(p))
                .collect();
            for [a, b, c] in triangles {
                let [a, b, c] = if flip { [a, c, b] } else { [a, b, c] };
                let tri = [
                    world_p[a as usize],
                    world_p[b as usize],
                    world_p[c as usize],
                ];
                if !tri.iter().all(|p| p.is_finite()) {
                    return Err(
                        self.invalid(format!("{label}: a transformed position is not finite"))
                    );
                }
                let ng = (tri[1] - tri[0]).cross(tri[2] - tri[0]).normalize_or_zero();
                let shading = |i: u32| {
                    normals
                        .as_ref()
                        .map(|n| (normal_matrix * n[i as usize]).normalize_or_zero())
                        .filter(|n| n.is_finite() && *n != Vec3::ZERO)
                        .unwrap_or(ng)
                };
                let uv = |i: u32| uvs.as_ref().map_or(Vec2::ZERO, |u| u[i as usize]);
                self.scene.positions.push(tri);
                self.scene
                    .normals
                    .push([shading(a), shading(b), shading(c)]);
                self.scene.uvs.push([uv(a), uv(b), uv(c)]);
                self.scene.material_of.push(material);
            }
        }
        Ok(())
    }

    fn texture(
        &mut self,
        info: Option<gltf::texture::Info>,
        srgb: bool,
        material: &str,
    ) -> Result<Option<TextureRef>> {
        let Some(info) = info else { return Ok(None) };
        let mut transform = TextureRef::IDENTITY;
        let mut tex_coord = info.tex_coord();
        if let Some(t) = info.texture_transform() {
            transform = TextureRef::transform_matrix(t.offset(), t.rotation(), t.scale());
            tex_coord = t.tex_coord().unwrap_or(tex_coord);
        }
        if tex_coord != 0 {
            self.warn(format!("material {material}: texture coordinate set {tex_coord} is not supported: set 0 is used"));
        }
        let texture = info.texture();
        let key = (texture.index(), srgb);
        if let Some(&index) = self.texture_map.get(&key) {
            return Ok(Some(TextureRef { index, transform }));
        }
        let image_index = texture.source().index();
        let image = self.images.get(image_index).ok_or_else(|| {
            self.invalid(format!(
                "texture {}: image {image_index} is missing",
                texture.index()
            ))
        })?;
        let mut data = texels(image).ok_or_else(|| {
            self.invalid(format!(
                "image {image_index}: pixel data does not match its size"
            ))
        })?;
        if srgb {
            data.iter_mut().for_each(|t| *t = decode_srgb(*t));
        }
        let sampler = texture.sampler();
        let index = self.scene.textures.len() as u32;
        self.scene.textures.push(Texture {
            width: image.width,
            height: image.height,
            texels: data,
            wrap_s: wrap(sampler.wrap_s()),
            wrap_t: wrap(sampler.wrap_t()),
        });
        self.texture_map.insert(key, index);
        Ok(Some(TextureRef { index, transform }))
    }

    fn material(&mut self, m: gltf::Material) -> Result<u32> {
        if let Some(&i) = self.material_map.get(&m.index()) {
            return Ok(i);
        }
        let name = m.name().map_or_else(
            || format!("{}", m.index().map_or(-1, |i| i as i64)),
            |n| format!("'{n}'"),
        );
        let unsupported = [
            (
                m.alpha_mode() != gltf::material::AlphaMode::Opaque,
                "alpha blending/masking",
                "rendered opaque",
            ),
            (
                m.transmission().is_some(),
                "KHR_materials_transmission",
                "rendered opaque",
            ),
            (
                m.volume().is_some(),
                "KHR_materials_volume",
                "rendered as a surface",
            ),
            (
                m.normal_texture().is_some(),
                "normal texture",
                "interpolated normals used",
            ),
            (
                m.occlusion_texture().is_some(),
                "occlusion texture",
                "ignored (occlusion is traced)",
            ),
            (
                m.unlit(),
                "KHR_materials_unlit",
                "rendered as a lit surface",
            ),
            (
                m.specular().is_some(),
                "KHR_materials_specular",
                "default dielectric F0 0.04 used",
            ),
            (
                m.ior().is_some_and(|ior| ior != 1.5),
                "KHR_materials_ior",
                "default dielectric F0 0.04 used",
            ),
            (
                m.pbr_specular_glossiness().is_some(),
                "KHR_materials_pbrSpecularGlossiness",
                "metallic-roughness values used",
            ),
        ];
        for (present, feature, fallback) in unsupported {
            if present {
                self.warn(format!(
                    "material {name}: {feature} is not supported: {fallback}"
                ));
            }
        }
        if let Some(others) = m.extensions() {
            for key in others.keys() {
                self.warn(format!("material {name}: {key} is not supported: ignored"));
            }
        }
        let pbr = m.pbr_metallic_roughness();
        let strength = m.emissive_strength().unwrap_or(1.0);
        let material = Material {
            name: name.clone(),
            base_color: Vec4::from(pbr.base_color_factor()),
            base_color_tex: self.texture(pbr.base_color_texture(), true, &name)?,
            metallic: pbr.metallic_factor(),
            roughness: pbr.roughness_factor(),
            metallic_roughness_tex: self.texture(pbr.metallic_roughness_texture(), false, &name)?,
            emissive: Vec3::from(m.emissive_factor()) * strength,
            emissive_tex: self.texture(m.emissive_texture(), true, &name)?,
            double_sided: m.double_sided(),
            specular: m.specular().map_or(1.0, |sp| sp.specular_factor()),
        };
        let finite = material.base_color.is_finite()
            && material.metallic.is_finite()
            && material.roughness.is_finite()
            && material.emissive.is_finite()
            && material.specular.is_finite();
        if !finite || material.emissive.min_element() < 0.0 {
            return Err(self.invalid(format!(
                "material {name}: a factor is not finite or is negative"
            )));
        }
        let index = self.scene.materials.len() as u32;
        self.scene.materials.push(material);
        self.material_map.insert(m.index(), index);
        Ok(index)
    }
}

/// The rotation and translation of a camera node's transform (glTF cameras ignore scale).
fn world_without_scale(world: Mat4) -> Mat4 {
    let (_, rotation, translation) = world.to_scale_rotation_translation();
    Mat4::from_rotation_translation(rotation.normalize(), translation)
}

/// Triangle vertex indices of a triangle list, strip or fan.
fn triangle_list(mode: Mode, indices: &[u32]) -> Vec<[u32; 3]> {
    match mode {
        Mode::Triangles => indices
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect(),
        Mode::TriangleStrip => (0..indices.len().saturating_sub(2))
            .map(|i| {
                let (a, b, c) = (indices[i], indices[i + 1], indices[i + 2]);
                if i % 2 == 0 { [a, b, c] } else { [b, a, c] }
            })
            .collect(),
        Mode::TriangleFan => (1..indices.len().saturating_sub(1))
            .map(|i| [indices[0], indices[i], indices[i + 1]])
            .collect(),
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_and_fans_become_triangles_with_consistent_winding() {
        assert_eq!(
            triangle_list(Mode::TriangleStrip, &[0, 1, 2, 3]),
            vec![[0, 1, 2], [2, 1, 3]]
        );
        assert_eq!(
            triangle_list(Mode::TriangleFan, &[0, 1, 2, 3]),
            vec![[0, 1, 2], [0, 2, 3]]
        );
        assert_eq!(
            triangle_list(Mode::Triangles, &[0, 1, 2, 3]),
            vec![[0, 1, 2]]
        );
    }
}
