//! The wgpu CEM planner backend: the loop of `src/planner/cpu.rs` — sample, decode the chain,
//! score with V, select the elites, track the best, refit μ and σ, N times — as WGSL kernels
//! (`shaders/planner_*.wgsl`) in one command buffer, with only the plan read back.
//!
//! Per iteration (one compute pass for the whole plan, wgpu orders the dispatches):
//! 1. `sample`: z = μ + σ·normal(seed, counter) into each candidate's chain row, with the
//!    same counter-based generator and counters as the CPU (`crate::planner::rng`), so both
//!    backends score the same candidates.
//! 2. the decoder, slot by slot: each layer is one dispatch over all K candidates, reading
//!    [g_{s−1} | z_s] straight out of the chain and writing g_s back into it.
//! 3. `value_rows` lays out the K·(H+1) [state | goal] rows; the value net (or actor then
//!    critic, for `ValueModel::Policy`) runs over them layer by layer, in row chunks so the
//!    hidden activations stay bounded (8 M floats per buffer).
//! 4. `score`: values summed in order, + λ·Σ log p(z), + α·Σ ||g_i − g|| for distance-HiGOC.
//! 5. `rank` (deterministic top-ρK, ties by index), `best` (keep the rank-0 candidate if it
//!    beats the best so far), `refit` (elite mean and population std, σ ≥ min_std).
//!
//! Layers with ≥ 16 outputs run on the tiled GEMM (`planner_gemm.wgsl`); narrow heads on the
//! per-output kernel (`planner_layer.wgsl`). Everything lives in three storage buffers — the
//! model's weights (uploaded once per model, re-uploaded only when `plan` is handed different
//! weights), an f32 arena (request, μ/σ, best, chains, value rows, values, scores, hidden
//! activations, at offsets each dispatch is told), and a u32 elite-index buffer — plus one
//! uniform buffer of per-dispatch parameters bound with dynamic offsets. Pipelines are built
//! once in [`WgpuPlanner::new`]; buffers grow on demand and are then reused, so a plan costs
//! two small uploads, one submit and one mapped readback of μ, σ and the best candidate.
//!
//! The arena is one read-write binding rather than one binding per array because the
//! decoder reads and writes the same chain rows: two bindings of one buffer, one writable,
//! would alias, which WebGPU forbids.

use super::GpuContext;
use crate::error::{Error, Result};
use crate::planner::mlp::{Activation, FlatMlp};
use crate::planner::{
    ObjectiveKind, Plan, PlanRequest, PlannerBackend, PlannerConfig, PlannerModel, ValueModel,
    check_request,
};
use std::sync::Arc;

/// Mirrors `struct Step` in every planner shader (160 bytes, all 4-byte scalars).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Step {
    rows: u32,
    inputs: u32,
    outputs: u32,
    act: u32,
    in_off: u32,
    in_stride: u32,
    out_off: u32,
    out_stride: u32,
    w_off: u32,
    b_off: u32,
    k: u32,
    h: u32,
    l: u32,
    gd: u32,
    sd: u32,
    n: u32,
    chain_stride: u32,
    vw: u32,
    elites: u32,
    objective: u32,
    seed_lo: u32,
    seed_hi: u32,
    base_lo: u32,
    base_hi: u32,
    prior_weight: f32,
    alpha: f32,
    min_std: f32,
    off_state: u32,
    off_start: u32,
    off_goal: u32,
    off_mean: u32,
    off_std: u32,
    off_best: u32,
    off_chain: u32,
    off_vin: u32,
    off_values: u32,
    off_scores: u32,
    off_lift: u32,
    off_slot: u32,
    pad0: u32,
}

const STEP_BYTES: u64 = std::mem::size_of::<Step>() as u64;
/// Floats per hidden-activation buffer before the value rows are split into chunks.
const HIDDEN_BUDGET: usize = 8 << 20;
/// Layers at least this wide run on the tiled GEMM.
const GEMM_MIN_OUTPUTS: u32 = 16;
/// Workgroups per dispatch dimension (WebGPU's guaranteed limit).
const MAX_GROUPS: u32 = 65535;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    Sample,
    Layer,
    Gemm,
    ValueRows,
    Score,
    Rank,
    Best,
    Refit,
}

const KERNELS: [(Kernel, &str, &str); 8] = [
    (Kernel::Sample, "planner_sample", "sample"),
    (Kernel::Layer, "planner_layer", "layer"),
    (Kernel::Gemm, "planner_gemm", "gemm"),
    (Kernel::ValueRows, "planner_score", "value_rows"),
    (Kernel::Score, "planner_score", "score"),
    (Kernel::Rank, "planner_elite", "rank"),
    (Kernel::Best, "planner_elite", "best"),
    (Kernel::Refit, "planner_elite", "refit"),
];

