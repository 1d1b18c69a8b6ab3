// Shared by every loss kernel: src/nn/fused.rs puts this in front of each (WGSL has no
// includes), and tests/gpu_planner.rs validates each kernel with it.

// groups (members) × heads × batch (a loss without heads has heads = 1), then the loss's
// parameter per group: the expectile τ of each member (the TD loss has none and gets one
// unused zero, since a runtime-sized array binds at least one element).
struct Dims {
    groups: u32,
    heads: u32,
    batch: u32,
    param: array<f32>,
}

const WORKGROUP: u32 = 256u;
var<workgroup> partial: array<f32, WORKGROUP>;

// The sum of `value` over the workgroup's invocations: a tree reduction in workgroup memory.
// Every invocation of the workgroup must call it.
fn workgroup_sum(lid: u32, value: f32) -> f32 {
    partial[lid] = value;
    workgroupBarrier();
    for (var stride = WORKGROUP / 2u; stride > 0u; stride = stride / 2u) {
        if lid < stride {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    return partial[0];
}

// The flat invocation index of a 1-D dispatch whose workgroups spill into y past 65535.
fn flat_index(wg: vec3<u32>, count: vec3<u32>, lid: u32) -> u32 {
    return (wg.y * count.x + wg.x) * WORKGROUP + lid;
}
