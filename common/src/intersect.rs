//! The one ray/triangle intersection routine of every backend: the watertight test of Woop,
//! Benthin and Wald (JCGT 2013). A ray through a shared edge or vertex hits at least one of
//! the triangles that share it, whatever their order; a result depends only on the ray and
//! the triangle, never on the traversal that asked, so every traversal finds the same hit.
//!
//! Traversal tests a leaf's triangles four at a time ([`ShearedRay::intersect4`], glam's
//! `Vec4`, SSE2 on x86_64): lane by lane the same operations as the one-triangle test, in the
//! same order, so each lane's answer is [`ShearedRay::intersect`]'s bit for bit. The
//! ray-per-lane stream tests many rays against one triangle the same way, each lane with its
//! own ray's shear ([`ShearedRay::axes`], [`ShearedRay::shear`]; `bvh/stream/lanes.rs`).

use glam::{Vec3, Vec4};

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
        // An array, not a `Vec3`: glam indexes a `Vec3` through a jump table.
        let d = d.to_array();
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

    /// The scene axes that the shear maps to x, y and z (`kx`, `ky`, `kz`).
    #[inline(always)]
    pub fn axes(&self) -> [usize; 3] {
        [self.kx, self.ky, self.kz]
    }

    /// The shear's constants: `d[kx] / d[kz]`, `d[ky] / d[kz]` and `1 / d[kz]`.
    #[inline(always)]
    pub fn shear(&self) -> [f32; 3] {
        [self.sx, self.sy, self.sz]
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

    /// [`ShearedRay::intersect`] of four triangles at once, lane by lane: `v[vertex][axis]`
    /// holds the four triangles' coordinates. Returns the lanes of `valid` that are hit at
    /// `0 < t <= t_max` (bit per lane), and each lane's `t` and barycentrics (meaningless in
    /// a lane not hit).
    #[inline(always)]
    pub fn intersect4(
        &self,
        v: &[[Vec4; 3]; 3],
        valid: u32,
        t_max: f32,
    ) -> (u32, Vec4, Vec4, Vec4) {
        let (kx, ky, kz) = (self.kx, self.ky, self.kz);
        let o = self.origin;
        let o = [Vec4::splat(o.x), Vec4::splat(o.y), Vec4::splat(o.z)];
        // Each vertex relative to the origin, along the shear's axes (x, y, z).
        let rel = |p: &[Vec4; 3]| [p[kx] - o[kx], p[ky] - o[ky], p[kz] - o[kz]];
        let (a, b, c) = (rel(&v[0]), rel(&v[1]), rel(&v[2]));
        let (sx, sy, sz) = (
            Vec4::splat(self.sx),
            Vec4::splat(self.sy),
            Vec4::splat(self.sz),
        );
        let (ax, ay) = (a[0] - sx * a[2], a[1] - sy * a[2]);
        let (bx, by) = (b[0] - sx * b[2], b[1] - sy * b[2]);
        let (cx, cy) = (c[0] - sx * c[2], c[1] - sy * c[2]);
        let mut u = cx * by - cy * bx;
        let mut v = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        let zero = Vec4::ZERO;
        // As in the one-triangle test, in double precision where a product rounded to zero.
        let mut edges = (u.cmpeq(zero) | v.cmpeq(zero) | w.cmpeq(zero)).bitmask() & valid;
        while edges != 0 {
            let i = edges.trailing_zeros() as usize;
            edges &= edges - 1;
            let (ax, ay, bx, by, cx, cy) = (
                f64::from(ax[i]),
                f64::from(ay[i]),
                f64::from(bx[i]),
                f64::from(by[i]),
                f64::from(cx[i]),
                f64::from(cy[i]),
            );
            u[i] = (cx * by - cy * bx) as f32;
            v[i] = (ax * cy - ay * cx) as f32;
            w[i] = (bx * ay - by * ax) as f32;
        }
        let outside = (u.cmplt(zero) | v.cmplt(zero) | w.cmplt(zero))
            & (u.cmpgt(zero) | v.cmpgt(zero) | w.cmpgt(zero));
        let det = u + v + w;
        let az = sz * a[2];
        let bz = sz * b[2];
        let cz = sz * c[2];
        let inv_det = Vec4::ONE / det;
        let t = (u * az + v * bz + w * cz) * inv_det;
        // A NaN `t` fails both comparisons, as it fails the one-triangle test.
        let hit = !outside & det.cmpne(zero) & t.cmpgt(zero) & t.cmple(Vec4::splat(t_max));
        (hit.bitmask() & valid, t, v * inv_det, w * inv_det)
    }
}

