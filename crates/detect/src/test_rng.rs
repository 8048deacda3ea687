//! A small deterministic generator for the unit tests' random scenes.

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
