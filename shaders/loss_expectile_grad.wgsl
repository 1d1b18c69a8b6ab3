// Backward of loss_expectile.wgsl: ∂loss[e]/∂u[e, b] = 2 |τ − 1(u < 0)| · u / B, scaled by the
// upstream gradient grad[e]. One invocation per element.

struct Params {
    members: u32,
    batch: u32,
    expectile: f32,
    _pad: u32,
}

// Every binding is read_write: burn sub-allocates tensors from shared buffers, and wgpu refuses
// one buffer bound both read-only and read-write in a dispatch.
@group(0) @binding(0) var<storage, read_write> diff: array<f32>;
@group(0) @binding(1) var<storage, read_write> params: Params;
@group(0) @binding(2) var<storage, read_write> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_diff: array<f32>;

const WORKGROUP: u32 = 256u;

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) count: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wg.y * count.x + wg.x) * WORKGROUP + lid;
    if i >= params.members * params.batch {
        return;
    }
    let u = diff[i];
    let w = select(params.expectile, 1.0 - params.expectile, u < 0.0);
    grad_diff[i] = 2.0 * w * u * grad[i / params.batch] / f32(params.batch);
}
