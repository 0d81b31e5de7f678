//! The glTF metallic-roughness BSDF in a local shading frame (z = shading normal):
//!
//! `f = (1 − m)(1 − F_d(n·v)) c/π + F(v·h) D(h) G₂(v, l) / (4 |n·v| |n·l|)`
//!
//! with `F` Schlick's Fresnel of `F₀ = lerp(0.04·s, c, m)` and `F₉₀ = lerp(s, 1, m)`, `F_d`
//! that of the dielectric (`F₀ = 0.04·s`, `F₉₀ = s`), `s` the specular factor of
//! `KHR_materials_specular` (1 by default), `D` the GGX (Trowbridge-Reitz) distribution of `α = roughness²` (at least
//! [`MIN_ALPHA`]) and `G₂` Smith's height-correlated masking-shadowing. This is the
//! specification's `mix(dielectric_brdf, metal_brdf, metallic)` written as one sum, with one
//! change: the diffuse layer is weighted by `1 − F_d(n·v)` instead of the specification's
//! `1 − F_d(v·h)`, which gains energy at grazing angles (albedo 1.35 at 80° for a smooth
//! white dielectric); with `n·v` the albedo never exceeds one (see the furnace tests).
//! Sampling picks the specular lobe (visible-normal sampling, Heitz 2018) or the cosine
//! lobe with a probability from their Fresnel-weighted albedos, and the pdf is the mixture,
//! so one-sample MIS against light sampling stays valid.

use glam::Vec3;
use std::f32::consts::PI;

use crate::material::{MIN_ALPHA, SurfacePoint};
use crate::sampling::{cosine_hemisphere, cosine_hemisphere_pdf};

/// The BSDF at one surface point, in the local frame.
#[derive(Clone, Copy, Debug)]
pub struct Bsdf {
    diffuse: Vec3,
    f0: Vec3,
    f90: f32,
    dielectric_f0: f32,
    dielectric_f90: f32,
    alpha: f32,
    has_diffuse: bool,
    has_specular: bool,
    /// Evaluate the GGX terms even without a lobe (the skip forced off; they add zero).
    force_ggx: bool,
}

/// What a [`Bsdf`] computes of an outgoing direction alone ([`Bsdf::outgoing`]).
#[derive(Clone, Copy, Debug)]
pub struct Outgoing {
    /// The outgoing direction (local frame).
    wo: Vec3,
    /// The diffuse layer's Fresnel term `F_d(n·v)`.
    fd: f32,
    /// The probability of sampling the specular lobe.
    spec_prob: f32,
    /// Smith's Λ(wo), where a GGX term is evaluated (else zero).
    lambda: f32,
}

/// A sampled direction with its BSDF value and pdf.
#[derive(Clone, Copy, Debug)]
pub struct BsdfSample {
    /// The incident direction (local frame).
    pub wi: Vec3,
    /// The BSDF value for (wo, wi), cosine not included.
    pub f: Vec3,
    /// The solid-angle pdf of `wi`.
    pub pdf: f32,
}

/// F₉₀ of the metallic-roughness model with specular factor `s` and metalness `m`: zero
/// exactly when the surface has no GGX lobe.
pub fn specular_f90(s: f32, m: f32) -> f32 {
    s + (1.0 - s) * m
}

fn schlick(f0: Vec3, f90: f32, cos: f32) -> Vec3 {
    let k = (1.0 - cos).clamp(0.0, 1.0).powi(5);
    f0 + (Vec3::splat(f90) - f0) * k
}

fn luminance(c: Vec3) -> f32 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

impl Bsdf {
    /// The BSDF of `surface`.
    pub fn new(surface: &SurfacePoint) -> Bsdf {
        let m = surface.metallic;
        let c = surface.base_color;
        let s = surface.specular;
        let f0 = Vec3::splat(0.04 * s).lerp(c, m);
        let f90 = specular_f90(s, m);
        Bsdf {
            diffuse: c * (1.0 - m),
            f0,
            f90,
            dielectric_f0: 0.04 * s,
            dielectric_f90: s,
            alpha: (surface.roughness * surface.roughness).max(MIN_ALPHA),
            has_diffuse: m < 1.0 && c.max_element() > 0.0,
            has_specular: f90 > 0.0,
            force_ggx: false,
        }
    }

