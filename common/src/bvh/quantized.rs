//! Experiment: four-wide nodes quantized to one cache line (64 bytes instead of 128), each
//! child box stored as 8-bit offsets from the node's origin in power-of-two steps per axis
//! (Ylitie et al. 2017, as Embree's compressed nodes), rounded outwards so that the decoded
//! box contains the exact one. The node test is the exact one on the decoded boxes, so the
//! closest hit is the per-ray one; a descent fetches half the lines.

use bytemuck::Zeroable;
use glam::Vec4;
use pulp::x86::V3;

use super::wide::{self, Node4, PreparedRay, WIDEN};
use super::{Bvh, Descent, TraceCounters, reported, unfound};
use crate::ray::{Hit, Ray};

/// A quantized four-wide node.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
pub struct QNode4 {
    origin: [f32; 3],
    exp: [i8; 3],
    valid: u8,
    count: [u8; 4],
    lo: [[u8; 4]; 3],
    hi: [[u8; 4]; 3],
    child: [u32; 4],
}

#[inline(always)]
fn step_of(e: i8) -> f32 {
    f32::from_bits(((i32::from(e) + 127) as u32) << 23)
}

#[inline(always)]
fn decoded(origin: f32, step: f32, q: u8) -> f32 {
    origin + f32::from(q) * step
}

/// Four bytes as four floats (a zero extension and a conversion).
#[inline(always)]
fn widen_bytes(simd: V3, b: [u8; 4]) -> Vec4 {
    let v = simd.sse2._mm_cvtsi32_si128(i32::from_le_bytes(b));
    Vec4::from(simd.sse2._mm_cvtepi32_ps(simd.sse4_1._mm_cvtepu8_epi32(v)))
}

impl QNode4 {
    fn quantize(n: &Node4) -> QNode4 {
        let mut q = QNode4 {
            origin: [0.0; 3],
            exp: [-126; 3],
            valid: n.valid as u8,
            count: n
                .count
                .map(|c| u8::try_from(c).expect("leaves of at most 255")),
            lo: [[0; 4]; 3],
            hi: [[0; 4]; 3],
            child: n.child,
        };
        let lanes: Vec<usize> = (0..4).filter(|l| n.valid >> l & 1 == 1).collect();
        for axis in 0..3 {
            let Some(origin) = lanes.iter().map(|&l| n.min[axis][l]).reduce(f32::min) else {
                continue;
            };
            let top = lanes.iter().map(|&l| n.max[axis][l]).fold(origin, f32::max);
            let ext = top - origin;
            let mut e = if ext > 0.0 {
                ((ext / 255.0).log2().ceil() as i32).clamp(-126, 127)
            } else {
                -126
            };
            while e < 127 && decoded(origin, step_of(e as i8), 255) < top {
                e += 1;
            }
            let step = step_of(e as i8);
            assert!(decoded(origin, step, 255) >= top);
            q.origin[axis] = origin;
            q.exp[axis] = e as i8;
            for &l in &lanes {
                let (min, max) = (n.min[axis][l], n.max[axis][l]);
                let mut lo = ((min - origin) / step).floor().clamp(0.0, 255.0) as u8;
                while lo > 0 && decoded(origin, step, lo) > min {
                    lo -= 1;
                }
                assert!(decoded(origin, step, lo) <= min);
                let mut hi = ((max - origin) / step).ceil().clamp(0.0, 255.0) as u8;
                while hi < 255 && decoded(origin, step, hi) < max {
                    hi += 1;
                }
                assert!(decoded(origin, step, hi) >= max);
                q.lo[axis][l] = lo;
                q.hi[axis][l] = hi;
            }
        }
        q
    }

