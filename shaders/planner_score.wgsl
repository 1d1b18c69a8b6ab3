// Scoring, around the value net's layers:
// - `value_rows` builds the K·(H+1) value inputs [state | goal] of every consecutive pair of
//   the chain s_0 → g_1 → … → g_H → g: row (c, t) holds s_0 (t = 0) or g_t lifted into a
//   state (the model's lift state with the goal coordinates overwritten, via the per-state-
//   entry goal slot map, −1 where a state entry is not a goal coordinate), then g_{t+1}
//   (g for t = H). The same row order as src/planner/cpu.rs.
// - `score` sums each candidate's H+1 values in order and adds λ·Σ_i log N(z_i; 0, I) and, for
//   distance-HiGOC, α·Σ_i ||g_i − g|| (the last term's goal is g itself, distance 0).

// `Step`, the dispatch parameters `p`, is prepended from planner_step.wgsl (src/gpu/planner.rs
// and the naga test put it in front of every kernel).

@group(0) @binding(0) var<uniform> p: Step;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;

@compute @workgroup_size(256)
fn value_rows(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let i = (wid.y * nwg.x + wid.x) * 256u + lid.x;
    let width = p.sd + p.gd;
    let terms = p.h + 1u;
    if (i >= p.k * terms * width) {
        return;
    }
    let r = i / width;
    let q = i % width;
    let c = r / terms;
    let t = r % terms;
    let chain = p.off_chain + c * p.chain_stride;
    let step = p.l + p.gd;
    var v = 0.0;
    if (q < p.sd) {
        if (t == 0u) {
            v = arena[p.off_state + q];
        } else {
            let slot = weights[p.off_slot + q];
            if (slot >= 0.0) {
                v = arena[chain + t * step + u32(slot)];
            } else {
                v = weights[p.off_lift + q];
            }
        }
    } else {
        let j = q - p.sd;
        if (t < p.h) {
            v = arena[chain + (t + 1u) * step + j];
        } else {
            v = arena[p.off_goal + j];
        }
    }
    arena[p.off_vin + r * p.vw + q] = v;
}

@compute @workgroup_size(256)
fn score(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let c = (wid.y * nwg.x + wid.x) * 256u + lid.x;
    if (c >= p.k) {
        return;
    }
    let terms = p.h + 1u;
    var s = 0.0;
    for (var t = 0u; t < terms; t += 1u) {
        s += arena[p.off_values + c * terms + t];
    }
    let chain = p.off_chain + c * p.chain_stride;
    let step = p.l + p.gd;
    // ln 2π, as (TAU as f32).ln() on the CPU.
    let ln_tau = 1.8378770664093453;
    for (var slot = 0u; slot < p.h; slot += 1u) {
        var sq = 0.0;
        for (var d = 0u; d < p.l; d += 1u) {
            let z = arena[chain + p.gd + slot * step + d];
            sq += z * z;
        }
        s += p.prior_weight * (-0.5 * sq - 0.5 * f32(p.l) * ln_tau);
    }
    if (p.objective == 1u) {
        for (var slot = 0u; slot < p.h; slot += 1u) {
            var d2 = 0.0;
            for (var j = 0u; j < p.gd; j += 1u) {
                let e = arena[chain + (slot + 1u) * step + j] - arena[p.off_goal + j];
                d2 += e * e;
            }
            s += p.alpha * sqrt(d2);
        }
    }
    arena[p.off_scores + c] = s;
}