/// Four triangles lane by lane, as [`ShearedRay::intersect4`] reads them: per vertex and
/// axis the four triangles' coordinates.
pub fn by_lane(tris: [[Vec3; 3]; 4]) -> [[Vec4; 3]; 3] {
    std::array::from_fn(|vertex| {
        std::array::from_fn(|axis| Vec4::from_array(tris.map(|tri| tri[vertex][axis])))
    })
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

    /// Triangles and rays on a coarse grid (so that rays pass exactly through edges and
    /// vertices, and some triangles are degenerate), four triangles at a time with every
    /// subset of lanes valid: each lane equals the one-triangle test, bit for bit.
    #[test]
    fn each_lane_equals_the_one_triangle_test() {
        use crate::rng::PathKey;
        // A point of the grid from dimensions 0 to 2 of `depth`.
        let point = |k: &PathKey, depth: u32| {
            Vec3::from_array(std::array::from_fn(|axis| {
                (k.uniform(depth, axis as u32) * 5.0).floor() * 0.5 - 1.0
            }))
        };
        let (mut hits, mut edges) = (0, 0);
        for i in 0..100_000u32 {
            let k = PathKey::new(31, i, 0);
            let dir = match i % 4 {
                0 => point(&k, 0) - point(&k, 1),
                1 => Vec3::new(k.uniform(2, 0), k.uniform(2, 1), k.uniform(2, 2)) - 0.5,
                2 => Vec3::new(0.0, point(&k, 3).y, 1.0),
                _ => -Vec3::Z,
            };
            if dir == Vec3::ZERO {
                continue;
            }
            let r = ShearedRay::new(&Ray {
                origin: point(&k, 4) + Vec3::Z * 2.0,
                dir,
                t_max: f32::INFINITY,
            });
            let tris: [[Vec3; 3]; 4] = std::array::from_fn(|lane| {
                let kt = PathKey::new(32, i, lane as u32);
                [point(&kt, 0), point(&kt, 1), point(&kt, 2)]
            });
            let v = by_lane(tris);
            let t_max = [f32::INFINITY, 3.0, 1.0][i as usize % 3];
            let valid = i % 16;
            let (mask, t, b1, b2) = r.intersect4(&v, valid, t_max);
            for (lane, [p0, p1, p2]) in tris.into_iter().enumerate() {
                let got = (mask >> lane & 1 == 1)
                    .then(|| [t[lane], b1[lane], b2[lane]].map(f32::to_bits));
                let expected = (valid >> lane & 1 == 1)
                    .then(|| r.intersect(p0, p1, p2, t_max))
                    .flatten()
                    .map(|(t, b1, b2)| [t, b1, b2].map(f32::to_bits));
                assert_eq!(got, expected, "ray {i} lane {lane}: {r:?} {p0} {p1} {p2}");
                if let Some([_, b1, b2]) = expected.map(|e| e.map(f32::from_bits)) {
                    hits += 1;
                    edges += usize::from(b1 == 0.0 || b2 == 0.0 || b1 + b2 == 1.0);
                }
            }
        }
        assert!(
            hits > 5_000 && edges > 500,
            "hits {hits}, on an edge or vertex {edges}"
        );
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
