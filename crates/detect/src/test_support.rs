//! Helpers shared by the unit tests: a small deterministic generator for random scenes, and a
//! keypoint constructor.

use crate::features::Keypoint;

/// Marsaglia's xorshift64 (shifts 13, 7, 17); the state must not be 0.
pub(crate) struct XorShift(pub(crate) u64);

impl XorShift {
    /// The next state, which is also the output.
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// A keypoint at (x, y) pixels, scale 2 px, orientation 0.
pub(crate) fn kp(x: f32, y: f32) -> Keypoint {
    Keypoint {
        x_px: x,
        y_px: y,
        scale_px: 2.0,
        orientation_rad: 0.0,
    }
}