    /// This BSDF with its GGX terms evaluated even where it has no GGX lobe (`--no-skip`):
    /// they are then multiplied by a zero Fresnel term and a zero lobe probability, so the
    /// values are the same bits.
    pub fn forcing_ggx(self) -> Bsdf {
        Bsdf {
            force_ggx: true,
            ..self
        }
    }

    /// Whether GGX terms are evaluated: the BSDF has a GGX lobe (F₉₀ > 0), or they are
    /// forced.
    pub fn evaluates_ggx(&self) -> bool {
        self.has_specular || self.force_ggx
    }

    /// GGX D written as `1 / (π α² ((x² + y²)/α² + z²)²)`, which avoids the cancellation of
    /// `1 − cos²θ` that the textbook form suffers at small α.
    fn d(&self, h: Vec3) -> f32 {
        let a2 = self.alpha * self.alpha;
        let k = (h.x * h.x + h.y * h.y) / a2 + h.z * h.z;
        1.0 / (PI * a2 * k * k)
    }

    fn lambda(&self, w: Vec3) -> f32 {
        let tan2 = (w.x * w.x + w.y * w.y) / (w.z * w.z);
        0.5 * (-1.0 + (1.0 + self.alpha * self.alpha * tan2).sqrt())
    }

    /// Probability of sampling the specular lobe for outgoing direction `wo`, given `fd`, the
    /// diffuse layer's Fresnel term there.
    fn spec_prob_with(&self, wo: Vec3, fd: f32) -> f32 {
        if !self.has_diffuse {
            return 1.0;
        }
        if !self.has_specular {
            return 0.0;
        }
        let s = luminance(schlick(self.f0, self.f90, wo.z));
        let d = luminance(self.diffuse) * (1.0 - fd);
        (s / (s + d)).clamp(0.05, 0.95)
    }

    fn dielectric_fresnel(&self, cos: f32) -> f32 {
        schlick(Vec3::splat(self.dielectric_f0), self.dielectric_f90, cos).x
    }

    /// The terms of this BSDF that depend on the outgoing direction `wo` alone, for
    /// [`Bsdf::eval_pdf`] and [`Bsdf::sample_from`]: a shading point computes them once
    /// instead of in each evaluation.
    pub fn outgoing(&self, wo: Vec3) -> Outgoing {
        let fd = self.dielectric_fresnel(wo.z);
        let spec_prob = self.spec_prob_with(wo, fd);
        let (eval_ggx, pdf_ggx) = self.ggx_terms(spec_prob);
        Outgoing {
            wo,
            fd,
            spec_prob,
            lambda: if eval_ggx || pdf_ggx {
                self.lambda(wo)
            } else {
                0.0
            },
        }
    }

    /// Whether the value has a GGX term, and whether the pdf has one, where the specular
    /// lobe is sampled with probability `spec_prob`.
    fn ggx_terms(&self, spec_prob: f32) -> (bool, bool) {
        (
            self.has_specular || self.force_ggx,
            spec_prob != 0.0 || self.force_ggx,
        )
    }

