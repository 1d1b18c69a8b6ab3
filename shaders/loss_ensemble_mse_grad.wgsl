// Backward of loss_ensemble_mse.wgsl, both inputs' gradients in one pass:
//   ∂loss[g]/∂q[g, k, b] = 2 (q − y) / B,   ∂loss[g]/∂y[g, b] = −Σ_k 2 (q − y) / B,
// each scaled by the upstream gradient grad[g]. One invocation per (g, b) row of the batch,
// looping over the K heads, so the target's sum over heads needs no atomics.

@group(0) @binding(0) var<storage, read_write> qs: array<f32>;
@group(0) @binding(1) var<storage, read_write> targets: array<f32>;
@group(0) @binding(2) var<storage, read_write> dims: Dims;
@group(0) @binding(3) var<storage, read_write> grad: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_qs: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_targets: array<f32>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) count: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let row = flat_index(wg, count, lid);
    if row >= dims.groups * dims.batch {
        return;
    }
    let g = row / dims.batch;
    let scale = 2.0 * grad[g] / f32(dims.batch);
    let y = targets[row];
    var sum = 0.0;
    for (var k = 0u; k < dims.heads; k++) {
        let at = (g * dims.heads + k) * dims.batch + row % dims.batch;
        let d = scale * (qs[at] - y);
        grad_qs[at] = d;
        sum += d;
    }
    grad_targets[row] = -sum;
}