/// A kernel's source: the shared `Step` declaration (WGSL has no includes), then the kernel.
fn shader_source(name: &str) -> &'static str {
    macro_rules! kernel {
        ($file:literal) => {
            concat!(
                include_str!("../../shaders/planner_step.wgsl"),
                include_str!(concat!("../../shaders/", $file))
            )
        };
    }
    match name {
        "planner_sample" => kernel!("planner_sample.wgsl"),
        "planner_layer" => kernel!("planner_layer.wgsl"),
        "planner_gemm" => kernel!("planner_gemm.wgsl"),
        "planner_score" => kernel!("planner_score.wgsl"),
        "planner_elite" => kernel!("planner_elite.wgsl"),
        _ => unreachable!("KERNELS names only the files above"),
    }
}

#[derive(Clone, Copy, Debug)]
struct Op {
    kernel: Kernel,
    slot: u32,
    groups: [u32; 3],
}

/// One dense layer's place in the weights buffer.
#[derive(Clone, Debug, PartialEq)]
struct LayerRef {
    inputs: u32,
    outputs: u32,
    w_off: u32,
    b_off: u32,
    act: u32,
}

#[derive(Clone, Debug, PartialEq)]
enum ValueLayout {
    State(Vec<LayerRef>),
    Policy {
        actor: Vec<LayerRef>,
        critic: Vec<LayerRef>,
        act_dim: usize,
    },
}

/// Where the uploaded model sits in the weights buffer, and its dims.
#[derive(Clone, Debug, PartialEq)]
struct ModelLayout {
    decoder: Vec<LayerRef>,
    value: ValueLayout,
    sd: usize,
    gd: usize,
    l: usize,
    off_lift: u32,
    off_slot: u32,
    /// Widest hidden layer of the decoder, and of the value side.
    dec_width: usize,
    val_width: usize,
}

impl ModelLayout {
    /// Width of a value row: [s | g], plus the action for a policy-based value.
    fn vw(&self) -> usize {
        match &self.value {
            ValueLayout::State(_) => self.sd + self.gd,
            ValueLayout::Policy { act_dim, .. } => self.sd + self.gd + act_dim,
        }
    }
}

fn act_code(a: Activation) -> u32 {
    match a {
        Activation::Identity => 0,
        Activation::Relu => 1,
        Activation::Tanh => 2,
    }
}

fn push_mlp(mlp: &FlatMlp, out: &mut Vec<f32>) -> Vec<LayerRef> {
    let last = mlp.layers.len() - 1;
    mlp.layers
        .iter()
        .enumerate()
        .map(|(i, layer)| {
            let w_off = out.len() as u32;
            out.extend_from_slice(&layer.weight);
            let b_off = out.len() as u32;
            out.extend_from_slice(&layer.bias);
            LayerRef {
                inputs: layer.inputs as u32,
                outputs: layer.outputs as u32,
                w_off,
                b_off,
                act: act_code(if i == last { mlp.output } else { mlp.hidden }),
            }
        })
        .collect()
}

fn hidden_width(layers: &[LayerRef]) -> usize {
    layers[..layers.len() - 1]
        .iter()
        .map(|l| l.outputs as usize)
        .max()
        .unwrap_or(0)
}

/// Flattens the model into `out` (weights of every layer, then the lift state and the goal
/// slot map: for each state entry, the goal coordinate written there, or −1).
fn flatten(model: &PlannerModel, out: &mut Vec<f32>) -> ModelLayout {
    out.clear();
    let decoder = push_mlp(&model.decoder, out);
    let value = match &model.value {
        ValueModel::State(v) => ValueLayout::State(push_mlp(v, out)),
        ValueModel::Policy { actor, critic } => ValueLayout::Policy {
            actor: push_mlp(actor, out),
            critic: push_mlp(critic, out),
            act_dim: actor.output_dim(),
        },
    };
    let off_lift = out.len() as u32;
    out.extend_from_slice(&model.lift_state);
    let off_slot = out.len() as u32;
    let mut slots = vec![-1.0f32; model.state_dim];
    // The CPU writes goal coordinates in order, so a repeated index keeps the last one.
    for (j, &i) in model.goal_indices.iter().enumerate() {
        slots[i] = j as f32;
    }
    out.extend_from_slice(&slots);
    let val_width = match &value {
        ValueLayout::State(v) => hidden_width(v),
        ValueLayout::Policy { actor, critic, .. } => hidden_width(actor).max(hidden_width(critic)),
    };
    ModelLayout {
        dec_width: hidden_width(&decoder),
        decoder,
        value,
        sd: model.state_dim,
        gd: model.goal_dim,
        l: model.latent_dim,
        off_lift,
        off_slot,
        val_width,
    }
}

