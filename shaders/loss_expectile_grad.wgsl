// Backward of loss_expectile.wgsl: ∂loss[e]/∂u[e, b] = 2 |τ_e − 1(u < 0)| · u / B, scaled by
// the upstream gradient grad[e]. One invocation per element.

@group(0) @binding(0) var<storage, read_write> diff: array<f32>;
@group(0) @binding(1) var<storage, read_write> dims: Dims;
@group(0) @binding(2) var<storage, read_write> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_diff: array<f32>;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) count: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = flat_index(wg, count, lid);
    if i >= dims.groups * dims.batch {
        return;
    }
    let u = diff[i];
    let e = i / dims.batch;
    let w = select(dims.param[e], 1.0 - dims.param[e], u < 0.0);
    grad_diff[i] = 2.0 * w * u * grad[e] / f32(dims.batch);
}
