//! Fused loss kernels: the per-member critic and value losses as one forward and one backward
//! kernel each, instead of the chain of elementwise ops, reductions and their autodiff nodes
//! that burn would otherwise launch (issue 6 §2).
//!
//! - [`ensemble_mse_groups`]: Σ_k mean_b (q[g, k, b] − y[g, b])² per group g, the TD loss of
//!   every critic-based agent (CQL, BCQ, IQL, TD3+BC; a group is one member's heads).
//! - [`expectile_losses`]: mean_b |τ_e − 1(u < 0)| · u² per member e, IQL's value loss
//!   (Kostrikov et al. 2021, eq. 5), τ one value per member (batched members of different
//!   expectiles run the same kernel).
//!
//! They are a burn backend extension ([`FusedLosses`]): on a wgpu device the forward and the
//! backward are the hand-written WGSL kernels in `shaders/loss_*.wgsl`, launched on burn's
//! own buffers through its cubecl client (so no copy in or out, and burn's fusion queue runs
//! them in order with the ops around them); on the CPU (burn flex) they are the same maths
//! composed from burn's primitive ops. Under autodiff both backends get one graph node with the
//! closed-form gradient below, so the backward is one kernel on wgpu as well:
//!
//! - ∂/∂q[g, k, b] = 2 (q − y) / B · ḡ[g],   ∂/∂y[g, b] = −Σ_k 2 (q − y) / B · ḡ[g]
//! - ∂/∂u[e, b] = 2 |τ_e − 1(u < 0)| · u / B · ḡ[e]
//!
//! `tests/fused_losses.rs` checks values and gradients against the plain burn composition on the
//! CPU, and the WGSL kernels against the CPU on lavapipe.

use super::members::PerMember;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::fusion::custom::TensorSpec;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension,
    get_or_init_device_settings,
};
use burn::tensor::{DType, Shape, Tensor, TensorData};
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl::ir::UIntKind;
use burn_cubecl::cubecl::ir::metadata::Info;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::cubecl::server::KernelArguments;
use burn_cubecl::cubecl::{CubeKernel, PrecompiledSource, RuntimeId};
use burn_cubecl::tensor::CubeTensor;

/// Σ_k mean_b (q[g, k, b] − y[g, b])² per group: qs `[G, K, B]`, targets `[G, B]` → `[G]`.
pub fn ensemble_mse_groups(qs: Tensor<3>, targets: Tensor<2>) -> Tensor<1> {
    let [g, _, b] = qs.dims();
    assert_eq!(
        targets.dims(),
        [g, b],
        "ensemble_mse_groups: targets must be [G, B]"
    );
    Tensor::from_dispatch(<Dispatch as FusedLosses>::ensemble_mse_groups(
        qs.into_dispatch(),
        targets.into_dispatch(),
    ))
}

/// mean_b |τ_e − 1(u < 0)| · u² per member e: diff `[E, B]` → `[E]`, τ one value for all
/// members or one each (batched members of different settings); either way one fused op, τ
/// rounded to f32 (on wgpu the values travel in the kernel's small `Dims` buffer).
pub fn expectile_losses(diff: Tensor<2>, expectile: impl Into<PerMember>) -> Tensor<1> {
    let expectile = expectile.into();
    let [e, _] = diff.dims();
    if let PerMember::Each(taus) = &expectile {
        assert_eq!(
            taus.len(),
            e,
            "expectile_losses: {} τ for {e} members",
            taus.len()
        );
    }
    let taus = (0..e).map(|m| expectile.get(m) as f32).collect();
    Tensor::from_dispatch(<Dispatch as FusedLosses>::expectile_losses(
        diff.into_dispatch(),
        taus,
    ))
}

/// The same losses as plain burn tensor ops (what the fused kernels replace): the reference
/// `tests/fused_losses.rs` checks them against and `benches/fused_losses.rs` times them against.
pub mod reference {
    use burn::tensor::Tensor;

    /// [`super::ensemble_mse_groups`] composed from burn ops.
    pub fn ensemble_mse_groups(qs: Tensor<3>, targets: Tensor<2>) -> Tensor<1> {
        let [g, _, b] = qs.dims();
        (qs - targets.unsqueeze_dim::<3>(1))
            .square()
            .sum_dim(2)
            .sum_dim(1)
            .reshape([g])
            .div_scalar(b as f64)
    }