/// Offsets (in f32 elements) of everything a plan of `k` candidates and horizon `h` keeps in
/// the arena. state … best are adjacent, so one write fills them and one copy reads μ, σ
/// and the best candidate back.
#[derive(Clone, Debug)]
struct Arena {
    state: usize,
    start: usize,
    goal: usize,
    mean: usize,
    std: usize,
    best: usize,
    best_len: usize,
    chain: usize,
    chain_stride: usize,
    vin: usize,
    vw: usize,
    values: usize,
    scores: usize,
    hid: [usize; 2],
    chunk_rows: usize,
    total: usize,
}

impl Arena {
    fn new(m: &ModelLayout, k: usize, h: usize, max_chunk_rows: usize) -> Self {
        let (sd, gd, l) = (m.sd, m.gd, m.l);
        let n = h * l;
        let rows = k * (h + 1);
        let chunk_rows = rows
            .min((HIDDEN_BUDGET / m.val_width.max(1)).max(64))
            .min(max_chunk_rows)
            .clamp(1, 1 << 20);
        let hid_len = (k * m.dec_width).max(chunk_rows * m.val_width);
        let vw = m.vw();
        let chain_stride = gd + h * (l + gd);
        let mut at = 0;
        let mut take = |len: usize| {
            let o = at;
            at += len;
            o
        };
        let state = take(sd);
        let start = take(gd);
        let goal = take(gd);
        let mean = take(n);
        let std = take(n);
        let best_len = 2 + n + h * gd;
        let best = take(best_len);
        let chain = take(k * chain_stride);
        let vin = take(rows * vw);
        let values = take(rows);
        let scores = take(k);
        let hid = [take(hid_len), take(hid_len)];
        Self {
            state,
            start,
            goal,
            mean,
            std,
            best,
            best_len,
            chain,
            chain_stride,
            vin,
            vw,
            values,
            scores,
            hid,
            chunk_rows,
            total: at,
        }
    }
}

/// One CEM iteration on given candidates, everything read back ([`WgpuPlanner::evaluate`]).
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// Objective of each candidate, `[k]`.
    pub scores: Vec<f32>,
    /// Decoded subgoals, `[k, H, goal]`.
    pub subgoals: Vec<f32>,
    /// The elites' candidate indices by rank (best first), `[ρk]`.
    pub elites: Vec<u32>,
    /// Refitted μ and σ (σ floored at `min_std`), `[H, latent]`.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

#[derive(Clone, Copy)]
enum Source {
    Arena,
    Idx,
}

/// The wgpu planner backend (see the module doc).
pub struct WgpuPlanner {
    ctx: Arc<GpuContext>,
    layout: wgpu::BindGroupLayout,
    pipelines: Vec<(Kernel, wgpu::ComputePipeline)>,
    slot_bytes: u64,
    model: ModelLayout,
    weights_host: Vec<f32>,
    flat: Vec<f32>,
    weights: wgpu::Buffer,
    arena: wgpu::Buffer,
    idx: wgpu::Buffer,
    params: wgpu::Buffer,
    staging: wgpu::Buffer,
    bind_group: Option<wgpu::BindGroup>,
    steps: Vec<Step>,
    ops: Vec<Op>,
    param_bytes: Vec<u8>,
    max_chunk_rows: usize,
}

fn gpu_err(message: impl Into<String>, fix: impl Into<String>) -> Error {
    Error::Gpu {
        message: message.into(),
        fix: fix.into(),
    }
}

fn new_buffer(
    ctx: &GpuContext,
    label: &str,
    bytes: u64,
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(4),
        usage,
        mapped_at_creation: false,
    })
}

/// Workgroups for a 1-D kernel of `n` invocations (256 per group), folded into y beyond the
/// per-dimension limit; the kernels rebuild the linear index from `num_workgroups`.
fn linear_groups(n: usize) -> [u32; 3] {
    let groups = n.div_ceil(256).max(1) as u32;
    if groups <= MAX_GROUPS {
        [groups, 1, 1]
    } else {
        [MAX_GROUPS, groups.div_ceil(MAX_GROUPS), 1]
    }
}

