//! Counter-based normal samples: sample `i` of a stream is a pure function of (seed, i), so
//! the CPU and WGSL backends can draw identical CEM candidates in any order or thread.
//! Uniforms come from a SplitMix64-style finaliser of (seed, counter); normals from the
//! Box–Muller transform of two of them.

#[inline]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in (0, 1], 24 bits (what an f32 holds exactly, and what WGSL reproduces).
#[inline]
pub fn uniform(seed: u64, counter: u64) -> f32 {
    let bits = mix(seed ^ mix(counter.wrapping_add(0x9E37_79B9_7F4A_7C15)));
    ((bits >> 40) as f32 + 1.0) * (1.0 / 16_777_216.0)
}

/// Standard normal for sample `counter` of stream `seed`.
#[inline]
pub fn normal(seed: u64, counter: u64) -> f32 {
    let u1 = uniform(seed, counter.wrapping_mul(2));
    let u2 = uniform(seed, counter.wrapping_mul(2).wrapping_add(1));
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}
