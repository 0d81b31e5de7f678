//! Textures: decoded images as linear floats, sampled bilinearly with the glTF sampler's
//! wrap modes and an optional `KHR_texture_transform`.
//!
//! Colour textures (base colour, emissive) are stored in sRGB and decoded to linear at load;
//! data textures (metallic-roughness) are used as stored.

use glam::{Vec2, Vec4};

/// How texture coordinates outside [0, 1] are folded back (the glTF sampler's wrap modes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wrap {
    /// Repeat the image (glTF default).
    Repeat,
    /// Repeat, mirroring every other copy.
    MirroredRepeat,
    /// Clamp to the edge texel.
    ClampToEdge,
}

impl Wrap {
    fn texel(self, i: i64, n: u32) -> u32 {
        let n = i64::from(n);
        let j = match self {
            Wrap::Repeat => i.rem_euclid(n),
            Wrap::ClampToEdge => i.clamp(0, n - 1),
            Wrap::MirroredRepeat => {
                let m = i.rem_euclid(2 * n);
                if m < n { m } else { 2 * n - 1 - m }
            }
        };
        j as u32
    }
}

/// An RGBA image in linear floats with its wrap modes.
#[derive(Clone, Debug)]
pub struct Texture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// Texels, row by row from the top.
    pub texels: Vec<Vec4>,
    /// Wrap mode along u.
    pub wrap_s: Wrap,
    /// Wrap mode along v.
    pub wrap_t: Wrap,
}

impl Texture {
    /// The bilinearly filtered value at texture coordinates `uv` (glTF's convention: v down).
    /// Non-finite coordinates read texel (0, 0).
    pub fn sample(&self, uv: Vec2) -> Vec4 {
        let uv = if uv.is_finite() { uv } else { Vec2::ZERO };
        let x = uv.x * self.width as f32 - 0.5;
        let y = uv.y * self.height as f32 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        // Coordinates far outside [0, 1] are clamped before the integer conversion.
        let (x0, y0) = (x0.clamp(-1e9, 1e9) as i64, y0.clamp(-1e9, 1e9) as i64);
        let at = |i: i64, j: i64| {
            let tx = self.wrap_s.texel(i, self.width);
            let ty = self.wrap_t.texel(j, self.height);
            self.texels[(ty * self.width + tx) as usize]
        };
        let top = at(x0, y0).lerp(at(x0 + 1, y0), fx);
        let bottom = at(x0, y0 + 1).lerp(at(x0 + 1, y0 + 1), fx);
        top.lerp(bottom, fy)
    }
}

/// The sRGB transfer function's inverse: an 8-bit-style encoded value to linear.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear to sRGB-encoded, for previews.
pub fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// A reference to a texture from a material, with its coordinate transform.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TextureRef {
    /// Index into the scene's textures.
    pub index: u32,
    /// `KHR_texture_transform` as a 2×3 matrix (rows), identity when absent.
    pub transform: [[f32; 3]; 2],
}

impl TextureRef {
    /// The identity transform.
    pub const IDENTITY: [[f32; 3]; 2] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

    /// The transformed texture coordinates of `uv`.
    pub fn apply(&self, uv: Vec2) -> Vec2 {
        let m = self.transform;
        Vec2::new(
            m[0][0] * uv.x + m[0][1] * uv.y + m[0][2],
            m[1][0] * uv.x + m[1][1] * uv.y + m[1][2],
        )
    }

    /// The matrix of `KHR_texture_transform`: translation · rotation · scale.
    pub fn transform_matrix(offset: [f32; 2], rotation: f32, scale: [f32; 2]) -> [[f32; 3]; 2] {
        let (s, c) = rotation.sin_cos();
        [
            [c * scale[0], s * scale[1], offset[0]],
            [-s * scale[0], c * scale[1], offset[1]],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(wrap: Wrap) -> Texture {
        Texture {
            width: 2,
            height: 1,
            texels: vec![Vec4::ZERO, Vec4::ONE],
            wrap_s: wrap,
            wrap_t: wrap,
        }
    }

    #[test]
    fn wrap_modes_fold_coordinates() {
        assert_eq!(Wrap::Repeat.texel(-1, 4), 3);
        assert_eq!(Wrap::Repeat.texel(5, 4), 1);
        assert_eq!(Wrap::ClampToEdge.texel(-3, 4), 0);
        assert_eq!(Wrap::ClampToEdge.texel(9, 4), 3);
        assert_eq!(Wrap::MirroredRepeat.texel(4, 4), 3);
        assert_eq!(Wrap::MirroredRepeat.texel(-1, 4), 0);
        // Texel centres read back exactly.
        assert_eq!(
            checker(Wrap::Repeat).sample(Vec2::new(0.75, 0.5)),
            Vec4::ONE
        );
        assert_eq!(
            checker(Wrap::ClampToEdge).sample(Vec2::new(1.75, 0.5)),
            Vec4::ONE
        );
        assert_eq!(
            checker(Wrap::Repeat).sample(Vec2::new(f32::NAN, 0.5)),
            checker(Wrap::Repeat).sample(Vec2::ZERO)
        );
    }

    #[test]
    fn texture_transform_matches_the_extension() {
        // The extension's example: offset (0.5, 0), rotation 0, scale (2, 2).
        let r = TextureRef {
            index: 0,
            transform: TextureRef::transform_matrix([0.5, 0.0], 0.0, [2.0, 2.0]),
        };
        assert_eq!(r.apply(Vec2::new(0.25, 0.25)), Vec2::new(1.0, 0.5));
        let rot = TextureRef {
            index: 0,
            transform: TextureRef::transform_matrix(
                [0.0, 0.0],
                std::f32::consts::FRAC_PI_2,
                [1.0, 1.0],
            ),
        };
        let p = rot.apply(Vec2::new(1.0, 0.0));
        assert!((p - Vec2::new(0.0, -1.0)).length() < 1e-6);
    }

    #[test]
    fn srgb_roundtrip() {
        for i in 0..=10 {
            let c = i as f32 / 10.0;
            assert!((linear_to_srgb(srgb_to_linear(c)) - c).abs() < 1e-5);
        }
    }
}
