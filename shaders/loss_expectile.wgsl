// Per-member expectile loss of IQL's value step, fused into one pass:
//   loss[e] = mean_b |τ − 1(u < 0)| · u²,   u = diff[e, b],   τ = dims.param
// (src/nn/fused.rs, `expectile_losses`; dims.groups = members). One workgroup per member, a
// strided sum, then `workgroup_sum`.

@group(0) @binding(0) var<storage, read_write> diff: array<f32>;
@group(0) @binding(1) var<storage, read_write> dims: Dims;
@group(0) @binding(2) var<storage, read_write> loss: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let e = wg.x;
    var acc = 0.0;
    if e < dims.groups {
        for (var b = lid; b < dims.batch; b += WORKGROUP) {
            let u = diff[e * dims.batch + b];
            acc += select(dims.param, 1.0 - dims.param, u < 0.0) * u * u;
        }
    }
    let total = workgroup_sum(lid, acc);
    if lid == 0u && e < dims.groups {
        loss[e] = total / f32(dims.batch);
    }
}
