// One dense layer for narrow outputs (fewer than 16 columns: the decoder's goal head, the
// value head, a policy's action head): y[r, o] = act(b[o] + Σ_i x[r, i] · W[i, o]), one
// invocation per (row, output). A tiled GEMM would leave most of a 64-wide tile idle here.
//
// Rows are strided views into the arena (in_off + r·in_stride, out_off + r·out_stride), so
// the decoder reads [g_{s−1} | z_s] straight out of the chain and writes g_s back into it,
// and a policy's action lands next to its [s | g] row, with no gather or scatter pass.
// W is row-major [inputs, outputs] in `weights`, as src/planner/mlp.rs lays it out.

// `Step`, the dispatch parameters `p`, is prepended from planner_step.wgsl (src/gpu/planner.rs
// and the naga test put it in front of every kernel).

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
