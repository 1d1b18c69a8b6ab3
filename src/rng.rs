//! Random streams that checkpoints save, so a resumed run draws the very numbers an
//! unstopped one would.
//!
//! [`StreamRng`] is xoshiro256++ seeded through SplitMix64: the generator and the seeding of
//! rand's `SmallRng` on 64-bit targets, output for output (a test holds it to that), so a
//! stream moved from `SmallRng` to it keeps every number it drew. What `SmallRng` lacks is
//! access to its state; this one's four words serialise (`{"s": [..]}` in JSON).

use rand::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, try_from = "SavedState")]
pub struct StreamRng {
    s: [u64; 4],
}

/// [`StreamRng`] as read from a file, checked before use.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SavedState {
    s: [u64; 4],
}

impl TryFrom<SavedState> for StreamRng {
    type Error = &'static str;

    /// The all-zero state is a fixed point (every draw 0): no generator reaches it, so a
    /// file that holds it is damaged.
    fn try_from(saved: SavedState) -> Result<Self, Self::Error> {
        if saved.s == [0; 4] {
            return Err("a random stream state of all zeros (the file is damaged)");
        }
        Ok(Self { s: saved.s })
    }
}

impl SeedableRng for StreamRng {
    type Seed = [u8; 32];

    fn from_seed(seed: [u8; 32]) -> Self {
        let mut s = [0u64; 4];
        for (word, bytes) in s.iter_mut().zip(seed.chunks_exact(8)) {
            *word = u64::from_le_bytes(bytes.try_into().expect("8-byte chunk"));
        }
        // The all-zero state is a fixed point of xoshiro; rand maps it to seed 0 too.
        if s == [0; 4] {
            return Self::seed_from_u64(0);
        }
        Self { s }
    }

    fn seed_from_u64(mut state: u64) -> Self {
        const PHI: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut s = [0u64; 4];
        for word in &mut s {
            state = state.wrapping_add(PHI);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            *word = z ^ (z >> 31);
        }
        Self { s }
    }
}

impl RngCore for StreamRng {
    fn next_u32(&mut self) -> u32 {
        // The upper bits: the lowest ones have linear dependencies.
        (self.next_u64() >> 32) as u32
    }

    fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let out = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        out
    }

    fn fill_bytes(&mut self, dst: &mut [u8]) {
        rand::rand_core::impls::fill_bytes_via_next(self, dst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand::rngs::SmallRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn draws_what_small_rng_draws() {
        for seed in [0u64, 1, 7, 0x9e37_79b9_7f4a_7c15, u64::MAX] {
            let (mut ours, mut theirs) = (
                StreamRng::seed_from_u64(seed),
                SmallRng::seed_from_u64(seed),
            );
            for _ in 0..200 {
                assert_eq!(ours.next_u64(), theirs.next_u64());
                assert_eq!(ours.next_u32(), theirs.next_u32());
                assert_eq!(
                    ours.random_range(-1.0f32..=1.0),
                    theirs.random_range(-1.0f32..=1.0)
                );
                assert_eq!(
                    ours.random_range(0..1000usize),
                    theirs.random_range(0..1000)
                );
                let (a, b): (f64, f64) = (
                    StandardNormal.sample(&mut ours),
                    StandardNormal.sample(&mut theirs),
                );
                assert_eq!(a.to_bits(), b.to_bits());
            }
            // Whole words, a tail of more than 4 bytes (a u64) and of at most 4 (a u32).
            for len in [16, 15, 12] {
                let (mut x, mut y) = (vec![0u8; len], vec![0u8; len]);
                ours.fill_bytes(&mut x);
                theirs.fill_bytes(&mut y);
                assert_eq!(x, y);
            }
        }
        let seed: [u8; 32] = std::array::from_fn(|i| i as u8 * 7);
        let (mut ours, mut theirs) = (StreamRng::from_seed(seed), SmallRng::from_seed(seed));
        assert_eq!(ours.next_u64(), theirs.next_u64());
        let (mut ours, mut theirs) = (StreamRng::from_seed([0; 32]), SmallRng::from_seed([0; 32]));
        assert_eq!(ours.next_u64(), theirs.next_u64());
    }

    #[test]
    fn a_saved_stream_goes_on_where_it_stopped() {
        let mut rng = StreamRng::seed_from_u64(3);
        for _ in 0..17 {
            rng.next_u64();
        }
        let saved = serde_json::to_string(&rng).unwrap();
        let mut back: StreamRng = serde_json::from_str(&saved).unwrap();
        let ahead: Vec<u64> = (0..50).map(|_| rng.next_u64()).collect();
        let again: Vec<u64> = (0..50).map(|_| back.next_u64()).collect();
        assert_eq!(ahead, again);
        assert!(serde_json::from_str::<StreamRng>(r#"{"s":[1,2,3]}"#).is_err());
        let zero = serde_json::from_str::<StreamRng>(r#"{"s":[0,0,0,0]}"#).unwrap_err();
        assert!(zero.to_string().contains("all zeros"), "{zero}");
    }
}
