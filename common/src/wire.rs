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
    /// The number of elements is not the number asked for.
    #[error("{what}: got {got}, expected {want}")]
    Count {
        /// What was counted.
        what: &'static str,
        /// How many arrived.
        got: usize,
        /// How many were asked for.
        want: usize,
    },
    /// The bytes are not in the expected format.
    #[error("{0}")]
    Format(&'static str),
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
    if !bytes.len().is_multiple_of(RAY_BYTES) {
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
    if !bytes.len().is_multiple_of(HIT_BYTES) {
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

/// Checks the closest hits a worker returned for `rays`: one per ray, a miss exactly in the
/// [`Hit::MISS`] encoding, a hit on a triangle below `triangles` at a finite `0 < t <= t_max`
/// with barycentrics in the triangle. Returns the index of the first bad hit and why.
pub fn check_hits(hits: &[Hit], rays: &[Ray], triangles: usize) -> Result<(), WireError> {
    if hits.len() != rays.len() {
        return Err(WireError::Count {
            what: "hits",
            got: hits.len(),
            want: rays.len(),
        });
    }
    for (index, (h, r)) in hits.iter().zip(rays).enumerate() {
        let bad = |problem| {
            Err(WireError::Value {
                what: "hit",
                index,
                problem,
            })
        };
        if !h.is_hit() {
            if h.t.to_bits() != Hit::MISS.t.to_bits() || h.u != 0.0 || h.v != 0.0 {
                return bad("a miss is not encoded as the miss value");
            }
            continue;
        }
        if h.prim as usize >= triangles {
            return bad("primitive id out of range");
        }
        if !h.t.is_finite() || h.t <= 0.0 || h.t > r.t_max {
            return bad("t outside the ray's interval");
        }
        const SLACK: f32 = 1e-4;
        if !(h.u >= -SLACK && h.v >= -SLACK && h.u + h.v <= 1.0 + SLACK) {
            return bad("barycentrics outside the triangle");
        }
    }
    Ok(())
}

/// Decodes occlusion results: one byte per ray, 0 (free) or 1 (blocked).
pub fn decode_occlusion(bytes: &[u8], rays: usize) -> Result<Vec<bool>, WireError> {
    if bytes.len() != rays {
        return Err(WireError::Count {
            what: "occlusion results",
            got: bytes.len(),
            want: rays,
        });
    }
    bytes
        .iter()
        .enumerate()
        .map(|(index, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(WireError::Value {
                what: "occlusion result",
                index,
                problem: "neither 0 nor 1",
            }),
        })
        .collect()
}

/// Lowercase hex of bytes (scene hashes in messages and file names).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// First bytes of an encoded scene geometry.
const GEOMETRY_MAGIC: &[u8; 8] = b"CTGEOM1\0";

/// Encodes the triangles a worker builds its BVH from: a magic, the triangle count (u64) and
/// nine f32 per triangle. These bytes are what the farm ships and what its hash names.
pub fn encode_geometry(tris: &[[Vec3; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + tris.len() * 36);
    out.extend_from_slice(GEOMETRY_MAGIC);
    out.extend_from_slice(&(tris.len() as u64).to_le_bytes());
    for t in tris {
        for v in t {
            for c in v.to_array() {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    out
}

/// Decodes [`encode_geometry`]'s bytes, refusing a wrong magic, a count that does not match
/// the length, and non-finite coordinates.
pub fn decode_geometry(bytes: &[u8]) -> Result<Vec<[Vec3; 3]>, WireError> {
    if bytes.len() < 16 || &bytes[..8] != GEOMETRY_MAGIC {
        return Err(WireError::Format("scene geometry: bad magic or too short"));
    }
    let mut count = [0u8; 8];
    count.copy_from_slice(&bytes[8..16]);
    let count = u64::from_le_bytes(count);
    let body = &bytes[16..];
    if count.checked_mul(36) != Some(body.len() as u64) {
        return Err(WireError::Count {
            what: "scene geometry bytes",
            got: body.len(),
            want: usize::try_from(count.saturating_mul(36)).unwrap_or(usize::MAX),
        });
    }
    body.chunks_exact(36)
        .enumerate()
        .map(|(index, c)| {
            let v = |k: usize| {
                Vec3::new(
                    f32_at(c, k * 12),
                    f32_at(c, k * 12 + 4),
                    f32_at(c, k * 12 + 8),
                )
            };
            let t = [v(0), v(1), v(2)];
            if t.iter().all(|p| p.is_finite()) {
                Ok(t)
            } else {
                Err(WireError::Value {
                    what: "triangle",
                    index,
                    problem: "a coordinate is not finite",
                })
            }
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

    #[test]
    fn geometry_roundtrips_and_bad_geometry_is_refused() {
        let tris = vec![[Vec3::ZERO, Vec3::X, Vec3::new(0.0, 1.0, -2.5)]; 3];
        let bytes = encode_geometry(&tris);
        assert_eq!(bytes.len(), 16 + 3 * 36);
        assert_eq!(decode_geometry(&bytes).expect("decode"), tris);
        assert!(decode_geometry(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode_geometry(b"nonsense-bytes-here").is_err());
        let mut huge = bytes.clone();
        huge[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(
            decode_geometry(&huge),
            Err(WireError::Count { .. })
        ));
        let mut nan = bytes;
        nan[16..20].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            decode_geometry(&nan),
            Err(WireError::Value { index: 0, .. })
        ));
    }

    #[test]
    fn hit_checks_refuse_what_no_tracer_returns() {
        let ray = Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
            t_max: 2.0,
        };
        let good = Hit {
            t: 1.0,
            prim: 3,
            u: 0.25,
            v: 0.5,
        };
        assert!(check_hits(&[good, Hit::MISS], &[ray, ray], 4).is_ok());
        assert!(matches!(
            check_hits(&[good], &[ray, ray], 4),
            Err(WireError::Count { .. })
        ));
        let cases = [
            Hit { prim: 4, ..good },
            Hit { t: 2.5, ..good },
            Hit { t: 0.0, ..good },
            Hit {
                t: f32::INFINITY,
                ..good
            },
            Hit { u: 0.75, ..good },
            Hit {
                t: 1.0,
                ..Hit::MISS
            },
        ];
        for (k, h) in cases.into_iter().enumerate() {
            assert!(
                matches!(
                    check_hits(&[Hit::MISS, h], &[ray, ray], 4),
                    Err(WireError::Value { index: 1, .. })
                ),
                "case {k}: {h:?}"
            );
        }
        assert_eq!(decode_occlusion(&[0, 1], 2).expect("ok"), vec![false, true]);
        assert!(decode_occlusion(&[0, 2], 2).is_err());
        assert!(decode_occlusion(&[0], 2).is_err());
    }
}
