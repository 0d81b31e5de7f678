//! The one ray/triangle intersection routine of every backend: the watertight test of Woop,
//! Benthin and Wald (JCGT 2013). A ray through a shared edge or vertex hits at least one of
//! the triangles that share it, whatever their order; a result depends only on the ray and
//! the triangle, never on the traversal that asked, so every traversal finds the same hit.

use glam::Vec3;

use crate::ray::Ray;

/// A ray prepared once for many triangle tests: the shear that maps it to +z.
#[derive(Clone, Copy, Debug)]
pub struct ShearedRay {
    origin: Vec3,
    kx: usize,
    ky: usize,
    kz: usize,
    sx: f32,
    sy: f32,
    sz: f32,
}

impl ShearedRay {
    /// Prepares `ray` for [`ShearedRay::intersect`].
    #[inline]
    pub fn new(ray: &Ray) -> Self {
        let d = ray.dir;
        let a = d.abs();
        let kz = if a.x > a.y {
            if a.x > a.z { 0 } else { 2 }
        } else if a.y > a.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if d[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        ShearedRay {
            origin: ray.origin,
            kx,
            ky,
            kz,
            sx: d[kx] / d[kz],
            sy: d[ky] / d[kz],
            sz: 1.0 / d[kz],
        }
    }

    /// The hit distance and the barycentrics `(t, b1, b2)` of the triangle `(p0, p1, p2)`, if
    /// the ray hits it at `0 < t <= t_max`. Degenerate (zero-area) triangles are never hit.
    #[inline(always)]
    pub fn intersect(&self, p0: Vec3, p1: Vec3, p2: Vec3, t_max: f32) -> Option<(f32, f32, f32)> {
        let (kx, ky, kz) = (self.kx, self.ky, self.kz);
        let a = p0 - self.origin;
        let b = p1 - self.origin;
        let c = p2 - self.origin;
        let ax = a[kx] - self.sx * a[kz];
        let ay = a[ky] - self.sy * a[kz];
        let bx = b[kx] - self.sx * b[kz];
        let by = b[ky] - self.sy * b[kz];
        let cx = c[kx] - self.sx * c[kz];
        let cy = c[ky] - self.sy * c[kz];
        let mut u = cx * by - cy * bx;
        let mut v = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        // On an edge the float products can round to zero: decide the sign in double precision.
        if u == 0.0 || v == 0.0 || w == 0.0 {
            let (ax, ay, bx, by, cx, cy) = (
                f64::from(ax),
                f64::from(ay),
                f64::from(bx),
                f64::from(by),
                f64::from(cx),
                f64::from(cy),
            );
            u = (cx * by - cy * bx) as f32;
            v = (ax * cy - ay * cx) as f32;
            w = (bx * ay - by * ax) as f32;
        }
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let az = self.sz * a[kz];
        let bz = self.sz * b[kz];
        let cz = self.sz * c[kz];
        let inv_det = 1.0 / det;
        let t = (u * az + v * bz + w * cz) * inv_det;
        if t.is_nan() || t <= 0.0 || t > t_max {
            return None;
        }
        Some((t, v * inv_det, w * inv_det))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f32; 3], d: [f32; 3]) -> ShearedRay {
        ShearedRay::new(&Ray {
            origin: Vec3::from(o),
            dir: Vec3::from(d).normalize(),
            t_max: f32::INFINITY,
        })
    }

    #[test]
    fn hits_the_inside_with_correct_t_and_barycentrics() {
        let r = ray([0.25, 0.25, 1.0], [0.0, 0.0, -1.0]);
        let (t, b1, b2) = r
            .intersect(Vec3::ZERO, Vec3::X, Vec3::Y, f32::INFINITY)
            .expect("hit");
        assert_eq!(t, 1.0);
        assert!((b1 - 0.25).abs() < 1e-6 && (b2 - 0.25).abs() < 1e-6);
        assert!(
            r.intersect(Vec3::ZERO, Vec3::X, Vec3::Y, 0.5).is_none(),
            "beyond t_max"
        );
        assert!(
            ray([2.0, 2.0, 1.0], [0.0, 0.0, -1.0])
                .intersect(Vec3::ZERO, Vec3::X, Vec3::Y, 9.0)
                .is_none()
        );
        assert!(
            ray([0.2, 0.2, -1.0], [0.0, 0.0, -1.0])
                .intersect(Vec3::ZERO, Vec3::X, Vec3::Y, 9.0)
                .is_none(),
            "behind"
        );
    }

    #[test]
    fn shared_edge_and_vertex_are_never_missed() {
        // Two triangles sharing the diagonal of the unit square; rays exactly on the diagonal.
        let (p0, p1, p2, p3) = (Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y);
        for i in 0..=64 {
            let s = i as f32 / 64.0;
            let r = ray([s, s, 1.0], [0.0, 0.0, -1.0]);
            let hit =
                r.intersect(p0, p1, p2, 9.0).is_some() || r.intersect(p0, p2, p3, 9.0).is_some();
            assert!(hit, "diagonal point {s}");
        }
    }

    #[test]
    fn degenerate_triangles_are_never_hit() {
        let r = ray([0.5, 0.0, 1.0], [0.0, 0.0, -1.0]);
        assert!(
            r.intersect(Vec3::ZERO, Vec3::X, Vec3::X * 2.0, 9.0)
                .is_none(),
            "collinear"
        );
        assert!(
            r.intersect(Vec3::X, Vec3::X, Vec3::X, 9.0).is_none(),
            "point"
        );
    }
}
