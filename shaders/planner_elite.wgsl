// Elite selection and the CEM refit, on the device.
// - `rank`: every candidate counts how many candidates beat it: j beats c when key_j > key_c,
//   or key_j = key_c and j < c. Ranks are then a permutation of 0..K, ties broken by index, so
//   the result is deterministic; the top ρK write their index at their rank. Non-finite scores
//   (a diverged value net) get the key −f32::MAX and sort last, as on the CPU. This is O(K²)
//   comparisons but one dispatch, out of workgroup memory: at K = 4096 that is 1.7·10^7
//   compare-adds, microseconds on a GPU, where a bitonic sort takes log²K / 2 ≈ 78
//   dispatches, each a full barrier; at the largest K planned here (16384) it is 2.7·10^8.
// - `best`: if the rank-0 candidate beats the best seen so far (its score finite), keep its
//   latents and subgoals. best = [objective, have_best, latents (H·l), subgoals (H·gd)].
// - `refit`: one workgroup per latent coordinate: mean and population std over the elites
//   (two passes, as the CPU), std floored at min_std.

// `Step`, the dispatch parameters `p`, is prepended from planner_step.wgsl (src/gpu/planner.rs
// and the naga test put it in front of every kernel).

@group(0) @binding(0) var<uniform> p: Step;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;
@group(0) @binding(3) var<storage, read_write> idx: array<u32>;

var<workgroup> tile: array<f32, 256>;
var<workgroup> improve: u32;

fn is_finite(x: f32) -> bool {
    // By bits: WGSL lets compilers assume no inf/NaN in float comparisons.
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn key(x: f32) -> f32 {
    if (is_finite(x)) {
        return x;
    }
    return -3.4028235e38;
}

@compute @workgroup_size(256)
fn rank(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let c = (wid.y * nwg.x + wid.x) * 256u + lid.x;
    let valid = c < p.k;
    var mine = 0.0;
    if (valid) {
        mine = key(arena[p.off_scores + c]);
    }
    var count = 0u;
    // No early return: every invocation must reach the barriers.
    for (var t0 = 0u; t0 < p.k; t0 += 256u) {
        let j = t0 + lid.x;
        if (j < p.k) {
            tile[lid.x] = key(arena[p.off_scores + j]);
        }
        workgroupBarrier();
        let m = min(256u, p.k - t0);
        for (var q = 0u; q < m; q += 1u) {
            let kj = tile[q];
            if (kj > mine || (kj == mine && t0 + q < c)) {
                count += 1u;
            }
        }
        workgroupBarrier();
    }
    if (valid && count < p.elites) {
        idx[count] = c;
    }
}

@compute @workgroup_size(64)
fn best(@builtin(local_invocation_id) lid: vec3<u32>) {
    if (lid.x == 0u) {
        let s = arena[p.off_scores + idx[0]];
        let have = arena[p.off_best + 1u] > 0.5;
        var up = 0u;
        if (is_finite(s) && (!have || s > arena[p.off_best])) {
            up = 1u;
            arena[p.off_best] = s;
            arena[p.off_best + 1u] = 1.0;
        }
        improve = up;
    }
    let up = workgroupUniformLoad(&improve);
    if (up == 1u) {
        let chain = p.off_chain + idx[0] * p.chain_stride;
        let step = p.l + p.gd;
        for (var j = lid.x; j < p.n; j += 64u) {
            arena[p.off_best + 2u + j] = arena[chain + p.gd + (j / p.l) * step + j % p.l];
        }
        for (var j = lid.x; j < p.h * p.gd; j += 64u) {
            arena[p.off_best + 2u + p.n + j] = arena[chain + (j / p.gd + 1u) * step + j % p.gd];
        }
    }
}

@compute @workgroup_size(256)
fn refit(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let j = min(wid.x, p.n - 1u);
    let pos = p.off_chain + p.gd + (j / p.l) * (p.l + p.gd) + j % p.l;
    let e_count = f32(p.elites);
    var s = 0.0;
    for (var e = lid.x; e < p.elites; e += 256u) {
        s += arena[pos + idx[e] * p.chain_stride];
    }
    tile[lid.x] = s;
    workgroupBarrier();
    for (var w = 128u; w > 0u; w = w >> 1u) {
        if (lid.x < w) {
            tile[lid.x] += tile[lid.x + w];
        }
        workgroupBarrier();
    }
    let mean = tile[0] / e_count;
    workgroupBarrier();
    var v = 0.0;
    for (var e = lid.x; e < p.elites; e += 256u) {
        let d = arena[pos + idx[e] * p.chain_stride] - mean;
        v += d * d;
    }
    tile[lid.x] = v;
    workgroupBarrier();
    for (var w = 128u; w > 0u; w = w >> 1u) {
        if (lid.x < w) {
            tile[lid.x] += tile[lid.x + w];
        }
        workgroupBarrier();
    }
    if (lid.x == 0u && wid.x < p.n) {
        arena[p.off_mean + j] = mean;
        arena[p.off_std + j] = max(sqrt(tile[0] / e_count), p.min_std);
    }
}
