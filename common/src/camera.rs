//! The pinhole camera: a glTF perspective camera placed by its node, or a default one framing
//! the scene's bounds. The image aspect comes from the output resolution.

use glam::{Mat4, Vec3};

use crate::ray::Ray;

/// A perspective camera as the scene describes it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraDesc {
    /// The camera node's world transform (the camera looks down its −Z, up is +Y).
    pub world: Mat4,
    /// Vertical field of view in radians.
    pub yfov: f32,
}

impl CameraDesc {
    /// A camera looking at the centre of the bounds from above, in front and to the right
    /// (direction (1, 0.6, 1.4) from the centre), fitting their bounding sphere in a 40°
    /// vertical field of view; oblique, so that a plane along any axis is seen face-on
    /// enough.
    pub fn framing(lo: Vec3, hi: Vec3) -> CameraDesc {
        let center = (lo + hi) * 0.5;
        let radius = ((hi - lo).length() * 0.5).max(1e-3);
        let yfov = 40f32.to_radians();
        let distance = radius / (yfov * 0.5).sin();
        let back = Vec3::new(1.0, 0.6, 1.4).normalize();
        let eye = center + back * distance;
        let right = Vec3::Y.cross(back).normalize();
        let up = back.cross(right);
        // Columns: the camera's +X, +Y and +Z (it looks down −Z), then its position.
        CameraDesc {
            world: Mat4::from_cols(
                right.extend(0.0),
                up.extend(0.0),
                back.extend(0.0),
                eye.extend(1.0),
            ),
            yfov,
        }
    }
}

/// A camera ready to generate rays for a `width`×`height` image.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    origin: Vec3,
    right: Vec3,
    up: Vec3,
    forward: Vec3,
    width: u32,
    height: u32,
    tan_half_y: f32,
    aspect: f32,
}

impl Camera {
    /// The camera of `desc` for an image of `width`×`height` pixels.
    pub fn new(desc: &CameraDesc, width: u32, height: u32) -> Camera {
        let m = desc.world;
        Camera {
            origin: m.transform_point3(Vec3::ZERO),
            right: m.transform_vector3(Vec3::X).normalize(),
            up: m.transform_vector3(Vec3::Y).normalize(),
            forward: m.transform_vector3(-Vec3::Z).normalize(),
            width,
            height,
            tan_half_y: (desc.yfov * 0.5).tan(),
            aspect: width as f32 / height as f32,
        }
    }

    /// The ray through image position `(x, y)` in pixels from the top-left corner.
    pub fn ray(&self, x: f32, y: f32) -> Ray {
        let sx = (2.0 * x / self.width as f32 - 1.0) * self.tan_half_y * self.aspect;
        let sy = (1.0 - 2.0 * y / self.height as f32) * self.tan_half_y;
        let dir = (self.forward + self.right * sx + self.up * sy).normalize();
        Ray {
            origin: self.origin,
            dir,
            t_max: f32::INFINITY,
        }
    }
}
