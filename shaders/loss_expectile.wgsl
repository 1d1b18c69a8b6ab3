// Per-member expectile loss of IQL's value step, fused into one pass:
//   loss[e] = mean_b |τ_e − 1(u < 0)| · u²,   u = diff[e, b]
// (src/nn/fused.rs, `expectile_losses`; dims.groups = members). τ_e = dims.param[e], one value
// per member, so batched members of different expectiles share the kernel. One workgroup per
// member, a strided sum, then `workgroup_sum`.

@group(0) @binding(0) var<storage, read_write> diff: array<f32>;
@group(0) @binding(1) var<storage, read_write> dims: Dims;
@group(0) @binding(2) var<storage, read_write> loss: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let e = wg.x;
    var acc = 0.0;
    if e < dims.groups {
        let t = dims.param[e];
        for (var b = lid; b < dims.batch; b += WORKGROUP) {
            let u = diff[e * dims.batch + b];
            acc += select(t, 1.0 - t, u < 0.0) * u * u;
        }
    }
    let total = workgroup_sum(lid, acc);
    if lid == 0u && e < dims.groups {
        loss[e] = total / f32(dims.batch);
    }
}
