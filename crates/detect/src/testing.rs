//! Helpers for tests, here and in the crates downstream (`mapdelta-change`): a small
//! deterministic generator for random scenes, a keypoint constructor, and the reference
//! matcher the optimised one is tested and benchmarked against. Not part of the API.

pub use crate::matching::directed_match_reference;

use crate::features::Keypoint;

/// Marsaglia's xorshift64 (shifts 13, 7, 17); the state must not be 0.
pub struct XorShift(pub u64);

impl XorShift {
    /// The next state, which is also the output.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// A keypoint at (x, y) pixels, scale 2 px, orientation 0.
pub fn kp(x: f32, y: f32) -> Keypoint {
    Keypoint {
        x_px: x,
        y_px: y,
        scale_px: 2.0,
        orientation_rad: 0.0,
    }
}
