//! The per-path stages of the integrator, shared by the classic and the wavefront loops so
//! that both compute the same bits: camera ray generation, shading of a hit (emission with
//! MIS, next-event estimation, BSDF sampling, Russian roulette) and the resolution of a
//! shadow ray. No function here traces a ray: tracing is the caller's business.
//!
//! Unidirectional path tracing with next-event estimation; bounces are counted as in
//! pbrt-v4: `max_depth` = 1 is direct lighting only, emission seen straight from the camera
//! always counts. Russian roulette starts at `rr_depth` and keeps a path with probability
//! `min(1, max throughput component)`, dividing by it (unbiased).

use glam::Vec3;

use clustrace_common::bsdf::Bsdf;
use clustrace_common::camera::Camera;
use clustrace_common::film::FirstHit;
use clustrace_common::light::LightSet;
use clustrace_common::ray::{Hit, Ray, spawn_ray};
use clustrace_common::rng::{PathKey, dim};
use clustrace_common::sampling::{Frame, power_heuristic};
use clustrace_common::scene::Scene;

/// How direct light is estimated. Every strategy is unbiased, so their images agree within
/// noise; MIS (the default) is the one with the least noise on most scenes.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum LightSampling {
    /// Light sampling and BSDF sampling, weighted by the power heuristic.
    #[default]
    Mis,
    /// Light sampling only (next-event estimation); emission found by BSDF sampling is
    /// ignored after the camera ray.
    Nee,
    /// BSDF sampling only: emitters count when a path hits them; only lights that BSDF
    /// sampling cannot hit (punctual lights) are sampled.
    Bsdf,
}

/// Work a path's shading did or skipped, summed into the stats (`totals.work`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ShadeWork {
    /// Shading points whose BSDF has a GGX lobe (GGX evaluated there).
    pub ggx_points: u64,
    /// Shading points without one: GGX evaluation skipped.
    pub ggx_skipped: u64,
    /// Texture reads (base colour, metallic-roughness, emissive) of shading points.
    pub texture_lookups: u64,
    /// Light samples that made no shadow ray: the light faces away, emits nothing there, or
    /// lies behind the surface (BSDF zero).
    pub shadow_rays_skipped: u64,
}

impl ShadeWork {
    /// Adds `other` into `self`.
    pub fn add(&mut self, other: &ShadeWork) {
        self.ggx_points += other.ggx_points;
        self.ggx_skipped += other.ggx_skipped;
        self.texture_lookups += other.texture_lookups;
        self.shadow_rays_skipped += other.shadow_rays_skipped;
    }

    /// Adds one path's work into `self`.
    pub fn add_path(&mut self, path: &PathWork) {
        self.ggx_points += u64::from(path.ggx_points);
        self.ggx_skipped += u64::from(path.ggx_skipped);
        self.texture_lookups += u64::from(path.texture_lookups);
        self.shadow_rays_skipped += u64::from(path.shadow_rays_skipped);
    }
}

/// [`ShadeWork`] of one path, counted in 32 bits (a path shades at most a few per depth):
/// every path state carries it, and the shade stage reads and writes every live path's
/// state at every depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PathWork {
    /// See [`ShadeWork::ggx_points`].
    pub ggx_points: u32,
    /// See [`ShadeWork::ggx_skipped`].
    pub ggx_skipped: u32,
    /// See [`ShadeWork::texture_lookups`].
    pub texture_lookups: u32,
    /// See [`ShadeWork::shadow_rays_skipped`].
    pub shadow_rays_skipped: u32,
}