    /// [`super::expectile_losses`] composed from burn ops.
    pub fn expectile_losses(diff: Tensor<2>, expectile: f64) -> Tensor<1> {
        let [e, _] = diff.dims();
        // |τ − 1(u<0)| is 1 − τ where u < 0 and τ elsewhere: τ + (1 − 2τ)·1(u<0).
        let below = diff.clone().lower_elem(0.0).float();
        let weight = below
            .mul_scalar(1.0 - 2.0 * expectile)
            .add_scalar(expectile);
        (weight * diff.square()).mean_dim(1).reshape([e])
    }
}

/// The fused losses and their backward passes, per backend. The default bodies are the
/// composed form (burn flex runs it; the autodiff backend overrides the forwards to record one
/// node whose backward calls the `_grad` methods).
#[backend_extension(Cube, Fusion, Flex, Autodiff)]
pub trait FusedLosses: Backend {
    /// qs `[G, K, B]`, targets `[G, B]` → `[G]`.
    #[fusion(meta = |qs, _targets| per_row(qs))]
    fn ensemble_mse_groups(qs: FloatTensor<Self>, targets: FloatTensor<Self>) -> FloatTensor<Self> {
        composed::ensemble_mse_groups::<Self>(qs, targets)
    }

    /// (∂/∂qs, ∂/∂targets) of Σ_g grad[g] · loss[g].
    #[fusion(meta = |qs, targets, _grad| (qs.clone(), targets.clone()))]
    fn ensemble_mse_groups_grad(
        qs: FloatTensor<Self>,
        targets: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        composed::ensemble_mse_groups_grad::<Self>(qs, targets, grad)
    }

    /// diff `[E, B]`, one τ per member → `[E]`.
    #[fusion(meta = |diff, _expectile| per_row(diff))]
    fn expectile_losses(diff: FloatTensor<Self>, expectile: Vec<f32>) -> FloatTensor<Self> {
        composed::expectile_losses::<Self>(diff, expectile)
    }

    /// ∂/∂diff of Σ_e grad[e] · loss[e].
    #[fusion(dtype = diff, shape = diff)]
    fn expectile_losses_grad(
        diff: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        expectile: Vec<f32>,
    ) -> FloatTensor<Self> {
        composed::expectile_losses_grad::<Self>(diff, grad, expectile)
    }
}

/// The spec of a `[rows]` output for an input whose first dimension is `rows`.
fn per_row(input: &TensorSpec) -> TensorSpec {
    TensorSpec::new(Shape::new([input.shape[0]]), input.dtype)
}

impl FusedLosses for Flex {}

/// The composed forms on any backend's primitives: the CPU path, and the fallback of the cubecl
/// path where the WGSL kernels cannot run (tensors that are not f32, runtimes other than wgpu).
mod composed {
    use super::*;

    /// `[G, B]` → `[G, 1, B]`, broadcast against the heads.
    fn heads_axis<B: Backend>(targets: FloatTensor<B>) -> FloatTensor<B> {
        let [g, b] = dims2(&targets);
        B::float_reshape(targets, Shape::new([g, 1, b]))
    }

    pub fn ensemble_mse_groups<B: Backend>(
        qs: FloatTensor<B>,
        targets: FloatTensor<B>,
    ) -> FloatTensor<B> {
        let [g, _, b] = dims3(&qs);
        let d = B::float_sub(qs, heads_axis::<B>(targets));
        let sq = B::float_mul(d.clone(), d);
        let per_group = B::float_sum_dim(B::float_sum_dim(sq, 2), 1);
        B::float_mul_scalar(
            B::float_reshape(per_group, Shape::new([g])),
            (1.0 / b as f64).into(),
        )
    }

    pub fn ensemble_mse_groups_grad<B: Backend>(
        qs: FloatTensor<B>,
        targets: FloatTensor<B>,
        grad: FloatTensor<B>,
    ) -> (FloatTensor<B>, FloatTensor<B>) {
        let [g, k, b] = dims3(&qs);
        let scale = B::float_mul_scalar(
            B::float_reshape(grad, Shape::new([g, 1, 1])),
            (2.0 / b as f64).into(),
        );
        let grad_qs = B::float_mul(B::float_sub(qs, heads_axis::<B>(targets)), scale);
        let grad_targets = B::float_neg(B::float_reshape(
            B::float_sum_dim(grad_qs.clone(), 1),
            Shape::new([g, b]),
        ));
        debug_assert_eq!(dims3(&grad_qs), [g, k, b]);
        (grad_qs, grad_targets)
    }