impl WgpuPlanner {
    /// Builds every pipeline and uploads `model`'s weights.
    pub fn new(ctx: Arc<GpuContext>, model: &PlannerModel) -> Result<Self> {
        let device = &ctx.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("planner"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(STEP_BYTES),
                    },
                    count: None,
                },
                storage(1, true),
                storage(2, false),
                storage(3, false),
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("planner"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let mut modules: Vec<(&str, wgpu::ShaderModule)> = Vec::new();
        let mut pipelines = Vec::new();
        for (kernel, file, entry) in KERNELS {
            if !modules.iter().any(|(f, _)| *f == file) {
                let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(file),
                    source: wgpu::ShaderSource::Wgsl(shader_source(file).into()),
                });
                modules.push((file, module));
            }
            let module = &modules
                .iter()
                .find(|(f, _)| *f == file)
                .expect("just added")
                .1;
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&pipeline_layout),
                module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
            pipelines.push((kernel, pipeline));
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err(
                format!(
                    "building the planner pipelines on {} failed: {e}",
                    ctx.adapter
                ),
                "update the GPU driver (or mesa-vulkan-drivers), or plan with --planner-device cpu",
            ));
        }
        let align = ctx.limits.min_uniform_buffer_offset_alignment as u64;
        let slot_bytes = STEP_BYTES.next_multiple_of(align.max(1));
        let storage_usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC;
        let mut planner = Self {
            weights: new_buffer(&ctx, "planner weights", 16, storage_usage),
            arena: new_buffer(&ctx, "planner arena", 16, storage_usage),
            idx: new_buffer(&ctx, "planner elites", 16, storage_usage),
            params: new_buffer(
                &ctx,
                "planner params",
                slot_bytes,
                wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            ),
            staging: new_buffer(
                &ctx,
                "planner readback",
                16,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            layout,
            pipelines,
            slot_bytes,
            model: flatten(model, &mut Vec::new()),
            weights_host: Vec::new(),
            flat: Vec::new(),
            bind_group: None,
            steps: Vec::new(),
            ops: Vec::new(),
            param_bytes: Vec::new(),
            max_chunk_rows: usize::MAX,
            ctx,
        };
        planner.upload_model(model)?;
        Ok(planner)
    }

    /// The adapter this backend runs on.
    pub fn adapter(&self) -> &str {
        &self.ctx.adapter
    }

    /// Caps how many value rows one chunk of the value net covers (by default as many as
    /// keep each hidden-activation buffer under 8 M floats): less GPU memory, more dispatches.
    pub fn with_max_chunk_rows(mut self, rows: usize) -> Self {
        self.max_chunk_rows = rows.max(1);
        self
    }

    /// Swaps in another model (any dims): uploads its weights.
    pub fn set_model(&mut self, model: &PlannerModel) -> Result<()> {
        self.upload_model(model)
    }

    /// Uploads `model` unless it is the one already on the device (compared value for value:
    /// a memcmp of the flat weights, far cheaper than the plan, and it means a `plan` call can
    /// never run on stale weights).
    fn upload_model(&mut self, model: &PlannerModel) -> Result<()> {
        let mut flat = std::mem::take(&mut self.flat);
        let layout = flatten(model, &mut flat);
        if !self.weights_host.is_empty() && layout == self.model && flat == self.weights_host {
            self.flat = flat;
            return Ok(());
        }
        let bytes = (flat.len() * 4) as u64;
        self.check_binding("the model's weights", bytes)?;
        if bytes > self.weights.size() {
            self.weights = new_buffer(
                &self.ctx,
                "planner weights",
                bytes,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            );
            self.bind_group = None;
        }
        self.ctx
            .queue
            .write_buffer(&self.weights, 0, bytemuck::cast_slice(&flat));
        self.model = layout;
        self.flat = std::mem::replace(&mut self.weights_host, flat);
        Ok(())
    }

    fn check_binding(&self, what: &str, bytes: u64) -> Result<()> {
        let max = self.ctx.limits.max_storage_buffer_binding_size;
        if bytes > max {
            return Err(gpu_err(
                format!(
                    "{what} need {:.1} MiB in one storage buffer; {} binds at most {:.1} MiB",
                    bytes as f64 / (1 << 20) as f64,
                    self.ctx.adapter,
                    max as f64 / (1 << 20) as f64
                ),
                "lower the planner's samples (K) or horizon (H), or plan on the CPU",
            ));
        }
        Ok(())
    }

    /// Grows the arena and index buffers to fit `arena` floats and `idx` indices.
    fn reserve(&mut self, arena: usize, idx: usize) -> Result<()> {
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC;
        let bytes = (arena * 4) as u64;
        self.check_binding("the planner's candidates and activations", bytes)?;
        if bytes > self.arena.size() {
            self.arena = new_buffer(&self.ctx, "planner arena", bytes, usage);
            self.bind_group = None;
        }
        if (idx * 4) as u64 > self.idx.size() {
            self.idx = new_buffer(&self.ctx, "planner elites", (idx * 4) as u64, usage);
            self.bind_group = None;
        }
        Ok(())
    }

    /// Checks the sizes that would overflow a dispatch dimension or a u32 offset.
    fn check_shape(&self, k: usize, h: usize) -> Result<()> {
        let n = h * self.model.l;
        let bad = |message: String| Err(Error::Planner { message });
        if k > 1 << 22 {
            return bad(format!(
                "samples = {k}: the wgpu backend takes at most 4194304"
            ));
        }
        if n as u32 > MAX_GROUPS {
            return bad(format!(
                "horizon × latent = {n}: the wgpu backend takes at most {MAX_GROUPS}"
            ));
        }
        if Arena::new(&self.model, k, h, self.max_chunk_rows).total > u32::MAX as usize {
            return bad(format!(
                "samples = {k} with horizon {h} overflow u32 offsets"
            ));
        }
        Ok(())
    }

    fn base_step(&self, a: &Arena, config: &PlannerConfig, k: usize, h: usize, seed: u64) -> Step {
        let m = &self.model;
        let (objective, alpha) = match config.objective {
            ObjectiveKind::Higoc => (0, 0.0),
            ObjectiveKind::Distance { alpha } => (1, alpha),
        };
        Step {
            k: k as u32,
            h: h as u32,
            l: m.l as u32,
            gd: m.gd as u32,
            sd: m.sd as u32,
            n: (h * m.l) as u32,
            chain_stride: a.chain_stride as u32,
            vw: a.vw as u32,
            elites: elites(config.elite_fraction, k) as u32,
            objective,
            seed_lo: seed as u32,
            seed_hi: (seed >> 32) as u32,
            prior_weight: config.prior_weight,
            alpha,
            min_std: config.min_std,
            off_state: a.state as u32,
            off_start: a.start as u32,
            off_goal: a.goal as u32,
            off_mean: a.mean as u32,
            off_std: a.std as u32,
            off_best: a.best as u32,
            off_chain: a.chain as u32,
            off_vin: a.vin as u32,
            off_values: a.values as u32,
            off_scores: a.scores as u32,
            off_lift: m.off_lift,
            off_slot: m.off_slot,
            ..Step::default()
        }
    }

    fn push_step(&mut self, s: Step) -> u32 {
        self.steps.push(s);
        (self.steps.len() - 1) as u32
    }

    /// One MLP over `rows` rows from `src` (offset, stride) to `dst`, hidden layers
    /// ping-ponging between the arena's two hidden buffers.
    #[allow(clippy::too_many_arguments)]
    fn record_net(
        &mut self,
        ops: &mut Vec<Op>,
        base: &Step,
        layers: &[LayerRef],
        a: &Arena,
        rows: usize,
        src: (usize, usize),
        dst: (usize, usize),
    ) {
        let last = layers.len() - 1;
        for (i, layer) in layers.iter().enumerate() {
            let (in_off, in_stride) = if i == 0 {
                src
            } else {
                (a.hid[(i - 1) % 2], layer.inputs as usize)
            };
            let (out_off, out_stride) = if i == last {
                dst
            } else {
                (a.hid[i % 2], layer.outputs as usize)
            };
            let slot = self.push_step(Step {
                rows: rows as u32,
                inputs: layer.inputs,
                outputs: layer.outputs,
                act: layer.act,
                in_off: in_off as u32,
                in_stride: in_stride as u32,
                out_off: out_off as u32,
                out_stride: out_stride as u32,
                w_off: layer.w_off,
                b_off: layer.b_off,
                ..*base
            });
            let op = if layer.outputs >= GEMM_MIN_OUTPUTS {
                Op {
                    kernel: Kernel::Gemm,
                    slot,
                    groups: [layer.outputs.div_ceil(64), (rows as u32).div_ceil(64), 1],
                }
            } else {
                Op {
                    kernel: Kernel::Layer,
                    slot,
                    groups: linear_groups(rows * layer.outputs as usize),
                }
            };
            ops.push(op);
        }
    }

    /// Decode, value and score dispatches for the `k` chains in the arena, then the elite
    /// selection, best tracking and refit: one CEM iteration minus the sampling.
    fn record_iteration(&mut self, base: &Step, common: u32, a: &Arena) -> Vec<Op> {
        let mut ops = Vec::new();
        let (k, h) = (base.k as usize, base.h as usize);
        let (sd, gd, l) = (self.model.sd, self.model.gd, self.model.l);
        let decoder = self.model.decoder.clone();
        for s in 1..=h {
            let src = (a.chain + (s - 1) * (l + gd), a.chain_stride);
            let dst = (a.chain + s * (l + gd), a.chain_stride);
            self.record_net(&mut ops, base, &decoder, a, k, src, dst);
        }
        ops.push(Op {
            kernel: Kernel::ValueRows,
            slot: common,
            groups: linear_groups(k * (h + 1) * (sd + gd)),
        });
        let rows = k * (h + 1);
        let value = self.model.value.clone();
        let mut r0 = 0;
        while r0 < rows {
            let n = a.chunk_rows.min(rows - r0);
            let src = (a.vin + r0 * a.vw, a.vw);
            let dst = (a.values + r0, 1);
            match &value {
                ValueLayout::State(v) => self.record_net(&mut ops, base, v, a, n, src, dst),
                ValueLayout::Policy { actor, critic, .. } => {
                    // π(s, g) lands in the row's tail, then Q reads the whole row.
                    let act_dst = (a.vin + r0 * a.vw + sd + gd, a.vw);
                    self.record_net(&mut ops, base, actor, a, n, src, act_dst);
                    self.record_net(&mut ops, base, critic, a, n, src, dst);
                }
            }
            r0 += n;
        }
        ops.push(Op {
            kernel: Kernel::Score,
            slot: common,
            groups: linear_groups(k),
        });
        ops.push(Op {
            kernel: Kernel::Rank,
            slot: common,
            groups: linear_groups(k),
        });
        ops.push(Op {
            kernel: Kernel::Best,
            slot: common,
            groups: [1, 1, 1],
        });
        ops.push(Op {
            kernel: Kernel::Refit,
            slot: common,
            groups: [base.n, 1, 1],
        });
        ops
    }

    fn bind_group(&mut self) -> &wgpu::BindGroup {
        if self.bind_group.is_none() {
            let whole = |buffer| {
                wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 0,
                    size: None,
                })
            };
            self.bind_group = Some(
                self.ctx
                    .device
                    .create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some("planner"),
                        layout: &self.layout,
                        entries: &[
                            wgpu::BindGroupEntry {
                                binding: 0,
                                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                    buffer: &self.params,
                                    offset: 0,
                                    size: wgpu::BufferSize::new(STEP_BYTES),
                                }),
                            },
                            wgpu::BindGroupEntry {
                                binding: 1,
                                resource: whole(&self.weights),
                            },
                            wgpu::BindGroupEntry {
                                binding: 2,
                                resource: whole(&self.arena),
                            },
                            wgpu::BindGroupEntry {
                                binding: 3,
                                resource: whole(&self.idx),
                            },
                        ],
                    }),
            );
        }
        self.bind_group.as_ref().expect("just built")
    }

    /// Uploads `self.steps`, runs `self.ops` in one compute pass, copies `regions` (source,
    /// offset, length in 4-byte words) out and returns them back to back as raw words. The
    /// map callback fires only after the queue has finished the work, so timing a call times
    /// the GPU work too.
    fn run(&mut self, regions: &[(Source, usize, usize)]) -> Result<Vec<u32>> {
        let need = self.steps.len() as u64 * self.slot_bytes;
        if need > self.params.size() {
            self.params = new_buffer(
                &self.ctx,
                "planner params",
                need.next_power_of_two(),
                wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            );
            self.bind_group = None;
        }
        let words: usize = regions.iter().map(|r| r.2).sum();
        let readback = (words * 4) as u64;
        if readback > self.staging.size() {
            self.staging = new_buffer(
                &self.ctx,
                "planner readback",
                readback,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            );
        }
        self.param_bytes.clear();
        self.param_bytes.resize(need as usize, 0);
        for (i, s) in self.steps.iter().enumerate() {
            let at = i * self.slot_bytes as usize;
            self.param_bytes[at..at + STEP_BYTES as usize].copy_from_slice(bytemuck::bytes_of(s));
        }
        let scope = self
            .ctx
            .device
            .push_error_scope(wgpu::ErrorFilter::Validation);
        self.ctx
            .queue
            .write_buffer(&self.params, 0, &self.param_bytes);
        self.bind_group();
        let bind_group = self.bind_group.as_ref().expect("built above");
        let mut encoder = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("plan"),
            });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("cem"),
                timestamp_writes: None,
            });
            let mut current = None;
            for op in &self.ops {
                if current != Some(op.kernel) {
                    let pipeline = &self
                        .pipelines
                        .iter()
                        .find(|(k, _)| *k == op.kernel)
                        .expect("every kernel has a pipeline")
                        .1;
                    pass.set_pipeline(pipeline);
                    current = Some(op.kernel);
                }
                pass.set_bind_group(0, bind_group, &[(op.slot as u64 * self.slot_bytes) as u32]);
                pass.dispatch_workgroups(op.groups[0], op.groups[1], op.groups[2]);
            }
        }
        let mut at = 0u64;
        for &(source, offset, len) in regions {
            let buffer = match source {
                Source::Arena => &self.arena,
                Source::Idx => &self.idx,
            };
            encoder.copy_buffer_to_buffer(
                buffer,
                (offset * 4) as u64,
                &self.staging,
                at,
                (len * 4) as u64,
            );
            at += (len * 4) as u64;
        }
        self.ctx.queue.submit([encoder.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err(
                format!(
                    "the planner's dispatches were rejected on {}: {e}",
                    self.ctx.adapter
                ),
                "this is a bug in the wgpu planner; plan with --planner-device cpu meanwhile",
            ));
        }
        if readback == 0 {
            return Ok(Vec::new());
        }
        let slice = self.staging.slice(..readback);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let readback_err = |message: String| Error::Readback {
            what: "the plan",
            message,
        };
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| readback_err(e.to_string()))?;
        rx.recv()
            .map_err(|e| readback_err(e.to_string()))?
            .map_err(|e| readback_err(e.to_string()))?;
        let out = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| readback_err(e.to_string()))?;
            bytemuck::cast_slice::<u8, u32>(&view).to_vec()
        };
        self.staging.unmap();
        Ok(out)
    }

    /// Writes the request, μ, σ and an empty best record into the arena.
    fn write_request(&self, a: &Arena, r: &PlanRequest, mean: &[f32], std: &[f32]) {
        let mut head = Vec::with_capacity(a.best + a.best_len - a.state);
        head.extend_from_slice(r.state);
        head.extend_from_slice(r.start_goal);
        head.extend_from_slice(r.goal);
        head.extend_from_slice(mean);
        head.extend_from_slice(std);
        head.resize(a.best + a.best_len - a.state, 0.0);
        debug_assert_eq!(a.state, 0);
        self.ctx.queue.write_buffer(
            &self.arena,
            (a.state * 4) as u64,
            bytemuck::cast_slice(&head),
        );
    }

    /// One CEM iteration on the given candidates `latents [k, H, latent]` (scores, subgoals,
    /// elite ranks, refit), everything read back. For the GPU-vs-CPU agreement tests and for
    /// debugging; [`PlannerBackend::plan`] never reads these back.
    pub fn evaluate(
        &mut self,
        model: &PlannerModel,
        config: &PlannerConfig,
        r: &PlanRequest,
        latents: &[f32],
        k: usize,
    ) -> Result<Evaluation> {
        check_request(model, r)?;
        self.upload_model(model)?;
        let h = r.horizon;
        let (l, gd) = (self.model.l, self.model.gd);
        let n = h * l;
        if latents.len() != k * n || k == 0 {
            return Err(Error::Planner {
                message: format!(
                    "evaluate: {} latents for k = {k} candidates of {h} × {l}",
                    latents.len()
                ),
            });
        }
        self.check_shape(k, h)?;
        let a = Arena::new(&self.model, k, h, self.max_chunk_rows);
        let e = elites(config.elite_fraction, k);
        self.reserve(a.total, k)?;
        self.write_request(&a, r, &vec![0.0; n], &vec![1.0; n]);
        let mut chain = vec![0.0f32; k * a.chain_stride];
        for (c, row) in chain.chunks_exact_mut(a.chain_stride).enumerate() {
            row[..gd].copy_from_slice(r.start_goal);
            for s in 0..h {
                let at = gd + s * (l + gd);
                row[at..at + l].copy_from_slice(&latents[(c * h + s) * l..(c * h + s + 1) * l]);
            }
        }
        self.ctx.queue.write_buffer(
            &self.arena,
            (a.chain * 4) as u64,
            bytemuck::cast_slice(&chain),
        );
        self.steps.clear();
        let base = self.base_step(&a, config, k, h, r.seed);
        let common = self.push_step(base);
        self.ops = self.record_iteration(&base, common, &a);
        let words = self.run(&[
            (Source::Arena, a.scores, k),
            (Source::Arena, a.chain, k * a.chain_stride),
            (Source::Idx, 0, e),
            (Source::Arena, a.mean, 2 * n),
        ])?;
        let f = |w: &[u32]| w.iter().map(|&b| f32::from_bits(b)).collect::<Vec<f32>>();
        let (scores, rest) = words.split_at(k);
        let (chain, rest) = rest.split_at(k * a.chain_stride);
        let (elite_idx, rest) = rest.split_at(e);
        let mut subgoals = Vec::with_capacity(k * h * gd);
        for row in f(chain).chunks_exact(a.chain_stride) {
            for s in 1..=h {
                subgoals.extend_from_slice(&row[s * (l + gd)..s * (l + gd) + gd]);
            }
        }
        let ms = f(rest);
        Ok(Evaluation {
            scores: f(scores),
            subgoals,
            elites: elite_idx.to_vec(),
            mean: ms[..n].to_vec(),
            std: ms[n..].to_vec(),
        })
    }

    /// `count` normals of stream `seed` at counters `base..base + count`, drawn by the
    /// sampling kernel (μ = 0, σ = 1): compare with `crate::planner::rng::normal`.
    pub fn draw_normals(&mut self, seed: u64, base: u64, count: usize) -> Result<Vec<f32>> {
        if count == 0 || count > 1 << 24 {
            return Err(Error::Planner {
                message: format!("draw_normals: count = {count} (need 1 ..= 16777216)"),
            });
        }
        self.reserve(3 * count, 1)?;
        let mut head = vec![0.0f32; count];
        head.resize(2 * count, 1.0);
        self.ctx
            .queue
            .write_buffer(&self.arena, 0, bytemuck::cast_slice(&head));
        self.steps.clear();
        // One candidate whose chain is just its `count` latents: goal_dim 0, one slot.
        let slot = self.push_step(Step {
            k: 1,
            h: 1,
            l: count as u32,
            n: count as u32,
            chain_stride: count as u32,
            seed_lo: seed as u32,
            seed_hi: (seed >> 32) as u32,
            base_lo: base as u32,
            base_hi: (base >> 32) as u32,
            off_mean: 0,
            off_std: count as u32,
            off_chain: 2 * count as u32,
            ..Step::default()
        });
        self.ops = vec![Op {
            kernel: Kernel::Sample,
            slot,
            groups: linear_groups(count),
        }];
        let words = self.run(&[(Source::Arena, 2 * count, count)])?;
        Ok(words.into_iter().map(f32::from_bits).collect())
    }
}