    /// The node with its decoded boxes (each containing the exact one).
    #[inline(always)]
    fn decode(&self, simd: V3) -> Node4 {
        let mut n = Node4::zeroed();
        for axis in 0..3 {
            let o = Vec4::splat(self.origin[axis]);
            let s = Vec4::splat(step_of(self.exp[axis]));
            n.min[axis] = o + widen_bytes(simd, self.lo[axis]) * s;
            n.max[axis] = o + widen_bytes(simd, self.hi[axis]) * s;
        }
        n.child = self.child;
        n.count = self.count.map(u16::from);
        n.valid = u32::from(self.valid);
        n
    }
}

impl Bvh {
    /// The nodes, quantized.
    pub fn quantized(&self) -> Vec<QNode4> {
        self.nodes.iter().map(QNode4::quantize).collect()
    }

    /// As [`Bvh::closest_interleaved`], over the quantized nodes `q`.
    pub fn closest_interleaved_quantized(
        &self,
        q: &[QNode4],
        rays: &[Ray],
        ids: &[u32],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        counters.rays += ids.len() as u64;
        if q.is_empty() {
            return;
        }
        let rays: Vec<Ray> = ids.iter().map(|&id| rays[id as usize]).collect();
        let simd = V3::try_new().expect("the experiment needs AVX2");
        simd.vectorize(|| self.interleave_q(simd, q, &rays, out, counters, at_once));
    }

    #[inline(always)]
    fn interleave_q(
        &self,
        simd: V3,
        q: &[QNode4],
        rays: &[Ray],
        out: &mut [Hit],
        counters: &mut TraceCounters,
        at_once: usize,
    ) {
        let mut slots: Vec<(usize, PreparedRay, Descent, Hit)> = Vec::new();
        let mut next = 0;
        while slots.len() < at_once.max(1) && next < rays.len() {
            let mut d = Descent::new();
            d.start(0);
            slots.push((next, PreparedRay::new(&rays[next]), d, unfound(&rays[next])));
            next += 1;
        }
        let mut active = vec![true; slots.len()];
        let mut live = slots.len();
        while live > 0 {
            for (slot, on) in slots.iter_mut().zip(active.iter_mut()) {
                if !*on {
                    continue;
                }
                let (k, pr, d, best) = slot;
                if self.step_q(simd, q, pr, d, counters, best) {
                    continue;
                }
                out[*k] = reported(best);
                if let Some(r) = rays.get(next) {
                    d.start(0);
                    (*pr, *best) = (PreparedRay::new(r), unfound(r));
                    *k = next;
                    next += 1;
                } else {
                    *on = false;
                    live -= 1;
                }
            }
        }
    }

    #[inline(always)]
    fn prefetch_q(&self, q: &[QNode4], (child, count): (u32, u16)) {
        if count > 0 {
            self.prefetch((child, count));
        } else {
            mem_prefetch::prefetch_read_data::<_, 3>(&q[child as usize]);
        }
    }

    #[inline(always)]
    fn step_q(
        &self,
        simd: V3,
        q: &[QNode4],
        pr: &PreparedRay,
        d: &mut Descent,
        counters: &mut TraceCounters,
        best: &mut Hit,
    ) -> bool {
        let (child, count) = d.current;
        if count > 0 {
            self.leaf(pr, (child, count), counters, |_, _| false, best);
        } else {
            let node = q[child as usize].decode(simd);
            counters.node_fetches += 1;
            counters.node_tests += u64::from(node.valid.count_ones());
            let (mask, t0) = pr.enter4(&node, best.t);
            if mask != 0 {
                let nears = t0.to_array();
                let (order, n) = wide::lanes_by(mask, nears);
                for &lane in order[1..n].iter().rev() {
                    d.stack
                        .push((node.child[lane], node.count[lane], nears[lane]));
                }
                d.current = (node.child[order[0]], node.count[order[0]]);
                self.prefetch_q(q, d.current);
                return true;
            }
        }
        loop {
            match d.stack.pop() {
                Some((next, count, near)) if near <= best.t * WIDEN => {
                    d.current = (next, count);
                    self.prefetch_q(q, d.current);
                    return true;
                }
                Some(_) => {}
                None => return false,
            }
        }
    }
}
