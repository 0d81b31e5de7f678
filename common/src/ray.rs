//! Rays and hits as plain data, the unit of work that stages queue and backends trace, and
//! the robust offset that spawns a ray off a surface without a fixed epsilon.

use glam::Vec3;

/// A ray with its parametric interval `[0, t_max]`; origins are already offset off surfaces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    /// Where the ray starts.
    pub origin: Vec3,
    /// The direction, unit length.
    pub dir: Vec3,
    /// The farthest accepted hit distance (infinity for closest-hit rays to nowhere).
    pub t_max: f32,
}

/// No primitive: the value of [`Hit::prim`] for a miss.
pub const NO_HIT: u32 = u32::MAX;

/// The closest hit of a ray: distance, primitive and barycentrics of the hit point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Hit distance along the ray.
    pub t: f32,
    /// Index of the triangle in the scene, or [`NO_HIT`].
    pub prim: u32,
    /// Barycentric coordinate of the second vertex.
    pub u: f32,
    /// Barycentric coordinate of the third vertex.
    pub v: f32,
}

impl Default for Hit {
    fn default() -> Self {
        Hit::MISS
    }
}

impl Hit {
    /// The result of a ray that hit nothing.
    pub const MISS: Hit = Hit {
        t: f32::INFINITY,
        prim: NO_HIT,
        u: 0.0,
        v: 0.0,
    };

    /// Whether the ray hit a triangle.
    pub fn is_hit(&self) -> bool {
        self.prim != NO_HIT
    }

    /// Whether a hit at `t` on triangle `prim` replaces this one: it is nearer, or as near
    /// on a smaller primitive id (the tie rule every traversal shares). A NaN `t` never does.
    #[inline(always)]
    pub fn yields_to(&self, t: f32, prim: u32) -> bool {
        t <= self.t && (t < self.t || prim < self.prim)
    }
}

/// Offsets `p` along the geometric normal `n` so that a ray leaving on the side of `n` does
/// not hit the surface it starts on (Wächter and Binder, Ray Tracing Gems, chapter 6): the
/// offset is a number of float ulps in integer space, growing with the magnitude of `p`, and
/// a small absolute offset near the origin.
pub fn offset_ray_origin(p: Vec3, n: Vec3) -> Vec3 {
    const ORIGIN: f32 = 1.0 / 32.0;
    const FLOAT_SCALE: f32 = 1.0 / 65536.0;
    const INT_SCALE: f32 = 256.0;
    let of_i = [
        (INT_SCALE * n.x) as i32,
        (INT_SCALE * n.y) as i32,
        (INT_SCALE * n.z) as i32,
    ];
    let shift = |c: f32, o: i32| {
        let bits = c.to_bits() as i32;
        f32::from_bits((if c < 0.0 { bits - o } else { bits + o }) as u32)
    };
    let p_i = Vec3::new(
        shift(p.x, of_i[0]),
        shift(p.y, of_i[1]),
        shift(p.z, of_i[2]),
    );
    let pick = |c: f32, ci: f32, nc: f32| {
        if c.abs() < ORIGIN {
            c + FLOAT_SCALE * nc
        } else {
            ci
        }
    };
    Vec3::new(
        pick(p.x, p_i.x, n.x),
        pick(p.y, p_i.y, n.y),
        pick(p.z, p_i.z, n.z),
    )
}

/// A ray from surface point `p` (geometric normal `ng`) in direction `dir`, offset to the
/// side `dir` leaves on.
pub fn spawn_ray(p: Vec3, ng: Vec3, dir: Vec3) -> Ray {
    let n = if ng.dot(dir) < 0.0 { -ng } else { ng };
    Ray {
        origin: offset_ray_origin(p, n),
        dir,
        t_max: f32::INFINITY,
    }
}

/// A shadow ray from surface point `p` (geometric normal `ng`) to point `target` on a light
/// (geometric normal `target_ng`), both ends offset, so the light itself is not an occluder.
pub fn spawn_ray_to(p: Vec3, ng: Vec3, target: Vec3, target_ng: Vec3) -> Ray {
    let to = target - p;
    let n = if ng.dot(to) < 0.0 { -ng } else { ng };
    let origin = offset_ray_origin(p, n);
    let tn = if target_ng.dot(-to) < 0.0 {
        -target_ng
    } else {
        target_ng
    };
    let end = offset_ray_origin(target, tn);
    let d = end - origin;
    let len = d.length();
    Ray {
        origin,
        dir: d / len,
        t_max: len,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_moves_to_the_normal_side_at_every_magnitude() {
        for &scale in &[1e-3f32, 1.0, 1e3, 1e5, 1e7] {
            let p = Vec3::new(0.3, -0.7, 0.2) * scale;
            let n = Vec3::new(0.2, 0.9, -0.4).normalize();
            let o = offset_ray_origin(p, n);
            assert!((o - p).dot(n) > 0.0, "scale {scale}");
            assert!((o - p).length() < 1e-3 * scale.max(1.0), "scale {scale}");
        }
    }
}
