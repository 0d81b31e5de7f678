//! Counter-based random numbers: every number is a pure function of
//! (seed, pixel, sample, depth, dimension), never of a thread, an order or the clock.
//!
//! Each key word is added to a running hash as SplitMix64 adds its counter (times the golden
//! ratio increment) and mixed with SplitMix64's output function; a number is then the
//! SplitMix64 output at position (depth, dimension) of the path's own stream. There is no
//! state to carry between calls. (A first version xor-ed small words into MurmurHash3's
//! finalizer: neighbouring dimensions came out correlated and the BSDF χ² test caught it.)

/// Dimensions used at one path vertex; a depth owns `DIMS_PER_DEPTH` consecutive dimensions.
pub const DIMS_PER_DEPTH: u32 = 8;

/// Named dimensions inside one depth, so that no two uses of random numbers collide.
pub mod dim {
    /// Pixel jitter x (camera rays only).
    pub const PIXEL_X: u32 = 0;
    /// Pixel jitter y (camera rays only).
    pub const PIXEL_Y: u32 = 1;
    /// Which light next-event estimation samples.
    pub const LIGHT_PICK: u32 = 2;
    /// First coordinate of the point sampled on the light.
    pub const LIGHT_U: u32 = 3;
    /// Second coordinate of the point sampled on the light.
    pub const LIGHT_V: u32 = 4;
    /// Which BSDF lobe is sampled.
    pub const LOBE: u32 = 5;
    /// First coordinate of the BSDF direction sample.
    pub const BSDF_U: u32 = 6;
    /// Second coordinate of the BSDF direction sample.
    pub const BSDF_V: u32 = 7;
    /// Russian roulette reuses the pixel-jitter x slot, free after depth 0 (roulette never
    /// runs at depth 0).
    pub const RR: u32 = 0;
}

/// Stafford's "Mix13" finalizer, the output function of SplitMix64.
#[inline]
fn mix13(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The golden-ratio increment of SplitMix64: consecutive counters land far apart before
/// mixing, so numbers of neighbouring dimensions are independent.
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

#[inline]
fn combine(h: u64, word: u64) -> u64 {
    mix13(h.wrapping_add(word.wrapping_add(1).wrapping_mul(GOLDEN)))
}

/// The key of one path: (seed, pixel, sample) hashed once; dimensions are drawn from it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PathKey(u64);

impl PathKey {
    /// The key of sample `sample` of pixel `pixel` under `seed`.
    pub fn new(seed: u64, pixel: u32, sample: u32) -> Self {
        PathKey(combine(
            combine(mix13(seed ^ 0x5851_f42d_4c95_7f2d), u64::from(pixel)),
            u64::from(sample),
        ))
    }

    /// A uniform number in [0, 1) for dimension `dimension` of depth `depth`.
    #[inline]
    pub fn uniform(self, depth: u32, dimension: u32) -> f32 {
        debug_assert!(dimension < DIMS_PER_DEPTH);
        let counter = u64::from(depth) * u64::from(DIMS_PER_DEPTH) + u64::from(dimension);
        let bits = combine(self.0, counter);
        // 24 high bits give every float in [0, 1) with spacing 2^-24; never 1.0.
        (bits >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Two uniform numbers for consecutive dimensions.
    #[inline]
    pub fn uniform2(self, depth: u32, first: u32) -> [f32; 2] {
        [self.uniform(depth, first), self.uniform(depth, first + 1)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_number_and_different_keys_differ() {
        let a = PathKey::new(1, 10, 3);
        assert_eq!(a.uniform(2, 5), PathKey::new(1, 10, 3).uniform(2, 5));
        assert_ne!(a.uniform(2, 5), PathKey::new(1, 11, 3).uniform(2, 5));
        assert_ne!(a.uniform(2, 5), PathKey::new(2, 10, 3).uniform(2, 5));
        assert_ne!(a.uniform(2, 5), a.uniform(3, 5));
        assert_ne!(a.uniform(2, 5), a.uniform(2, 6));
    }

    /// χ² of pairs of numbers on an 8×8 grid: neighbouring dimensions, depths, samples and
    /// pixels must be independent (63 degrees of freedom: 99.9 % quantile 103.4).
    #[test]
    fn neighbouring_keys_and_dimensions_are_independent() {
        type Pair = fn(u32) -> (f32, f32);
        let pairs: [(&str, Pair); 4] = [
            ("dimension", |i| {
                (
                    PathKey::new(3, i, 0).uniform(1, 3),
                    PathKey::new(3, i, 0).uniform(1, 4),
                )
            }),
            ("depth", |i| {
                (
                    PathKey::new(3, i, 0).uniform(1, 3),
                    PathKey::new(3, i, 0).uniform(2, 3),
                )
            }),
            ("sample", |i| {
                (
                    PathKey::new(3, i, 0).uniform(0, 0),
                    PathKey::new(3, i, 1).uniform(0, 0),
                )
            }),
            ("pixel", |i| {
                (
                    PathKey::new(3, 2 * i, 0).uniform(0, 0),
                    PathKey::new(3, 2 * i + 1, 0).uniform(0, 0),
                )
            }),
        ];
        for (what, pair) in pairs {
            let n = 128_000u32;
            let mut bins = [0u32; 64];
            for i in 0..n {
                let (a, b) = pair(i);
                bins[(a * 8.0) as usize * 8 + (b * 8.0) as usize] += 1;
            }
            let e = f64::from(n) / 64.0;
            let chi2: f64 = bins.iter().map(|&b| (f64::from(b) - e).powi(2) / e).sum();
            assert!(chi2 < 103.4, "{what}: chi2 {chi2}");
        }
    }

    #[test]
    fn uniform_is_in_range_with_correct_mean_and_bins() {
        let mut bins = [0u32; 16];
        let mut sum = 0.0f64;
        let n = 200_000;
        for i in 0..n {
            let u = PathKey::new(7, i, 0).uniform(0, 0);
            assert!((0.0..1.0).contains(&u));
            sum += f64::from(u);
            bins[(u * 16.0) as usize] += 1;
        }
        assert!((sum / f64::from(n) - 0.5).abs() < 0.005);
        // chi-square with 15 degrees of freedom: 99.9 % quantile is 37.7
        let expected = f64::from(n) / 16.0;
        let chi2: f64 = bins
            .iter()
            .map(|&b| (f64::from(b) - expected).powi(2) / expected)
            .sum();
        assert!(chi2 < 37.7, "chi2 {chi2}");
    }
}