    /// The BSDF value for `out`'s outgoing direction and incident `wi` (both local; zero below
    /// the surface), and the pdf with which [`Bsdf::sample_from`] returns `wi`: computed
    /// together, since both need the half vector, D, Λ(wo), the diffuse layer's Fresnel term
    /// and the lobe probability.
    pub fn eval_pdf(&self, out: &Outgoing, wi: Vec3) -> (Vec3, f32) {
        let wo = out.wo;
        if wo.z <= 0.0 || wi.z <= 0.0 {
            return (Vec3::ZERO, 0.0);
        }
        let h = (wo + wi).normalize();
        if !h.is_finite() {
            return (Vec3::ZERO, 0.0);
        }
        let ps = out.spec_prob;
        let (eval_ggx, pdf_ggx) = self.ggx_terms(ps);
        let d = if eval_ggx || pdf_ggx { self.d(h) } else { 0.0 };
        let spec = if eval_ggx {
            let vh = wo.dot(h).max(0.0);
            schlick(self.f0, self.f90, vh)
                * (d / (4.0 * wo.z * wi.z * (1.0 + out.lambda + self.lambda(wi))))
        } else {
            Vec3::ZERO
        };
        let diff = if self.has_diffuse {
            self.diffuse * ((1.0 - out.fd) / PI)
        } else {
            Vec3::ZERO
        };
        let pdf = if pdf_ggx {
            // Visible-normal pdf of h, mapped through reflection: D_wo(h) / (4 wo·h).
            let g1 = 1.0 / (1.0 + out.lambda);
            let spec_pdf = g1 * d / (4.0 * wo.z);
            ps * spec_pdf + (1.0 - ps) * cosine_hemisphere_pdf(wi.z)
        } else {
            // No GGX lobe is ever sampled: no GGX term to evaluate.
            cosine_hemisphere_pdf(wi.z)
        };
        (spec + diff, pdf)
    }

    /// Samples an incident direction for `out`'s outgoing direction with three uniform numbers
    /// (lobe, then 2-D).
    pub fn sample_from(&self, out: &Outgoing, u_lobe: f32, u: [f32; 2]) -> Option<BsdfSample> {
        let wo = out.wo;
        if wo.z <= 0.0 {
            return None;
        }
        let wi = if u_lobe < out.spec_prob {
            let h = self.sample_visible_normal(wo, u);
            let wi = 2.0 * wo.dot(h) * h - wo;
            if wi.z <= 0.0 {
                return None;
            }
            wi
        } else {
            cosine_hemisphere(u)
        };
        let (f, pdf) = self.eval_pdf(out, wi);
        if !pdf.is_finite() || pdf <= 0.0 {
            return None;
        }
        Some(BsdfSample { wi, f, pdf })
    }

    /// Heitz 2018: a microfacet normal distributed as GGX's visible normals from `wo`.
    fn sample_visible_normal(&self, wo: Vec3, u: [f32; 2]) -> Vec3 {
        let a = self.alpha;
        let vh = Vec3::new(a * wo.x, a * wo.y, wo.z).normalize();
        let len2 = vh.x * vh.x + vh.y * vh.y;
        let t1 = if len2 > 0.0 {
            Vec3::new(-vh.y, vh.x, 0.0) / len2.sqrt()
        } else {
            Vec3::X
        };
        let t2 = vh.cross(t1);
        let r = u[0].sqrt();
        let phi = 2.0 * PI * u[1];
        let p1 = r * phi.cos();
        let s = 0.5 * (1.0 + vh.z);
        let p2 = (1.0 - s) * (1.0 - p1 * p1).max(0.0).sqrt() + s * r * phi.sin();
        let nh = p1 * t1 + p2 * t2 + (1.0 - p1 * p1 - p2 * p2).max(0.0).sqrt() * vh;
        Vec3::new(a * nh.x, a * nh.y, nh.z.max(1e-6)).normalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::spherical_direction;

    const THETA_BINS: usize = 32;
    const PHI_BINS: usize = 32;

    impl Bsdf {
        /// The value for outgoing `wo` and incident `wi`, as a shading point computes it.
        fn eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
            self.eval_pdf(&self.outgoing(wo), wi).0
        }

        /// The pdf with which [`Bsdf::sample`] returns `wi` for `wo`.
        fn pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
            self.eval_pdf(&self.outgoing(wo), wi).1
        }

        /// [`Bsdf::sample_from`] for outgoing direction `wo`.
        fn sample(&self, wo: Vec3, u_lobe: f32, u: [f32; 2]) -> Option<BsdfSample> {
            self.sample_from(&self.outgoing(wo), u_lobe, u)
        }

