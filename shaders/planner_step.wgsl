// One dispatch's parameters, bound with a dynamic offset (one 256-byte slot per dispatch).
// Prepended to every planner kernel (WGSL has no includes); `src/gpu/planner.rs::Step` mirrors it.
// Offsets count f32 elements into `weights` (w_off, b_off, off_lift, off_slot) or `arena`.
struct Step {
    rows: u32, inputs: u32, outputs: u32, act: u32,
    in_off: u32, in_stride: u32, out_off: u32, out_stride: u32,
    w_off: u32, b_off: u32, k: u32, h: u32,
    l: u32, gd: u32, sd: u32, n: u32,
    chain_stride: u32, vw: u32, elites: u32, objective: u32,
    seed_lo: u32, seed_hi: u32, base_lo: u32, base_hi: u32,
    prior_weight: f32, alpha: f32, min_std: f32, off_state: u32,
    off_start: u32, off_goal: u32, off_mean: u32, off_std: u32,
    off_best: u32, off_chain: u32, off_vin: u32, off_values: u32,
    off_scores: u32, off_lift: u32, off_slot: u32, pad0: u32,
}
