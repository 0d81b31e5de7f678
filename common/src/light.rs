//! Lights and next-event estimation: every emissive triangle is an area light, plus the
//! punctual lights; one light is chosen per shading point by power with an alias table, and
//! a point on it is sampled uniformly by area.
//!
//! Power estimates (used only to choose, so they change noise, never the mean): a triangle
//! emits `π · area · luminance(emission)` per emitting side; a point light `4π · I`, a spot
//! light `2π · I · (1 − (cos_inner + cos_outer)/2)`, a directional light `π r² · E` with r the
//! radius of the scene's bounding sphere. Zero-power lights are never chosen.

use glam::Vec3;
use std::f32::consts::PI;

use crate::ray::{Ray, spawn_ray, spawn_ray_to};
use crate::sampling::{AliasTable, triangle_area, uniform_triangle};
use crate::scene::{PunctualLight, Scene};

/// One light of the set.
#[derive(Clone, Copy, Debug)]
enum Light {
    Triangle { prim: u32, area: f32 },
    Punctual(PunctualLight),
}

/// The scene's lights with the table that picks one by power.
#[derive(Clone, Debug, Default)]
pub struct LightSet {
    lights: Vec<Light>,
    table: Option<AliasTable>,
    /// For each triangle of the scene, its light index (u32::MAX if it does not emit).
    light_of_prim: Vec<u32>,
}

/// A sampled light contribution before its shadow ray is traced.
#[derive(Clone, Copy, Debug)]
pub struct LightSample {
    /// The shadow ray; the light counts if it is not occluded.
    pub shadow_ray: Ray,
    /// Direction toward the light, unit.
    pub wi: Vec3,
    /// Incident radiance (or, for punctual lights, radiance times the delta's measure).
    pub li: Vec3,
    /// Solid-angle pdf of the sample, including the choice of the light.
    pub pdf: f32,
    /// Whether the light is a delta light (no MIS with BSDF sampling).
    pub is_delta: bool,
}

/// Rec. 709 luminance of a linear RGB colour.
pub fn luminance(c: Vec3) -> f32 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

impl LightSet {
    /// The lights of `scene`.
    pub fn new(scene: &Scene) -> LightSet {
        let (lo, hi) = scene.bounds();
        let radius = (hi - lo).length() * 0.5;
        let mut lights = Vec::new();
        let mut weights = Vec::new();
        let mut light_of_prim = vec![u32::MAX; scene.triangle_count()];
        for (i, tri) in scene.positions.iter().enumerate() {
            let material = &scene.materials[scene.material_of[i] as usize];
            if !material.is_emissive() {
                continue;
            }
            let area = triangle_area(tri[0], tri[1], tri[2]);
            let sides = if material.double_sided { 2.0 } else { 1.0 };
            let power = f64::from(PI * area * luminance(material.emissive) * sides);
            if !power.is_finite() || power <= 0.0 {
                continue;
            }
            light_of_prim[i] = lights.len() as u32;
            lights.push(Light::Triangle {
                prim: i as u32,
                area,
            });
            weights.push(power);
        }
        for light in &scene.punctual_lights {
            let power = match *light {
                PunctualLight::Point { intensity, .. } => 4.0 * PI * luminance(intensity),
                PunctualLight::Spot {
                    intensity,
                    cos_inner,
                    cos_outer,
                    ..
                } => 2.0 * PI * luminance(intensity) * (1.0 - 0.5 * (cos_inner + cos_outer)),
                PunctualLight::Directional { irradiance, .. } => {
                    PI * radius * radius * luminance(irradiance)
                }
            };
            let power = f64::from(power);
            if power > 0.0 && power.is_finite() {
                lights.push(Light::Punctual(*light));
                weights.push(power);
            }
        }
        LightSet {
            table: AliasTable::new(&weights),
            lights,
            light_of_prim,
        }
    }

    /// Number of lights that can be chosen.
    pub fn len(&self) -> usize {
        self.lights.len()
    }

