//! Sampling routines: orthonormal frames, cosine-weighted hemisphere, uniform points on
//! triangles, the alias table for discrete choices, and the power heuristic of MIS.

use glam::{Vec2, Vec3};
use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// An orthonormal basis around a unit normal (Duff et al. 2017, branchless).
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    /// First tangent.
    pub s: Vec3,
    /// Second tangent.
    pub t: Vec3,
    /// The normal.
    pub n: Vec3,
}

impl Frame {
    /// The frame whose z axis is the unit vector `n`.
    pub fn from_normal(n: Vec3) -> Frame {
        let sign = 1.0f32.copysign(n.z);
        let a = -1.0 / (sign + n.z);
        let b = n.x * n.y * a;
        let s = Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x);
        let t = Vec3::new(b, sign + n.y * n.y * a, -n.y);
        Frame { s, t, n }
    }

    /// World vector into this frame's coordinates.
    pub fn to_local(&self, v: Vec3) -> Vec3 {
        Vec3::new(v.dot(self.s), v.dot(self.t), v.dot(self.n))
    }

    /// This frame's coordinates into a world vector.
    pub fn to_world(&self, v: Vec3) -> Vec3 {
        self.s * v.x + self.t * v.y + self.n * v.z
    }
}

/// Concentric map of the unit square onto the unit disk (Shirley and Chiu).
pub fn concentric_disk(u: [f32; 2]) -> Vec2 {
    let o = Vec2::new(2.0 * u[0] - 1.0, 2.0 * u[1] - 1.0);
    if o.x == 0.0 && o.y == 0.0 {
        return Vec2::ZERO;
    }
    let (r, theta) = if o.x.abs() > o.y.abs() {
        (o.x, FRAC_PI_4 * (o.y / o.x))
    } else {
        (o.y, FRAC_PI_2 - FRAC_PI_4 * (o.x / o.y))
    };
    Vec2::new(r * theta.cos(), r * theta.sin())
}

/// A cosine-distributed direction on the +z hemisphere; its pdf is [`cosine_hemisphere_pdf`].
pub fn cosine_hemisphere(u: [f32; 2]) -> Vec3 {
    let d = concentric_disk(u);
    let z = (1.0 - d.length_squared()).max(0.0).sqrt();
    Vec3::new(d.x, d.y, z)
}

/// The solid-angle pdf of [`cosine_hemisphere`] for a direction of local z `cos_theta`.
pub fn cosine_hemisphere_pdf(cos_theta: f32) -> f32 {
    cos_theta.max(0.0) / PI
}

/// Barycentrics `(b1, b2)` of a point uniform in area on a triangle.
pub fn uniform_triangle(u: [f32; 2]) -> (f32, f32) {
    // Heitz 2019's low-distortion map: keeps neighbouring samples neighbours.
    let (b0, b1) = if u[0] < u[1] {
        let b0 = u[0] / 2.0;
        (b0, u[1] - b0)
    } else {
        let b1 = u[1] / 2.0;
        (u[0] - b1, b1)
    };
    (b1, 1.0 - b0 - b1)
}

/// The power heuristic (β = 2) weight of a strategy with pdf `f` against one with pdf `g`.
/// The pdfs are scaled by the larger before squaring, so that the two weights of a sample
/// sum to one even where a square would overflow (pdfs above 1.8e19) or underflow (below
/// 1e-19); an infinite pdf (a delta strategy) takes the whole weight, two share it.
pub fn power_heuristic(f: f32, g: f32) -> f32 {
    let m = f.max(g);
    if m.is_nan() || m <= 0.0 {
        return 0.0;
    }
    if m.is_infinite() {
        return match (f.is_infinite(), g.is_infinite()) {
            (true, true) => 0.5,
            (true, false) => 1.0,
            _ => 0.0,
        };
    }
    let (a, b) = (f / m, g / m);
    let (a2, b2) = (a * a, b * b);
    a2 / (a2 + b2)
}

/// Walker's alias table: O(1) sampling of an index with probability proportional to a weight.
#[derive(Clone, Debug, Default)]
pub struct AliasTable {
    bins: Vec<(f32, u32)>,
    pmf: Vec<f32>,
}

