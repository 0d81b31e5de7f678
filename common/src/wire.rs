//! The packed little-endian encodings of rays and hits that cross process boundaries
//! (DESIGN.md, "The farm"): a ray is 28 bytes (origin, direction, t_max as f32), a hit 16
//! bytes (t as f32, primitive id as u32, barycentrics as f32). Decoding checks lengths and
//! values, so a bad message is refused, never traced.

use glam::Vec3;

use crate::ray::{Hit, Ray};

/// Bytes per encoded ray.
pub const RAY_BYTES: usize = 28;
/// Bytes per encoded hit.
pub const HIT_BYTES: usize = 16;

/// Why a packed array was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    /// The byte length is not a multiple of the element size.
    #[error("{what}: {len} bytes is not a multiple of {size}")]
    Length {
        /// rays or hits.
        what: &'static str,
        /// The length received.
        len: usize,
        /// The element size.
        size: usize,
    },
    /// An element holds a value no tracer produces.
    #[error("{what} {index}: {problem}")]
    Value {
        /// ray or hit.
        what: &'static str,
        /// Its index in the array.
        index: usize,
        /// What is wrong.
        problem: &'static str,
    },
}

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Encodes rays.
pub fn encode_rays(rays: &[Ray]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rays.len() * RAY_BYTES);
    for r in rays {
        for v in [
            r.origin.x, r.origin.y, r.origin.z, r.dir.x, r.dir.y, r.dir.z, r.t_max,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Decodes rays, refusing non-finite origins and directions, directions that are not unit
/// length (within 1e-3) and negative or NaN `t_max`.
pub fn decode_rays(bytes: &[u8]) -> Result<Vec<Ray>, WireError> {
    if bytes.len() % RAY_BYTES != 0 {
        return Err(WireError::Length {
            what: "rays",
            len: bytes.len(),
            size: RAY_BYTES,
        });
    }
    bytes
        .chunks_exact(RAY_BYTES)
        .enumerate()
        .map(|(index, c)| {
            let origin = Vec3::new(f32_at(c, 0), f32_at(c, 4), f32_at(c, 8));
            let dir = Vec3::new(f32_at(c, 12), f32_at(c, 16), f32_at(c, 20));
            let t_max = f32_at(c, 24);
            let bad = |problem| WireError::Value {
                what: "ray",
                index,
                problem,
            };
            if !origin.is_finite() || !dir.is_finite() {
                return Err(bad("origin or direction is not finite"));
            }
            if (dir.length() - 1.0).abs() > 1e-3 {
                return Err(bad("direction is not unit length"));
            }
            if t_max.is_nan() || t_max < 0.0 {
                return Err(bad("t_max is negative or NaN"));
            }
            Ok(Ray { origin, dir, t_max })
        })
        .collect()
}

/// Encodes hits.
pub fn encode_hits(hits: &[Hit]) -> Vec<u8> {
    let mut out = Vec::with_capacity(hits.len() * HIT_BYTES);
    for h in hits {
        out.extend_from_slice(&h.t.to_le_bytes());
        out.extend_from_slice(&h.prim.to_le_bytes());
        out.extend_from_slice(&h.u.to_le_bytes());
        out.extend_from_slice(&h.v.to_le_bytes());
    }
    out
}

/// Decodes hits, refusing a hit with a NaN distance or barycentrics.
pub fn decode_hits(bytes: &[u8]) -> Result<Vec<Hit>, WireError> {
    if bytes.len() % HIT_BYTES != 0 {
        return Err(WireError::Length {
            what: "hits",
            len: bytes.len(),
            size: HIT_BYTES,
        });
    }
    bytes
        .chunks_exact(HIT_BYTES)
        .enumerate()
        .map(|(index, c)| {
            let h = Hit {
                t: f32_at(c, 0),
                prim: u32::from_le_bytes([c[4], c[5], c[6], c[7]]),
                u: f32_at(c, 8),
                v: f32_at(c, 12),
            };
            if h.t.is_nan() || h.u.is_nan() || h.v.is_nan() {
                return Err(WireError::Value {
                    what: "hit",
                    index,
                    problem: "a value is NaN",
                });
            }
            Ok(h)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_and_hits_roundtrip_bit_exactly() {
        let rays = vec![
            Ray {
                origin: Vec3::new(1.5, -2.0, 1e7),
                dir: Vec3::new(0.0, 0.6, 0.8),
                t_max: f32::INFINITY,
            },
            Ray {
                origin: Vec3::ZERO,
                dir: Vec3::X,
                t_max: 3.25,
            },
        ];
        let bytes = encode_rays(&rays);
        assert_eq!(bytes.len(), 2 * RAY_BYTES);
        assert_eq!(decode_rays(&bytes).expect("decode"), rays);
        let hits = vec![
            Hit::MISS,
            Hit {
                t: 1.0,
                prim: 7,
                u: 0.25,
                v: 0.5,
            },
        ];
        assert_eq!(decode_hits(&encode_hits(&hits)).expect("decode"), hits);
    }

    #[test]
    fn bad_arrays_are_refused() {
        assert!(matches!(
            decode_rays(&[0u8; 27]),
            Err(WireError::Length { .. })
        ));
        assert!(matches!(
            decode_hits(&[0u8; 17]),
            Err(WireError::Length { .. })
        ));
        let nan = encode_rays(&[Ray {
            origin: Vec3::NAN,
            dir: Vec3::X,
            t_max: 1.0,
        }]);
        assert!(matches!(
            decode_rays(&nan),
            Err(WireError::Value { index: 0, .. })
        ));
        let long = encode_rays(&[Ray {
            origin: Vec3::ZERO,
            dir: Vec3::splat(1.0),
            t_max: 1.0,
        }]);
        assert!(matches!(decode_rays(&long), Err(WireError::Value { .. })));
        let negative = encode_rays(&[Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
            t_max: -1.0,
        }]);
        assert!(decode_rays(&negative).is_err());
    }
}
