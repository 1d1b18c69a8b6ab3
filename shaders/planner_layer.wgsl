// One dense layer for narrow outputs (fewer than 16 columns: the decoder's goal head, the
// value head, a policy's action head): y[r, o] = act(b[o] + Σ_i x[r, i] · W[i, o]), one
// invocation per (row, output). A tiled GEMM would leave most of a 64-wide tile idle here.
//
// Rows are strided views into the arena (in_off + r·in_stride, out_off + r·out_stride), so
// the decoder reads [g_{s−1} | z_s] straight out of the chain and writes g_s back into it,
// and a policy's action lands next to its [s | g] row, with no gather or scatter pass.
// W is row-major [inputs, outputs] in `weights`, as src/planner/mlp.rs lays it out.

// One dispatch's parameters, bound with a dynamic offset (one 256-byte slot per dispatch).
// The same struct is declared in every planner kernel; `src/gpu/planner.rs::Step` mirrors it.
// Offsets count f32 elements into `weights` (w_off, b_off, off_lift, off_slot) or `arena`.
struct Step {
    rows: u32, inputs: u32, outputs: u32, act: u32,
    in_off: u32, in_stride: u32, out_off: u32, out_stride: u32,
    w_off: u32, b_off: u32, k: u32, h: u32,
    l: u32, gd: u32, sd: u32, n: u32,
    chain_stride: u32, vw: u32, elites: u32, objective: u32,
    seed_lo: u32, seed_hi: u32, base_lo: u32, base_hi: u32,
    prior_weight: f32, alpha: f32, min_std: f32, off_state: u32,
    off_start: u32, off_goal: u32, off_mean: u32, off_std: u32,
    off_best: u32, off_chain: u32, off_vin: u32, off_values: u32,
    off_scores: u32, off_lift: u32, off_slot: u32, pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Step;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;

fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: {
            return max(x, 0.0);
        }
        case 2u: {
            // tanh(±15) is ±1 in f32 already; the clamp keeps exp-based tanh free of inf/inf.
            return tanh(clamp(x, -15.0, 15.0));
        }
        default: {
            return x;
        }
    }
}

@compute @workgroup_size(256)
fn layer(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let i = (wid.y * nwg.x + wid.x) * 256u + lid.x;
    if (i >= p.rows * p.outputs) {
        return;
    }
    let r = i / p.outputs;
    let o = i % p.outputs;
    var acc = weights[p.b_off + o];
    let x0 = p.in_off + r * p.in_stride;
    for (var q = 0u; q < p.inputs; q += 1u) {
        acc += arena[x0 + q] * weights[p.w_off + q * p.outputs + o];
    }
    arena[p.out_off + r * p.out_stride + o] = activate(acc, p.act);
}