/// The state of one path between stages; `path id` is its index in the pass.
#[derive(Clone, Copy, Debug)]
pub struct PathState {
    /// The pixel the path belongs to.
    pub pixel: u32,
    /// The path's random-number key (pixel, sample, seed).
    pub key: PathKey,
    /// Product of BSDF weights so far.
    pub throughput: Vec3,
    /// Radiance gathered so far.
    pub radiance: Vec3,
    /// Whether the camera ray hit geometry.
    pub alpha: f32,
    /// The depth of the next hit to shade (0 = the camera ray's hit).
    pub depth: u32,
    /// The solid-angle pdf of the BSDF sample that made the current ray (for MIS).
    pub bsdf_pdf: f32,
    /// What its shading did and skipped so far.
    pub work: PathWork,
    /// What its camera ray hit (the AOVs; zero if it missed).
    pub first: FirstHit,
}

/// What shading a hit asks for next.
#[derive(Clone, Copy, Debug, Default)]
pub struct ShadeResult {
    /// A shadow ray and the radiance it adds if unoccluded.
    pub shadow: Option<(Ray, Vec3)>,
    /// The next ray of the path, if it continues.
    pub next: Option<Ray>,
}

/// Everything shading reads; shared by all paths of a render.
pub struct ShadingContext<'a> {
    /// Pixels in camera-ray order ([`super::tile_order`]; in adaptive rounds, the pixels
    /// still sampling, in that order).
    pub pixel_order: &'a [u32],
    /// The first sample index of the round: path `p` is sample `sample_base + p / pixels`.
    pub sample_base: u32,
    /// The scene.
    pub scene: &'a Scene,
    /// Its lights.
    pub lights: &'a LightSet,
    /// The camera.
    pub camera: Camera,
    /// Image width (pixels are numbered row by row).
    pub width: u32,
    /// Bounce limit.
    pub max_depth: u32,
    /// First depth at which Russian roulette may end a path.
    pub rr_depth: u32,
    /// Radiance of paths that leave the scene.
    pub background: Vec3,
    /// The seed.
    pub seed: u64,
    /// How direct light is estimated.
    pub light_sampling: LightSampling,
    /// Do the work skips would avoid (`--no-skip`): GGX terms are evaluated without a lobe,
    /// shadow rays toward culled light samples are traced; both add nothing.
    pub no_skip: bool,
}