impl AliasTable {
    /// A table for `weights` (non-negative, finite); `None` if they sum to zero.
    pub fn new(weights: &[f64]) -> Option<AliasTable> {
        let total: f64 = weights.iter().sum();
        if !total.is_finite() || total <= 0.0 {
            return None;
        }
        let n = weights.len();
        let pmf: Vec<f64> = weights.iter().map(|w| w / total).collect();
        let mut prob: Vec<f64> = pmf.iter().map(|p| p * n as f64).collect();
        let mut alias = vec![0u32; n];
        let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| prob[i] < 1.0);
        while let (Some(s), Some(&l)) = (small.pop(), large.last()) {
            alias[s] = l as u32;
            prob[l] -= 1.0 - prob[s];
            if prob[l] < 1.0 {
                large.pop();
                small.push(l);
            }
        }
        for i in small.into_iter().chain(large) {
            prob[i] = 1.0;
        }
        Some(AliasTable {
            bins: prob
                .iter()
                .zip(alias)
                .map(|(&p, a)| (p as f32, a))
                .collect(),
            pmf: pmf.iter().map(|&p| p as f32).collect(),
        })
    }

    /// An index drawn with one uniform number, and its probability.
    pub fn sample(&self, u: f32) -> (usize, f32) {
        let n = self.bins.len();
        let x = u * n as f32;
        let i = (x as usize).min(n - 1);
        let frac = x - i as f32;
        let (p, alias) = self.bins[i];
        let k = if frac < p { i } else { alias as usize };
        (k, self.pmf[k])
    }

    /// The probability of index `i`.
    pub fn pmf(&self, i: usize) -> f32 {
        self.pmf[i]
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.bins.len()
    }

    /// Whether the table is empty.
    pub fn is_empty(&self) -> bool {
        self.bins.is_empty()
    }
}

/// The unit direction of polar cosine `cos_theta` and azimuth `phi` about +z.
pub fn spherical_direction(cos_theta: f32, phi: f32) -> Vec3 {
    let sin_theta = (1.0 - cos_theta * cos_theta).max(0.0).sqrt();
    Vec3::new(sin_theta * phi.cos(), sin_theta * phi.sin(), cos_theta)
}

/// Area of the triangle `(a, b, c)`.
pub fn triangle_area(a: Vec3, b: Vec3, c: Vec3) -> f32 {
    0.5 * (b - a).cross(c - a).length()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Over pdfs from 1e-38 to 3e38, zero and infinity, in random pairs: the two weights of a
    /// sample sum to one (where either pdf is positive), each lies in [0, 1].
    #[test]
    fn mis_weights_of_two_strategies_sum_to_one() {
        let special = [
            0.0f32,
            1e-38,
            1e-20,
            1e-19,
            1.0,
            1e19,
            2e19,
            3e38,
            f32::INFINITY,
        ];
        let mut pairs: Vec<(f32, f32)> = special
            .iter()
            .flat_map(|&a| special.iter().map(move |&b| (a, b)))
            .collect();
        for i in 0..100_000u32 {
            let k = crate::rng::PathKey::new(9, i, 0);
            let pdf = |d: u32| 10f32.powf(k.uniform(0, d) * 76.0 - 38.0);
            pairs.push((pdf(0), pdf(1)));
        }
        for (f, g) in pairs {
            if f <= 0.0 && g <= 0.0 {
                assert_eq!(power_heuristic(f, g), 0.0);
                continue;
            }
            let (wf, wg) = (power_heuristic(f, g), power_heuristic(g, f));
            assert!(
                (0.0..=1.0).contains(&wf) && (0.0..=1.0).contains(&wg),
                "{f} {g}"
            );
            assert!(
                (wf + wg - 1.0).abs() <= 1e-6,
                "pdfs {f} and {g}: weights {wf} + {wg}"
            );
        }
    }

    #[test]
    fn alias_table_draws_in_proportion() {
        let w = [1.0, 0.0, 3.0, 4.0];
        let t = AliasTable::new(&w).expect("table");
        let mut counts = [0u32; 4];
        let n = 100_000;
        for i in 0..n {
            let (k, p) = t.sample((i as f32 + 0.5) / n as f32);
            assert!((p - w[k] as f32 / 8.0).abs() < 1e-6);
            counts[k] += 1;
        }
        assert_eq!(counts[1], 0);
        for k in [0, 2, 3] {
            let freq = counts[k] as f64 / n as f64;
            assert!((freq - w[k] / 8.0).abs() < 0.005, "entry {k}: {freq}");
        }
        assert!(AliasTable::new(&[0.0, 0.0]).is_none());
    }

    #[test]
    fn frame_is_orthonormal() {
        for n in [
            Vec3::Z,
            -Vec3::Z,
            Vec3::X,
            Vec3::new(0.3, -0.4, 0.866).normalize(),
        ] {
            let f = Frame::from_normal(n);
            assert!(
                f.s.dot(f.t).abs() < 1e-6 && f.s.dot(n).abs() < 1e-6 && f.t.dot(n).abs() < 1e-6
            );
            assert!((f.s.length() - 1.0).abs() < 1e-6 && (f.t.length() - 1.0).abs() < 1e-6);
            let v = Vec3::new(0.2, 0.5, -0.1);
            assert!((f.to_world(f.to_local(v)) - v).length() < 1e-6);
        }
    }

    #[test]
    fn uniform_triangle_stays_inside() {
        for i in 0..1000 {
            let u = [(i % 37) as f32 / 37.0, (i % 101) as f32 / 101.0];
            let (b1, b2) = uniform_triangle(u);
            assert!(b1 >= 0.0 && b2 >= 0.0 && b1 + b2 <= 1.0 + 1e-6);
        }
    }
}