        /// [`Bsdf::spec_prob_with`] of `wo`'s own Fresnel term.
        fn spec_prob(&self, wo: Vec3) -> f32 {
            self.spec_prob_with(wo, self.dielectric_fresnel(wo.z))
        }

        fn g1(&self, w: Vec3) -> f32 {
            1.0 / (1.0 + self.lambda(w))
        }

        /// The value as it was computed before it shared its terms with the pdf: each term
        /// computed where it is used.
        fn reference_eval(&self, wo: Vec3, wi: Vec3) -> Vec3 {
            if wo.z <= 0.0 || wi.z <= 0.0 {
                return Vec3::ZERO;
            }
            let h = (wo + wi).normalize();
            if !h.is_finite() {
                return Vec3::ZERO;
            }
            let vh = wo.dot(h).max(0.0);
            let spec = if self.has_specular || self.force_ggx {
                schlick(self.f0, self.f90, vh)
                    * (self.d(h) / (4.0 * wo.z * wi.z * (1.0 + self.lambda(wo) + self.lambda(wi))))
            } else {
                Vec3::ZERO
            };
            let diff = if self.has_diffuse {
                self.diffuse * ((1.0 - self.dielectric_fresnel(wo.z)) / PI)
            } else {
                Vec3::ZERO
            };
            spec + diff
        }