impl ShadingContext<'_> {
    /// The path numbered `p` (sample `sample_base + p / pixels` of the pixel of rank
    /// `p % pixels` in `pixel_order`) and its camera ray.
    pub fn numbered_path(&self, p: u64) -> (PathState, Ray) {
        let pixels = self.pixel_order.len() as u64;
        self.camera_path(
            self.pixel_order[(p % pixels) as usize],
            self.sample_base + (p / pixels) as u32,
        )
    }

    /// The path of sample `sample` of pixel `pixel` and its camera ray (depth 0).
    pub fn camera_path(&self, pixel: u32, sample: u32) -> (PathState, Ray) {
        let key = PathKey::new(self.seed, pixel, sample);
        let [jx, jy] = key.uniform2(0, dim::PIXEL_X);
        let (x, y) = (
            (pixel % self.width) as f32 + jx,
            (pixel / self.width) as f32 + jy,
        );
        let state = PathState {
            pixel,
            key,
            throughput: Vec3::ONE,
            radiance: Vec3::ZERO,
            alpha: 0.0,
            depth: 0,
            bsdf_pdf: 0.0,
            work: PathWork::default(),
            first: FirstHit::default(),
        };
        (state, self.camera.ray(x, y))
    }

    /// Shades the closest hit `hit` of `ray`, the current ray of `state`.
    pub fn shade(&self, state: &mut PathState, ray: &Ray, hit: &Hit) -> ShadeResult {
        let depth = state.depth;
        if !hit.is_hit() {
            state.radiance += state.throughput * self.background;
            return ShadeResult::default();
        }
        let hp = self.scene.hit_point(hit.prim, hit.u, hit.v);
        let wo_world = -ray.dir;
        // Emission, weighted against light sampling unless seen from the camera.
        let front = wo_world.dot(hp.ng) > 0.0;
        if depth == 0 {
            state.alpha = 1.0;
            state.first = FirstHit {
                albedo: hp.surface.base_color,
                normal: if front { hp.ns } else { -hp.ns },
                depth: hit.t * ray.dir.length(),
            };
        }
        if hp.surface.emission != Vec3::ZERO && (front || hp.double_sided) {
            let weight = match self.light_sampling {
                _ if depth == 0 => 1.0,
                LightSampling::Mis => {
                    let light_pdf =
                        self.lights
                            .pdf_triangle(hit.prim, hit.t, wo_world.dot(hp.ng).abs());
                    power_heuristic(state.bsdf_pdf, light_pdf)
                }
                // An emitter light sampling can never pick (zero pdf) keeps its emission.
                LightSampling::Nee => {
                    let light_pdf =
                        self.lights
                            .pdf_triangle(hit.prim, hit.t, wo_world.dot(hp.ng).abs());
                    if light_pdf > 0.0 { 0.0 } else { 1.0 }
                }
                LightSampling::Bsdf => 1.0,
            };
            state.radiance += state.throughput * hp.surface.emission * weight;
        }
        if depth >= self.max_depth {
            return ShadeResult::default();
        }
        // Two-sided shading: the frame faces the side the ray came from.
        let (ng, ns) = if front {
            (hp.ng, hp.ns)
        } else {
            (-hp.ng, -hp.ns)
        };
        let frame = Frame::from_normal(ns);
        let bsdf = match self.no_skip {
            false => Bsdf::new(&hp.surface),
            true => Bsdf::new(&hp.surface).forcing_ggx(),
        };
        if bsdf.evaluates_ggx() {
            state.work.ggx_points += 1;
        } else {
            state.work.ggx_skipped += 1;
        }
        state.work.texture_lookups += self.scene.materials
            [self.scene.material_of[hit.prim as usize] as usize]
            .texture_count();
        let wo = frame.to_local(wo_world);
        let out = bsdf.outgoing(wo);
        let key = state.key;

        let mut result = ShadeResult::default();
        let sampled = self.lights.sample(
            self.scene,
            hp.p,
            ng,
            key.uniform(depth, dim::LIGHT_PICK),
            key.uniform2(depth, dim::LIGHT_U),
            self.no_skip,
        );
        let mut shadow_skipped = sampled.is_none() && !self.lights.is_empty();
        if let Some(ls) = sampled {
            let wi = frame.to_local(ls.wi);
            let (f, bsdf_pdf) = bsdf.eval_pdf(&out, wi);
            let f = f * wi.z.abs();
            let contribution = if f != Vec3::ZERO && ls.pdf > 0.0 {
                let weight = match self.light_sampling {
                    _ if ls.is_delta => 1.0,
                    LightSampling::Mis => power_heuristic(ls.pdf, bsdf_pdf),
                    LightSampling::Nee => 1.0,
                    LightSampling::Bsdf => 0.0,
                };
                state.throughput * f * ls.li * (weight / ls.pdf)
            } else {
                Vec3::ZERO
            };
            if contribution != Vec3::ZERO || self.no_skip {
                // Forced off, the skip traces the ray and adds nothing.
                result.shadow = Some((ls.shadow_ray, contribution));
            } else {
                shadow_skipped = true;
            }
        }
        if shadow_skipped {
            state.work.shadow_rays_skipped += 1;
        }

        let Some(s) = bsdf.sample_from(
            &out,
            key.uniform(depth, dim::LOBE),
            key.uniform2(depth, dim::BSDF_U),
        ) else {
            return result;
        };
        state.throughput *= s.f * (s.wi.z.abs() / s.pdf);
        state.bsdf_pdf = s.pdf;
        state.depth = depth + 1;
        let max = state.throughput.max_element();
        if max.is_nan() || max <= 0.0 || !state.throughput.is_finite() {
            return result;
        }
        if state.depth >= self.rr_depth && max < 1.0 {
            if key.uniform(state.depth, dim::RR) >= max {
                return result;
            }
            state.throughput /= max;
        }
        result.next = Some(spawn_ray(hp.p, ng, frame.to_world(s.wi)));
        result
    }
}
