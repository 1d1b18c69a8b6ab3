// Per-group TD loss of an ensemble of critic heads, fused into one pass:
//   loss[g] = Σ_k mean_b (q[g, k, b] − y[g, b])²
// (src/nn/fused.rs, `ensemble_mse_groups`). One workgroup per group g: each invocation sums
// a strided share of the K·B squared errors, then `workgroup_sum`. Tensors are contiguous
// row-major f32. Every binding is read_write: burn sub-allocates tensors from shared buffers,
// and wgpu refuses one buffer bound read-only and read-write in one dispatch.

@group(0) @binding(0) var<storage, read_write> qs: array<f32>;
@group(0) @binding(1) var<storage, read_write> targets: array<f32>;
@group(0) @binding(2) var<storage, read_write> dims: Dims;
@group(0) @binding(3) var<storage, read_write> loss: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wg.x;
    let per_group = dims.heads * dims.batch;
    var acc = 0.0;
    if g < dims.groups {
        for (var i = lid; i < per_group; i += WORKGROUP) {
            let d = qs[g * per_group + i] - targets[g * dims.batch + i % dims.batch];
            acc += d * d;
        }
    }
    let total = workgroup_sum(lid, acc);
    if lid == 0u && g < dims.groups {
        loss[g] = total / f32(dims.batch);
    }
}