        /// The pdf as it was computed before it shared its terms with the value.
        fn reference_pdf(&self, wo: Vec3, wi: Vec3) -> f32 {
            if wo.z <= 0.0 || wi.z <= 0.0 {
                return 0.0;
            }
            let h = (wo + wi).normalize();
            if !h.is_finite() {
                return 0.0;
            }
            let ps = self.spec_prob(wo);
            if ps == 0.0 && !self.force_ggx {
                // No GGX lobe is ever sampled: no GGX term to evaluate.
                return cosine_hemisphere_pdf(wi.z);
            }
            // Visible-normal pdf of h, mapped through reflection: D_wo(h) / (4 wo·h).
            let spec_pdf = self.g1(wo) * self.d(h) / (4.0 * wo.z);
            ps * spec_pdf + (1.0 - ps) * cosine_hemisphere_pdf(wi.z)
        }
    }

    fn surface(base: f32, metallic: f32, roughness: f32) -> SurfacePoint {
        SurfacePoint {
            base_color: Vec3::splat(base),
            metallic,
            roughness,
            emission: Vec3::ZERO,
            specular: 1.0,
        }
    }

    /// Deterministic low-discrepancy numbers for the tests (R2 sequence).
    fn r2(i: u32) -> [f32; 3] {
        let g = 1.220_744_1_f64;
        let a = [1.0 / g, 1.0 / (g * g), 1.0 / (g * g * g)];
        let f = |k: usize| ((0.5 + a[k] * f64::from(i)).fract()) as f32;
        [f(0), f(1), f(2)]
    }

    fn hash_uniform(i: u64, k: u64) -> f32 {
        crate::rng::PathKey::new(0xC0FFEE, i as u32, k as u32).uniform(0, 0)
    }

    /// Upper tail probability of the χ² distribution (Wilson-Hilferty approximation).
    fn chi2_p_value(x: f64, dof: f64) -> f64 {
        let z =
            ((x / dof).powf(1.0 / 3.0) - (1.0 - 2.0 / (9.0 * dof))) / (2.0 / (9.0 * dof)).sqrt();
        0.5 * erfc(z / std::f64::consts::SQRT_2)
    }

    fn erfc(x: f64) -> f64 {
        // Numerical Recipes' erfc approximation, relative error below 1.2e-7.
        let z = x.abs();
        let t = 1.0 / (1.0 + 0.5 * z);
        let r = t
            * (-z * z - 1.265_512_23
                + t * (1.000_023_68
                    + t * (0.374_091_96
                        + t * (0.096_784_18
                            + t * (-0.186_288_06
                                + t * (0.278_868_07
                                    + t * (-1.135_203_98
                                        + t * (1.488_515_87
                                            + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
                .exp();
        if x >= 0.0 { r } else { 2.0 - r }
    }

    /// χ² test of `sample` against `pdf` on a (cos θ, φ) grid over the sphere; returns the
    /// p-value. Expected counts come from integrating the pdf over each bin numerically.
    fn chi2_test(sample: impl Fn(u32) -> Option<Vec3>, pdf: impl Fn(Vec3) -> f32, n: u32) -> f64 {
        let mut observed = vec![0f64; THETA_BINS * PHI_BINS];
        for i in 0..n {
            if let Some(w) = sample(i) {
                let theta = w.z.clamp(-1.0, 1.0).acos();
                let phi = w.y.atan2(w.x).rem_euclid(2.0 * PI);
                let ti = ((theta / PI * THETA_BINS as f32) as usize).min(THETA_BINS - 1);
                let pi = ((phi / (2.0 * PI) * PHI_BINS as f32) as usize).min(PHI_BINS - 1);
                observed[ti * PHI_BINS + pi] += 1.0;
            }
        }
        // Midpoint rule on a sub-grid, with the sin θ of the solid-angle measure.
        let (sub_t, sub_p) = (64, 64);
        let (dtheta, dphi) = (
            std::f64::consts::PI / THETA_BINS as f64,
            2.0 * std::f64::consts::PI / PHI_BINS as f64,
        );
        let mut expected = vec![0f64; THETA_BINS * PHI_BINS];
        for ti in 0..THETA_BINS {
            for pi in 0..PHI_BINS {
                let mut acc = 0.0f64;
                for a in 0..sub_t {
                    let theta = (ti as f64 + (a as f64 + 0.5) / sub_t as f64) * dtheta;
                    for b in 0..sub_p {
                        let phi = (pi as f64 + (b as f64 + 0.5) / sub_p as f64) * dphi;
                        acc += f64::from(pdf(spherical_direction(theta.cos() as f32, phi as f32)))
                            * theta.sin();
                    }
                }
                expected[ti * PHI_BINS + pi] =
                    acc / f64::from(sub_t * sub_p) * dtheta * dphi * f64::from(n);
            }
        }
        // Pool bins with small expected counts, as pbrt's and Mitsuba's tests do.
        let (mut chi2, mut dof, mut pool_e, mut pool_o) = (0.0, -1.0, 0.0, 0.0);
        for (e, o) in expected.iter().zip(&observed) {
            if *e < 5.0 {
                pool_e += e;
                pool_o += o;
            } else {
                chi2 += (o - e) * (o - e) / e;
                dof += 1.0;
            }
        }
        if pool_e > 5.0 {
            chi2 += (pool_o - pool_e) * (pool_o - pool_e) / pool_e;
            dof += 1.0;
        } else {
            assert!(pool_o < 10.0, "samples where the pdf is ~0: {pool_o}");
        }
        chi2_p_value(chi2, dof)
    }

    #[test]
    fn cosine_sampling_matches_its_pdf() {
        let p = chi2_test(
            |i| {
                Some(cosine_hemisphere([
                    hash_uniform(u64::from(i), 1),
                    hash_uniform(u64::from(i), 2),
                ]))
            },
            |w| cosine_hemisphere_pdf(w.z),
            400_000,
        );
        assert!(p > 1e-3, "p-value {p}");
    }

    /// The χ² p-value of 400 k samples of `bsdf` for `wo` against its pdf.
    fn bsdf_chi2(bsdf: &Bsdf, wo: Vec3) -> f64 {
        chi2_test(
            |i| {
                let i = u64::from(i);
                bsdf.sample(
                    wo,
                    hash_uniform(i, 3),
                    [hash_uniform(i, 4), hash_uniform(i, 5)],
                )
                .map(|s| s.wi)
            },
            |wi| bsdf.pdf(wo, wi),
            400_000,
        )
    }

    #[test]
    fn bsdf_sampling_matches_its_pdf_for_many_materials() {
        for &(metallic, roughness) in &[
            (0.0, 1.0),
            (0.0, 0.5),
            (1.0, 0.3),
            (0.5, 0.25),
            (1.0, 1.0),
            (1.0, 0.2),
        ] {
            for &theta_deg in &[10.0f32, 60.0, 85.0] {
                let bsdf = Bsdf::new(&surface(0.8, metallic, roughness));
                let wo = spherical_direction(theta_deg.to_radians().cos(), 0.7);
                let p = bsdf_chi2(&bsdf, wo);
                assert!(
                    p > 1e-3,
                    "metallic {metallic} roughness {roughness} theta {theta_deg}: p-value {p}"
                );
            }
        }
    }

    #[test]
    fn specular_factor_zero_is_exactly_lambertian() {
        let mut s = surface(0.6, 0.0, 0.3);
        s.specular = 0.0;
        let bsdf = Bsdf::new(&s);
        for i in 0..100 {
            let [a, b, c] = r2(i);
            let wo = spherical_direction(0.05 + 0.9 * a, 6.0 * b);
            let wi = spherical_direction(0.05 + 0.9 * c, 1.0);
            assert!(
                (bsdf.eval(wo, wi) - Vec3::splat(0.6 / PI))
                    .abs()
                    .max_element()
                    < 1e-6
            );
            assert!((bsdf.pdf(wo, wi) - wi.z / PI).abs() < 1e-6);
        }
    }

    /// The shared-term evaluation gives the same bits as each term computed where it is
    /// used (the form before): value and pdf of light samples and of sampled directions,
    /// over materials from black to white, dielectric to metal, smooth to rough, without a
    /// specular layer, with GGX forced, and directions grazing or below the surface.
    #[test]
    fn shared_terms_give_the_bits_of_each_term_computed_alone() {
        use std::f32::consts::TAU;
        let mut compared = 0;
        for (m, &(base, metallic, roughness, specular)) in [
            (0.0, 0.0, 0.5, 1.0),
            (0.7, 0.0, 0.0, 1.0),
            (0.7, 0.3, 0.4, 1.0),
            (0.9, 1.0, 0.05, 1.0),
            (0.5, 0.0, 1.0, 0.0),
            (1.0, 0.5, 0.8, 0.3),
        ]
        .iter()
        .enumerate()
        {
            let surface = SurfacePoint {
                specular,
                ..surface(base, metallic, roughness)
            };
            for bsdf in [Bsdf::new(&surface), Bsdf::new(&surface).forcing_ggx()] {
                for i in 0..2000u32 {
                    let [a, b, c] = r2(i + 7919 * m as u32);
                    // cos θ from -0.1 to 1: some below the surface
                    let wo = spherical_direction(1.1 * a - 0.1, TAU * b);
                    let wi =
                        spherical_direction(1.1 * c - 0.1, TAU * hash_uniform(u64::from(i), 3));
                    let out = bsdf.outgoing(wo);
                    let (f, pdf) = bsdf.eval_pdf(&out, wi);
                    let (rf, rpdf) = (bsdf.reference_eval(wo, wi), bsdf.reference_pdf(wo, wi));
                    assert_eq!(
                        f.to_array().map(f32::to_bits),
                        rf.to_array().map(f32::to_bits)
                    );
                    assert_eq!(pdf.to_bits(), rpdf.to_bits(), "{wo} {wi}");
                    let u = [hash_uniform(u64::from(i), 4), hash_uniform(u64::from(i), 5)];
                    if let Some(s) = bsdf.sample(wo, a, u) {
                        let rf = bsdf.reference_eval(wo, s.wi);
                        assert_eq!(
                            s.f.to_array().map(f32::to_bits),
                            rf.to_array().map(f32::to_bits)
                        );
                        assert_eq!(s.pdf.to_bits(), bsdf.reference_pdf(wo, s.wi).to_bits());
                        compared += 1;
                    }
                }
            }
        }
        assert!(compared > 10_000, "only {compared} samples compared");
    }

    #[test]
    fn sampled_pdf_and_value_agree_with_eval() {
        let bsdf = Bsdf::new(&surface(0.7, 0.3, 0.4));
        let wo = spherical_direction(0.6, 1.0);
        for i in 0..1000 {
            let [a, b, c] = r2(i);
            if let Some(s) = bsdf.sample(wo, a, [b, c]) {
                assert!((s.pdf - bsdf.pdf(wo, s.wi)).abs() <= 1e-4 * s.pdf);
                assert_eq!(s.f, bsdf.eval(wo, s.wi));
            }
        }
    }

    /// Albedo ∫ f cos dω by importance sampling: never above one (white furnace of the BSDF).
    fn albedo(bsdf: &Bsdf, wo: Vec3) -> f32 {
        let n = 200_000;
        let mut sum = 0.0f64;
        for i in 0..n {
            let [a, b, c] = r2(i);
            if let Some(s) = bsdf.sample(wo, a, [b, c]) {
                let w = s.f * s.wi.z / s.pdf;
                assert!(w.is_finite(), "non-finite weight");
                sum += f64::from(w.max_element());
            }
        }
        (sum / f64::from(n)) as f32
    }

    #[test]
    fn energy_never_grows_even_at_extreme_parameters() {
        for &(metallic, roughness) in &[
            (0.0, 0.0),
            (0.0, 1.0),
            (1.0, 0.0),
            (1.0, 1.0),
            (0.5, 0.5),
            (1.0, 0.01),
        ] {
            let bsdf = Bsdf::new(&surface(1.0, metallic, roughness));
            for &theta_deg in &[0.0f32, 45.0, 80.0, 89.9] {
                let wo = spherical_direction(theta_deg.to_radians().cos(), 0.3);
                let a = albedo(&bsdf, wo);
                assert!(
                    a <= 1.0 + 0.01,
                    "metallic {metallic} roughness {roughness} theta {theta_deg}: albedo {a}"
                );
                assert!(a > 0.0);
            }
        }
    }

    /// Roughness 0 (α = 1e-3) and 1, dielectric and metal, outgoing directions at 89.9° from
    /// the normal: every sample's value, pdf and weight are finite, the sampled pdf equals the
    /// evaluated one, and evaluation on random directions is finite and non-negative; at
    /// roughness 0.5 and 1 the samples also follow the pdf at 89.9° (χ²).
    #[test]
    fn grazing_and_extreme_roughness_stay_finite_and_consistent() {
        let grazing = 89.9f32.to_radians().cos();
        for &(metallic, roughness) in &[(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
            let bsdf = Bsdf::new(&surface(0.9, metallic, roughness));
            for &cos_o in &[grazing, 0.5, 1.0] {
                let wo = spherical_direction(cos_o, 0.4);
                for i in 0..20_000 {
                    let [a, b, c] = r2(i);
                    if let Some(smp) = bsdf.sample(wo, a, [b, c]) {
                        let w = smp.f * smp.wi.z.abs() / smp.pdf;
                        assert!(
                            smp.pdf > 0.0 && smp.pdf.is_finite() && w.is_finite(),
                            "metallic {metallic} roughness {roughness} cos {cos_o}: {smp:?}"
                        );
                        let pdf = bsdf.pdf(wo, smp.wi);
                        assert!(
                            (smp.pdf - pdf).abs() <= 1e-3 * smp.pdf,
                            "sampled pdf {} against {pdf}",
                            smp.pdf
                        );
                    }
                    let wi = spherical_direction(2.0 * c - 1.0, 6.2 * a);
                    let f = bsdf.eval(wo, wi);
                    assert!(f.is_finite() && f.min_element() >= 0.0, "{f}");
                    assert!(bsdf.pdf(wo, wi).is_finite());
                }
            }
        }
        for &(metallic, roughness) in &[(0.0, 1.0), (1.0, 0.5), (0.0, 0.5)] {
            let bsdf = Bsdf::new(&surface(0.8, metallic, roughness));
            let wo = spherical_direction(grazing, 0.7);
            let p = bsdf_chi2(&bsdf, wo);
            assert!(
                p > 1e-3,
                "metallic {metallic} roughness {roughness} at 89.9°: p-value {p}"
            );
        }
    }
}
