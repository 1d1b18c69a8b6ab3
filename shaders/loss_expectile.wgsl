// Per-member expectile loss of IQL's value step, fused into one pass:
//   loss[e] = mean_b |τ − 1(u < 0)| · u²,   u = diff[e, b]
// (src/nn/fused.rs, `expectile_losses`). One workgroup per member, a strided sum and a tree
// reduction in workgroup memory, as in loss_ensemble_mse.wgsl.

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
@group(0) @binding(2) var<storage, read_write> loss: array<f32>;

const WORKGROUP: u32 = 256u;
var<workgroup> partial: array<f32, WORKGROUP>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let e = wg.x;
    var acc = 0.0;
    if e < params.members {
        for (var b = lid; b < params.batch; b += WORKGROUP) {
            let u = diff[e * params.batch + b];
            let w = select(params.expectile, 1.0 - params.expectile, u < 0.0);
            acc += w * u * u;
        }
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = WORKGROUP / 2u; stride > 0u; stride = stride / 2u) {
        if lid < stride {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    if lid == 0u && e < params.members {
        loss[e] = partial[0] / f32(params.batch);
    }
}
