//! The random streams of the Monte Carlo: xoshiro256++ (Blackman & Vigna 2018) seeded by
//! SplitMix64, one independent stream per batch.
//!
//! The model layer keeps its own generator rather than borrowing `sim::rng` (xoshiro256**):
//! the two layers must not depend on each other, and the `++` scrambler has no weak low bits,
//! which matters because the azimuth sampler uses whole 53-bit mantissas of two draws at once.

/// The SplitMix64 output function (Steele, Lea & Flood 2014), a bijective 64-bit mixer.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// xoshiro256++: 256-bit state, period 2^256 − 1, passes BigCrush; about 1 ns a draw.
#[derive(Debug, Clone)]
pub struct Xoshiro256pp {
    s: [u64; 4],
}

impl Xoshiro256pp {
    /// A generator whose state is four consecutive SplitMix64 outputs from `seed`.
    pub fn from_seed(seed: u64) -> Self {
        let mut state = seed;
        let mut next = || {
            state = state.wrapping_add(GOLDEN);
            mix64(state)
        };
        let mut s = [next(), next(), next(), next()];
        if s == [0; 4] {
            // The all-zero state is xoshiro's one fixed point; SplitMix64 cannot produce four
            // zeros in a row, but the guard costs nothing.
            s[0] = GOLDEN;
        }
        Self { s }
    }

    /// The stream of batch `batch` of a run seeded with `seed`. Mixing the two keys through
    /// `mix64` twice makes neighbouring batches (and neighbouring seeds) start from unrelated
    /// states, so a batch's numbers never depend on how many batches or threads there are.
    pub fn for_batch(seed: u64, batch: u64) -> Self {
        let k = mix64(seed ^ mix64(batch.wrapping_add(0x632b_e59b_d9b4_e019)));
        Self::from_seed(k ^ 0xd1b5_4a32_d192_ed03)
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` from the top 53 bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `(0, 1]`, for `−ln ξ` (never infinite).
    #[inline]
    pub fn uniform_open0(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_reference_sequence() {
        // xoshiro256++ from state {1, 2, 3, 4}: the first ten outputs of Vigna's reference C
        // code (also the test vector of the rand_xoshiro crate).
        let mut r = Xoshiro256pp { s: [1, 2, 3, 4] };
        let want: [u64; 10] = [
            41943041,
            58720359,
            3588806011781223,
            3591011842654386,
            9228616714210784205,
            9973669472204895162,
            14011001112246962877,
            12406186145184390807,
            15849039046786891736,
            10450023813501588000,
        ];
        for w in want {
            assert_eq!(r.next_u64(), w);
        }
    }

    #[test]
    fn batch_streams_are_deterministic_and_distinct() {
        let draw = |seed, batch| {
            let mut r = Xoshiro256pp::for_batch(seed, batch);
            [r.next_u64(), r.next_u64(), r.next_u64()]
        };
        assert_eq!(draw(7, 3), draw(7, 3));
        let base = draw(7, 3);
        for (seed, batch) in [(7, 4), (8, 3), (7, 2), (3, 7), (0, 0)] {
            assert_ne!(
                base,
                draw(seed, batch),
                "({seed},{batch}) collides with (7,3)"
            );
        }
    }

    #[test]
    fn uniforms_stay_in_their_intervals_with_the_right_moments() {
        let mut r = Xoshiro256pp::from_seed(5);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            let v = r.uniform_open0();
            assert!(v > 0.0 && v <= 1.0);
            s += u;
            s2 += u * u;
        }
        let m = s / n as f64;
        let var = s2 / n as f64 - m * m;
        // Standard error of the mean is sqrt(1/12/n) ≈ 6.5e-4.
        assert!((m - 0.5).abs() < 3e-3, "mean {m}");
        assert!((var - 1.0 / 12.0).abs() < 1e-3, "variance {var}");
    }
}