    /// Whether no light can be chosen.
    pub fn is_empty(&self) -> bool {
        self.lights.is_empty()
    }

    /// The solid-angle pdf with which [`LightSet::sample`] would have produced the point of
    /// emitting triangle `prim` seen at distance `t` under cosine `cos_light` at the light.
    pub fn pdf_triangle(&self, prim: u32, t: f32, cos_light: f32) -> f32 {
        let (Some(table), Some(&index)) = (&self.table, self.light_of_prim.get(prim as usize))
        else {
            return 0.0;
        };
        if index == u32::MAX || cos_light <= 0.0 {
            return 0.0;
        }
        let Light::Triangle { area, .. } = self.lights[index as usize] else {
            return 0.0;
        };
        table.pmf(index as usize) * t * t / (area * cos_light)
    }

    /// Samples a light for shading point `p` (geometric normal `ng`) with three uniform
    /// numbers: which light, then a point on it. A point on an emitter that faces away from
    /// `p` (or emits nothing there) is culled: `None`, no shadow ray; with `keep_culled` it
    /// comes back with zero radiance and zero pdf instead (the skip forced off).
    pub fn sample(
        &self,
        scene: &Scene,
        p: Vec3,
        ng: Vec3,
        u_pick: f32,
        u: [f32; 2],
        keep_culled: bool,
    ) -> Option<LightSample> {
        let table = self.table.as_ref()?;
        let (index, pmf) = table.sample(u_pick);
        match self.lights[index] {
            Light::Triangle { prim, area } => {
                let (b1, b2) = uniform_triangle(u);
                let hp = scene.light_point(prim, b1, b2);
                let to = hp.p - p;
                let dist2 = to.length_squared();
                if dist2.is_nan() || dist2 <= 0.0 {
                    return None;
                }
                let wi = to / dist2.sqrt();
                let cos_light = -wi.dot(hp.ng);
                let cos_light = if hp.double_sided {
                    cos_light.abs()
                } else {
                    cos_light
                };
                let culled = cos_light <= 0.0 || hp.emission == Vec3::ZERO;
                if culled && !keep_culled {
                    return None;
                }
                let pdf = if culled {
                    0.0
                } else {
                    pmf * dist2 / (area * cos_light)
                };
                let shadow_ray = spawn_ray_to(p, ng, hp.p, hp.ng);
                Some(LightSample {
                    shadow_ray,
                    wi,
                    li: if culled { Vec3::ZERO } else { hp.emission },
                    pdf,
                    is_delta: false,
                })
            }
            Light::Punctual(light) => {
                let (wi, li, shadow_ray) = match light {
                    PunctualLight::Point {
                        position,
                        intensity,
                    } => {
                        let to = position - p;
                        let d2 = to.length_squared();
                        let wi = to / d2.sqrt();
                        (wi, intensity / d2, spawn_ray_to(p, ng, position, -wi))
                    }
                    PunctualLight::Spot {
                        position,
                        direction,
                        intensity,
                        cos_inner,
                        cos_outer,
                    } => {
                        let to = position - p;
                        let d2 = to.length_squared();
                        let wi = to / d2.sqrt();
                        let cos = (-wi).dot(direction);
                        let t =
                            ((cos - cos_outer) / (cos_inner - cos_outer).max(1e-6)).clamp(0.0, 1.0);
                        (
                            wi,
                            intensity * (t * t) / d2,
                            spawn_ray_to(p, ng, position, -wi),
                        )
                    }
                    PunctualLight::Directional {
                        direction,
                        irradiance,
                    } => {
                        let wi = -direction;
                        (wi, irradiance, spawn_ray(p, ng, wi))
                    }
                };
                if !wi.is_finite() || li == Vec3::ZERO {
                    return None;
                }
                Some(LightSample {
                    shadow_ray,
                    wi,
                    li,
                    pdf: pmf,
                    is_delta: true,
                })
            }
        }
    }
}