/// ρk rounded, at least 1: `PlannerConfig::elites` for `k` candidates.
fn elites(fraction: f32, k: usize) -> usize {
    ((k as f32 * fraction).round() as usize).clamp(1, k)
}

impl PlannerBackend for WgpuPlanner {
    fn name(&self) -> &'static str {
        "wgpu"
    }

    fn plan(
        &mut self,
        model: &PlannerModel,
        config: &PlannerConfig,
        r: &PlanRequest,
    ) -> Result<Plan> {
        config.check()?;
        check_request(model, r)?;
        self.upload_model(model)?;
        let (k, h, l) = (config.samples, r.horizon, self.model.l);
        let n = h * l;
        self.check_shape(k, h)?;
        let a = Arena::new(&self.model, k, h, self.max_chunk_rows);
        self.reserve(a.total, k)?;
        let mut mean = vec![0.0f32; n];
        if let (true, Some(prev)) = (config.warm_start, r.warm_mean) {
            // As the CPU: shift by one slot, the new last slot starts from the prior.
            for (i, m) in mean.iter_mut().enumerate() {
                if let Some(&v) = prev.get(i + l) {
                    *m = v;
                }
            }
        }
        self.write_request(&a, r, &mean, &vec![1.0; n]);
        self.steps.clear();
        let base = self.base_step(&a, config, k, h, r.seed);
        let common = self.push_step(base);
        let iteration = self.record_iteration(&base, common, &a);
        let mut ops = Vec::with_capacity(config.iterations * (iteration.len() + 1));
        for it in 0..config.iterations {
            let counter = (it * k * n) as u64;
            let slot = self.push_step(Step {
                base_lo: counter as u32,
                base_hi: (counter >> 32) as u32,
                ..base
            });
            ops.push(Op {
                kernel: Kernel::Sample,
                slot,
                groups: linear_groups(k * n),
            });
            ops.extend_from_slice(&iteration);
        }
        self.ops = ops;
        let words = self.run(&[(Source::Arena, a.mean, 2 * n + a.best_len)])?;
        let v: Vec<f32> = words.into_iter().map(f32::from_bits).collect();
        let best = &v[2 * n..];
        Ok(Plan {
            subgoals: best[2 + n..].to_vec(),
            latents: best[2..2 + n].to_vec(),
            objective: if best[1] > 0.5 {
                best[0]
            } else {
                f32::NEG_INFINITY
            },
            mean: v[..n].to_vec(),
            horizon: h,
        })
    }
}
