//! The learner's random numbers: one ChaCha8 stream whose position is saved in checkpoints, so
//! that a resumed run draws the same numbers as an uninterrupted one.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone)]
pub struct LearnerRng(pub ChaCha8Rng);

/// Where a [`LearnerRng`] stands: seed and word position (as decimal text: it is a u128).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed_hex: String,
    pub stream: u64,
    pub word_pos: String,
}

impl LearnerRng {
    pub fn seed_from_u64(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }

    /// shape: `[n]` standard normals.
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.0.sample::<f32, _>(StandardNormal)).collect()
    }

    /// A uniform permutation of `0..n` (Fisher-Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<i64> {
        let mut p: Vec<i64> = (0..n as i64).collect();
        for i in (1..n).rev() {
            let j = self.0.random_range(0..=i);
            p.swap(i, j);
        }
        p
    }

    pub fn state(&self) -> RngState {
        RngState {
            seed_hex: hex::encode(self.0.get_seed()),
            stream: self.0.get_stream(),
            word_pos: self.0.get_word_pos().to_string(),
        }
    }

    pub fn from_state(s: &RngState) -> Result<Self, String> {
        let bytes = hex::decode(&s.seed_hex).map_err(|e| format!("rng seed_hex: {e}"))?;
        let seed: [u8; 32] = bytes.try_into().map_err(|_| "rng seed_hex must be 32 bytes".to_string())?;
        let mut r = ChaCha8Rng::from_seed(seed);
        r.set_stream(s.stream);
        r.set_word_pos(s.word_pos.parse().map_err(|e| format!("rng word_pos: {e}"))?);
        Ok(Self(r))
    }
}