    /// |τ_e − 1(u < 0)| = τ_e + (1 − 2τ_e)·1(u < 0) against diff `[E, B]`: scalar ops when the
    /// members share τ (most runs: no column to build), else τ as an `[E, 1]` column.
    fn expectile_weight<B: Backend>(diff: FloatTensor<B>, expectile: &[f32]) -> FloatTensor<B> {
        let [e, _] = dims2(&diff);
        assert_eq!(
            expectile.len(),
            e,
            "expectile loss: {} τ for {e} members",
            expectile.len()
        );
        let dtype = diff.dtype();
        let device = diff.device();
        let bool_dtype = get_or_init_device_settings::<B>(&device).bool_dtype;
        let below = B::bool_into_float(
            B::float_lower_elem(diff, 0.0f32.into(), bool_dtype),
            dtype.into(),
        );
        match expectile {
            [first, rest @ ..] if rest.iter().all(|t| t == first) => B::float_add_scalar(
                B::float_mul_scalar(below, (1.0 - 2.0 * first).into()),
                (*first).into(),
            ),
            _ => {
                let column = |values: Vec<f32>| {
                    B::float_from_data(
                        TensorData::new(values, [e, 1]).convert_dtype(dtype),
                        &device,
                    )
                };
                let slope = column(expectile.iter().map(|t| 1.0 - 2.0 * t).collect());
                B::float_add(B::float_mul(below, slope), column(expectile.to_vec()))
            }
        }
    }

    pub fn expectile_losses<B: Backend>(
        diff: FloatTensor<B>,
        expectile: Vec<f32>,
    ) -> FloatTensor<B> {
        let [e, _] = dims2(&diff);
        let weight = expectile_weight::<B>(diff.clone(), &expectile);
        let terms = B::float_mul(weight, B::float_mul(diff.clone(), diff));
        B::float_reshape(B::float_mean_dim(terms, 1), Shape::new([e]))
    }

    pub fn expectile_losses_grad<B: Backend>(
        diff: FloatTensor<B>,
        grad: FloatTensor<B>,
        expectile: Vec<f32>,
    ) -> FloatTensor<B> {
        let [e, b] = dims2(&diff);
        let weight = expectile_weight::<B>(diff.clone(), &expectile);
        let scale = B::float_mul_scalar(
            B::float_reshape(grad, Shape::new([e, 1])),
            (2.0 / b as f64).into(),
        );
        B::float_mul(B::float_mul(weight, diff), scale)
    }
}

fn dims2<T: TensorMetadata>(t: &T) -> [usize; 2] {
    let s = t.shape();
    [s[0], s[1]]
}

fn dims3<T: TensorMetadata>(t: &T) -> [usize; 3] {
    let s = t.shape();
    [s[0], s[1], s[2]]
}

// ---------------------------------------------------------------------------------------------
// Autodiff: one node per loss, whose backward is the fused `_grad` call of the inner backend.

#[derive(Debug)]
struct EnsembleMseBackward;

impl<B: FusedLosses> Backward<B, 2> for EnsembleMseBackward {
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (qs, targets) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let (grad_qs, grad_targets) = B::ensemble_mse_groups_grad(qs, targets, grad);
        let [qs_node, targets_node] = ops.parents;
        if let Some(node) = qs_node {
            grads.register::<B>(node.id, grad_qs);
        }
        if let Some(node) = targets_node {
            grads.register::<B>(node.id, grad_targets);
        }
    }
}

#[derive(Debug)]
struct ExpectileBackward;

impl<B: FusedLosses> Backward<B, 1> for ExpectileBackward {
    type State = (FloatTensor<B>, Vec<f32>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (diff, expectile) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let [diff_node] = ops.parents;
        if let Some(node) = diff_node {
            grads.register::<B>(node.id, B::expectile_losses_grad(diff, grad, expectile));
        }
    }
}

