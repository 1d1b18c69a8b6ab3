// One dense layer as a tiled GEMM, for the wide layers where the FLOPs are (the value net's
// 256 × 256 hidden layer runs over K·(H+1) rows): Y[rows, out] = act(X·W + b).
//
// A 16 × 16 workgroup computes a 64 × 64 output tile, each invocation a 4 × 4 block held in
// four vec4 accumulators. The K dimension is walked in steps of 16: the 64 × 16 slice of X and
// the 16 × 64 slice of W go through workgroup memory (8 KiB), so every loaded value is used
// 64 times. Edges are zero-filled, so any shape works. X and Y are strided arena views as in
// planner_layer.wgsl.

// `Step`, the dispatch parameters `p`, is prepended from planner_step.wgsl (src/gpu/planner.rs
// and the naga test put it in front of every kernel).

@group(0) @binding(0) var<uniform> p: Step;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read_write> arena: array<f32>;

const TILE: u32 = 64u;
const TK: u32 = 16u;

// As[kk·16 + m/4][m%4] = X[row0 + m, k0 + kk]; Bs[kk·16 + n/4][n%4] = W[k0 + kk, col0 + n].
var<workgroup> As: array<vec4<f32>, 256>;
var<workgroup> Bs: array<vec4<f32>, 256>;

fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: {
            return max(x, 0.0);
        }
        case 2u: {
            return tanh(clamp(x, -15.0, 15.0));
        }
        default: {
            return x;
        }
    }
}

@compute @workgroup_size(16, 16)
fn gemm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let row0 = wid.y * TILE;
    let col0 = wid.x * TILE;
    let tx = lid.x;
    let ty = lid.y;
    let t = ty * 16u + tx;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.inputs; k0 += TK) {
        for (var q = 0u; q < 4u; q += 1u) {
            let e = t + q * 256u;
            // X: consecutive invocations read consecutive k of one row.
            let m = e / TK;
            let kk = e % TK;
            let r = row0 + m;
            let k = k0 + kk;
            var a = 0.0;
            if (r < p.rows && k < p.inputs) {
                a = arena[p.in_off + r * p.in_stride + k];
            }
            As[kk * 16u + m / 4u][m % 4u] = a;
            // W: consecutive invocations read consecutive columns of one row.
            let kb = e / TILE;
            let nb = e % TILE;
            let kw = k0 + kb;
            let col = col0 + nb;
            var b = 0.0;
            if (kw < p.inputs && col < p.outputs) {
                b = weights[p.w_off + kw * p.outputs + col];
            }
            Bs[kb * 16u + nb / 4u][nb % 4u] = b;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk += 1u) {
            let a = As[kk * 16u + ty];
            let b = Bs[kk * 16u + tx];
            acc0 += a.x * b;
            acc1 += a.y * b;
            acc2 += a.z * b;
            acc3 += a.w * b;
        }
        workgroupBarrier();
    }
    var acc = array<vec4<f32>, 4>(acc0, acc1, acc2, acc3);
    for (var i = 0u; i < 4u; i += 1u) {
        let r = row0 + ty * 4u + i;
        if (r >= p.rows) {
            break;
        }
        for (var j = 0u; j < 4u; j += 1u) {
            let col = col0 + tx * 4u + j;
            if (col < p.outputs) {
                let y = acc[i][j] + weights[p.b_off + col];
                arena[p.out_off + r * p.out_stride + col] = activate(y, p.act);
            }
        }
    }
}
