//! The learning core: burn modules shared by every agent.
//!
//! - [`mlp`]: MLPs with an ensemble axis (a twin critic is one batched product per layer).
//! - [`init`]: layer initialisation (PyTorch's default; CORL's orthogonal and Xavier schemes).
//! - [`policy`]: deterministic tanh policy; Gaussian policy (tanh-Gaussian with the
//!   log-det correction, or CORL IQL's tanh-mean form with an optional free log-std).
//! - [`critic`]: Q ensembles (twin Q) and V.
//! - [`members`]: E single networks stacked into one ensemble network, and back.
//! - [`polyak`]: target copies that really are copies, and the soft update.
//! - [`normalizer`]: observation/goal statistics saved with an agent.
//! - [`adam`]: Adam, fused into one host pass per parameter on burn flex.
//! - [`device`]: `cpu | wgpu | auto` → a burn `Device`.
//!
//! Goal conditioning is uniform: every network's input is `[obs | goal (| act)]`, with
//! goal_dim 0 meaning no goal input.

pub mod adam;
pub mod critic;
pub mod device;
pub mod fused;
pub mod init;
pub mod inspect;
pub mod members;
pub mod mlp;
pub mod normalizer;
pub mod policy;
pub mod polyak;
pub mod vae;

use burn::tensor::{Device, Tensor, TensorData};

/// Mean squared error of each member's rows (PyTorch's `F.mse_loss` per member):
/// `[E, B, D]`, `[E, B, D]` → `[E]`.
pub fn mse_members(a: Tensor<3>, b: Tensor<3>) -> Tensor<1> {
    let [e, _, _] = a.dims();
    (a - b).square().mean_dim(2).mean_dim(1).reshape([e])
}

/// `[obs | goal | act]` along the feature (last) axis, for `[B, ·]` inputs or `[E, B, ·]`
/// per-member ones. A network built with `goal_dim > 0` must be given a goal, and one built
/// without must not: either mistake would silently shift every later feature, so it panics
/// (agents validate host inputs before they get here).
pub fn net_input<const D: usize>(
    obs: Tensor<D>,
    goal: Option<Tensor<D>>,
    act: Option<Tensor<D>>,
    goal_dim: usize,
) -> Tensor<D> {
    let mut parts = vec![obs];
    match (goal, goal_dim) {
        (Some(g), d) if d > 0 => {
            assert_eq!(g.dims()[D - 1], d, "net_input: goal has the wrong width");
            parts.push(g);
        }
        (None, 0) => {}
        (Some(_), _) => panic!("net_input: a goal was given to a network without a goal input"),
        (None, d) => panic!("net_input: the network expects a goal of width {d}"),
    }
    if let Some(a) = act {
        parts.push(a);
    }
    if parts.len() == 1 {
        parts.pop().expect("one part")
    } else {
        Tensor::cat(parts, D - 1)
    }
}

/// A `[rows, cols]` tensor from row-major host data.
pub fn tensor2(data: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    debug_assert_eq!(data.len(), rows * cols);
    Tensor::from_data(TensorData::new(data.to_vec(), [rows, cols]), device)
}

/// A `[n]` tensor from host data.
pub fn tensor1(data: &[f32], device: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(data.to_vec(), [data.len()]), device)
}
