// CEM sampling: z[c, j] = mean[j] + std[j] · normal(seed, base + c·n + j) for every candidate c
// and latent coordinate j (n = H·latent), written into the candidate's chain row, and the
// chain's first entry g_0 = start_goal.
//
// The generator is src/planner/rng.rs bit for bit: a SplitMix64-style finaliser of
// (seed, counter) and Box–Muller over two uniforms. WGSL has no u64, so the 64-bit words are
// vec2<u32> (lo, hi) and the 64-bit multiply is built from 16-bit partial products. Uniform
// bits are exact; normals differ from the CPU only by the last bits of log/cos.
//
// Chain row layout (stride C = gd + H·(l + gd)): [g_0 | z_1 g_1 | z_2 g_2 | … | z_H g_H], so
// the decoder's input [g_{s−1} | z_s] of slot s is one contiguous run at (s − 1)(l + gd).

// `Step`, the dispatch parameters `p`, is prepended from planner_step.wgsl (src/gpu/planner.rs
// and the naga test put it in front of every kernel).

@group(0) @binding(0) var<uniform> p: Step;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;

// Full 32 × 32 → 64-bit product, as (lo, hi).
fn mul_wide(a: u32, b: u32) -> vec2<u32> {
    let a0 = a & 0xffffu;
    let a1 = a >> 16u;
    let b0 = b & 0xffffu;
    let b1 = b >> 16u;
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let p11 = a1 * b1;
    // Below 3·2^16, so it cannot overflow.
    let mid = (p00 >> 16u) + (p01 & 0xffffu) + (p10 & 0xffffu);
    let lo = (p00 & 0xffffu) | (mid << 16u);
    let hi = p11 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u);
    return vec2<u32>(lo, hi);
}

// Low 64 bits of a 64 × 64 product (Rust's wrapping_mul).
fn mul64(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    let ll = mul_wide(a.x, b.x);
    return vec2<u32>(ll.x, ll.y + a.x * b.y + a.y * b.x);
}

fn add64(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    let lo = a.x + b.x;
    let carry = select(0u, 1u, lo < a.x);
    return vec2<u32>(lo, a.y + b.y + carry);
}

// Logical right shift by 0 < s < 32.
fn shr64(a: vec2<u32>, s: u32) -> vec2<u32> {
    return vec2<u32>((a.x >> s) | (a.y << (32u - s)), a.y >> s);
}

fn mix64(z0: vec2<u32>) -> vec2<u32> {
    var z = z0;
    z = mul64(z ^ shr64(z, 30u), vec2<u32>(0x1CE4E5B9u, 0xBF58476Du));
    z = mul64(z ^ shr64(z, 27u), vec2<u32>(0x133111EBu, 0x94D049BBu));
    return z ^ shr64(z, 31u);
}

// Uniform in (0, 1]: the top 24 bits, exactly as rng::uniform.
fn uniform01(seed: vec2<u32>, counter: vec2<u32>) -> f32 {
    let bits = mix64(seed ^ mix64(add64(counter, vec2<u32>(0x7F4A7C15u, 0x9E3779B9u))));
    return (f32(bits.y >> 8u) + 1.0) * (1.0 / 16777216.0);
}

fn normal(seed: vec2<u32>, counter: vec2<u32>) -> f32 {
    // counter·2 and counter·2 + 1 (wrapping, as on the CPU).
    let c2 = vec2<u32>(counter.x << 1u, (counter.y << 1u) | (counter.x >> 31u));
    let u1 = uniform01(seed, c2);
    let u2 = uniform01(seed, vec2<u32>(c2.x | 1u, c2.y));
    let tau = bitcast<f32>(0x40C90FDBu);
    let pi = bitcast<f32>(0x40490FDBu);
    // GPU cos is only specified tightly on [−π, π]; cos(a − 2π) = cos(a), and a − τ is
    // exact in f32 for a in [π, τ] (Sterbenz), so this changes nothing but the accuracy.
    var a = tau * u2;
    if (a > pi) {
        a = a - tau;
    }
    return sqrt(-2.0 * log(u1)) * cos(a);
}

@compute @workgroup_size(256)
fn sample(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let i = (wid.y * nwg.x + wid.x) * 256u + lid.x;
    if (i >= p.k * p.n) {
        return;
    }
    let c = i / p.n;
    let j = i % p.n;
    let counter = add64(vec2<u32>(p.base_lo, p.base_hi), vec2<u32>(i, 0u));
    let z = arena[p.off_mean + j] + arena[p.off_std + j] * normal(vec2<u32>(p.seed_lo, p.seed_hi), counter);
    let row = p.off_chain + c * p.chain_stride;
    arena[row + p.gd + (j / p.l) * (p.l + p.gd) + j % p.l] = z;
    // g_0; a loop so that goal_dim > n is covered too.
    for (var q = j; q < p.gd; q += p.n) {
        arena[row + q] = arena[p.off_start + q];
    }
}