impl<B: FusedLosses, C: CheckpointStrategy> FusedLosses for Autodiff<B, C> {
    fn ensemble_mse_groups(qs: FloatTensor<Self>, targets: FloatTensor<Self>) -> FloatTensor<Self> {
        let (qs, qs_node) = qs.into_parts();
        let (targets, targets_node) = targets.into_parts();
        // Compute-bound: the backward keeps its inputs rather than recomputing them.
        match EnsembleMseBackward
            .prepare::<C>([qs_node, targets_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let out = B::ensemble_mse_groups(qs.clone(), targets.clone());
                prep.finish((qs, targets), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::ensemble_mse_groups(qs, targets)),
        }
    }

    fn expectile_losses(diff: FloatTensor<Self>, expectile: Vec<f32>) -> FloatTensor<Self> {
        let (diff, diff_node) = diff.into_parts();
        match ExpectileBackward
            .prepare::<C>([diff_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let out = B::expectile_losses(diff.clone(), expectile.clone());
                prep.finish((diff, expectile), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::expectile_losses(diff, expectile)),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// wgpu: the WGSL kernels on burn's cubecl buffers.

/// One hand-written WGSL kernel (entry point `main`, workgroup size 256 in the text).
#[derive(Clone, Copy)]
struct WgslKernel {
    name: &'static str,
    source: &'static str,
}

/// The kernel in `shaders/<name>.wgsl`, after the declarations all of them share.
macro_rules! wgsl_kernel {
    ($name:literal) => {
        WgslKernel {
            name: $name,
            source: concat!(
                include_str!("../../shaders/loss_common.wgsl"),
                include_str!(concat!("../../shaders/", $name, ".wgsl"))
            ),
        }
    };
}

const MSE: WgslKernel = wgsl_kernel!("loss_ensemble_mse");
const MSE_GRAD: WgslKernel = wgsl_kernel!("loss_ensemble_mse_grad");
const EXPECTILE: WgslKernel = wgsl_kernel!("loss_expectile");
const EXPECTILE_GRAD: WgslKernel = wgsl_kernel!("loss_expectile_grad");

/// Invocations per workgroup, as every `shaders/loss_*.wgsl` declares.
const WORKGROUP: usize = 256;
/// Workgroups per dispatch dimension (WebGPU's minimum limit, which every adapter allows).
const MAX_GROUPS_PER_DIM: usize = 65_535;

impl KernelMetadata for WgslKernel {
    fn id(&self) -> KernelId {
        // The compiled-pipeline cache is keyed by this id, so it names the kernel and its text.
        KernelId::new::<Self>().info((self.name, self.source))
    }

    fn address_type(&self) -> ElemType {
        ElemType::UInt(UIntKind::U32)
    }
}

impl CubeKernel for WgslKernel {
    fn define(&self) -> KernelDefinition {
        // No IR: the text in `source` is the kernel. The definition only carries settings.
        let settings = KernelSettings::new(
            CubeDim::new_1d(WORKGROUP as u32).into(),
            ExecutionMode::Checked,
            AddressType::U32,
        );
        KernelDefinition {
            body: Scope::root(settings.clone()),
            settings,
            info: Info::default(),
        }
    }

    fn source(&self) -> Option<PrecompiledSource> {
        Some(PrecompiledSource {
            source: self.source.to_string(),
            entrypoint_name: "main".to_string(),
            lang: "wgsl",
        })
    }
}

/// WGSL loss kernels dispatched by this process: lets a test see that the kernels, not the
/// composed fallback, ran.
static WGSL_LAUNCHES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many fused-loss WGSL kernels this process has dispatched so far.
pub fn wgsl_launches() -> u64 {
    WGSL_LAUNCHES.load(std::sync::atomic::Ordering::Relaxed)
}

impl WgslKernel {
    /// Dispatch `groups` workgroups (spilling into y past the per-dimension limit) over the
    /// buffers, in binding order.
    fn launch(self, like: &CubeTensor, groups: usize, buffers: Vec<BufferBindingOf>) {
        let x = groups.clamp(1, MAX_GROUPS_PER_DIM);
        let y = groups.div_ceil(x).max(1);
        let args = buffers
            .into_iter()
            .fold(KernelArguments::new(), |args, b| args.with_buffer(b));
        like.client.launch(
            Box::new(self),
            CubeCount::Static(x as u32, y as u32, 1),
            args,
        );
        WGSL_LAUNCHES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
}

type BufferBindingOf = burn_cubecl::cubecl::server::BufferBinding;

fn contiguous(t: CubeTensor) -> CubeTensor {
    burn_cubecl::kernel::into_contiguous(t)
}

fn binding(t: &CubeTensor) -> BufferBindingOf {
    t.handle.clone().binding()
}

fn empty_like(like: &CubeTensor, shape: Shape) -> CubeTensor {
    burn_cubecl::ops::numeric::empty_device_contiguous_dtype(
        like.client.clone(),
        like.device.clone(),
        shape,
        DType::F32,
    )
}

/// The `Dims` of `shaders/loss_common.wgsl` (groups, heads, batch, then the per-group
/// parameters: one τ per member, or none) as one small storage buffer.
fn dims(like: &CubeTensor, [groups, heads, batch]: [usize; 3], params: &[f32]) -> BufferBindingOf {
    let mut words = vec![
        u32_dim(groups, "groups"),
        u32_dim(heads, "heads"),
        u32_dim(batch, "batch"),
    ];
    words.extend(params.iter().map(|p| p.to_bits()));
    if params.is_empty() {
        // A runtime-sized array binds at least one element.
        words.push(0);
    }
    like.client
        .create_from_slice(bytemuck::cast_slice(&words))
        .binding()
}

/// Whether the WGSL kernels can take these tensors: f32, on the wgpu runtime (the cubecl
/// backend also covers CUDA, ROCm, Metal and the CPU runtime, which cannot run WGSL text).
/// Anything else takes the composed form.
fn wgsl_runs(tensors: &[&CubeTensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.dtype == DType::F32 && t.device.runtime() == RuntimeId::Wgpu)
}

fn u32_dim(n: usize, what: &str) -> u32 {
    u32::try_from(n).unwrap_or_else(|_| panic!("fused loss: {what} = {n} exceeds u32"))
}

impl FusedLosses for CubeBackend {
    fn ensemble_mse_groups(qs: FloatTensor<Self>, targets: FloatTensor<Self>) -> FloatTensor<Self> {
        if !wgsl_runs(&[&qs, &targets]) {
            return composed::ensemble_mse_groups::<Self>(qs, targets);
        }
        let [g, k, b] = dims3(&qs);
        let (qs, targets) = (contiguous(qs), contiguous(targets));
        let loss = empty_like(&qs, Shape::new([g]));
        MSE.launch(
            &qs,
            g,
            vec![
                binding(&qs),
                binding(&targets),
                dims(&qs, [g, k, b], &[]),
                binding(&loss),
            ],
        );
        loss
    }

    fn ensemble_mse_groups_grad(
        qs: FloatTensor<Self>,
        targets: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        if !wgsl_runs(&[&qs, &targets, &grad]) {
            return composed::ensemble_mse_groups_grad::<Self>(qs, targets, grad);
        }
        let [g, k, b] = dims3(&qs);
        let (qs, targets, grad) = (contiguous(qs), contiguous(targets), contiguous(grad));
        let grad_qs = empty_like(&qs, Shape::new([g, k, b]));
        let grad_targets = empty_like(&qs, Shape::new([g, b]));
        MSE_GRAD.launch(
            &qs,
            (g * b).div_ceil(WORKGROUP),
            vec![
                binding(&qs),
                binding(&targets),
                dims(&qs, [g, k, b], &[]),
                binding(&grad),
                binding(&grad_qs),
                binding(&grad_targets),
            ],
        );
        (grad_qs, grad_targets)
    }

    fn expectile_losses(diff: FloatTensor<Self>, expectile: Vec<f32>) -> FloatTensor<Self> {
        if !wgsl_runs(&[&diff]) {
            return composed::expectile_losses::<Self>(diff, expectile);
        }
        let [e, b] = dims2(&diff);
        let diff = contiguous(diff);
        let loss = empty_like(&diff, Shape::new([e]));
        EXPECTILE.launch(
            &diff,
            e,
            vec![
                binding(&diff),
                dims(&diff, [e, 1, b], &expectile),
                binding(&loss),
            ],
        );
        loss
    }

    fn expectile_losses_grad(
        diff: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        expectile: Vec<f32>,
    ) -> FloatTensor<Self> {
        if !wgsl_runs(&[&diff, &grad]) {
            return composed::expectile_losses_grad::<Self>(diff, grad, expectile);
        }
        let [e, b] = dims2(&diff);
        let (diff, grad) = (contiguous(diff), contiguous(grad));
        let grad_diff = empty_like(&diff, Shape::new([e, b]));
        EXPECTILE_GRAD.launch(
            &diff,
            (e * b).div_ceil(WORKGROUP),
            vec![
                binding(&diff),
                dims(&diff, [e, 1, b], &expectile),
                binding(&grad),
                binding(&grad_diff),
            ],
        );
        grad_diff
    }
}
