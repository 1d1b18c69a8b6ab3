//! Weight initialisation of linear layers: PyTorch's `nn.Linear` default and the schemes of
//! CORL's `init_module_weights` (orthogonal, Xavier-uniform, zero bias).
//!
//! Every draw comes from a host RNG, member by member (all of member e's values before member
//! e + 1's), so a seed gives the same network on every backend and member e of an ensemble
//! layer is what a single-member layer drawn from the same RNG state would be.
//!
//! Weights are produced in this crate's layout `[in, out]` (PyTorch stores `[out, in]`); the
//! schemes are those of PyTorch's weight, transposed:
//!
//! - [`LayerInit::Default`]: weight and bias ~ U(−1/√in, 1/√in).
//! - [`LayerInit::Orthogonal`] (`nn.init.orthogonal_`): a standard-normal `[out, in]` matrix
//!   (transposed when out < in), its QR factor Q with the signs of diag(R) (modified
//!   Gram–Schmidt in f64, which gives R a positive diagonal directly), times `gain`: the
//!   smaller side's vectors are orthonormal × gain. Zero bias.
//! - [`LayerInit::XavierUniform`] (`nn.init.xavier_uniform_`): weight ~ U(±gain·√(6/(in +
//!   out))). Zero bias.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// How one linear layer's weight and bias are drawn (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LayerInit {
    /// PyTorch's `nn.Linear` default: weight and bias ~ U(−1/√in, 1/√in).
    #[default]
    Default,
    /// `orthogonal_(weight, gain)`, bias 0.
    Orthogonal { gain: f64 },
    /// `xavier_uniform_(weight, gain)`, bias 0.
    XavierUniform { gain: f64 },
}

impl LayerInit {
    /// One member's (weight `[d_in, d_out]` row-major, bias `[d_out]`), weight drawn first.
    pub fn draw(self, d_in: usize, d_out: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>) {
        match self {
            Self::Default => {
                let bound = 1.0 / (d_in as f32).sqrt();
                let mut draw = |n: usize| -> Vec<f32> {
                    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
                };
                let w = draw(d_in * d_out);
                (w, draw(d_out))
            }
            Self::Orthogonal { gain } => (orthogonal(d_in, d_out, gain, rng), vec![0.0; d_out]),
            Self::XavierUniform { gain } => {
                (xavier_uniform(d_in, d_out, gain, rng), vec![0.0; d_out])
            }
        }
    }
}

/// The initialisation of every layer of an MLP: its hidden layers and its output layer.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpInit {
    pub hidden: LayerInit,
    pub last: LayerInit,
}

impl MlpInit {
    /// CORL's `init_module_weights(module, orthogonal_init)`: with `orthogonal`, hidden layers
    /// orthogonal (gain √2) and the last orthogonal (gain 1e-2); without, hidden layers keep
    /// PyTorch's default and the last is Xavier-uniform (gain 1e-2). Modified layers have
    /// zero bias.
    pub fn corl(orthogonal: bool) -> Self {
        if orthogonal {
            Self {
                hidden: LayerInit::Orthogonal {
                    gain: std::f64::consts::SQRT_2,
                },
                last: LayerInit::Orthogonal { gain: 1e-2 },
            }
        } else {
            Self {
                hidden: LayerInit::Default,
                last: LayerInit::XavierUniform { gain: 1e-2 },
            }
        }
    }
}

/// A `[d_in, d_out]` weight (row-major) whose transpose is PyTorch's `orthogonal_` of an
/// `[d_out, d_in]` weight with `gain`: WᵀW = gain²·I when d_in ≥ d_out, WWᵀ = gain²·I
/// otherwise.
pub fn orthogonal(d_in: usize, d_out: usize, gain: f64, rng: &mut impl Rng) -> Vec<f32> {
    // PyTorch's [rows = out, cols = in] normal draw, row-major.
    let (rows, cols) = (d_out, d_in);
    let a: Vec<f64> = (0..rows * cols)
        .map(|_| StandardNormal.sample(rng))
        .collect();
    // The tall form [m, n], m ≥ n: the draw itself, or its transpose when rows < cols.
    let tall = rows >= cols;
    let (m, n) = if tall { (rows, cols) } else { (cols, rows) };
    let at = |i: usize, j: usize| {
        if tall {
            a[i * cols + j]
        } else {
            a[j * cols + i]
        }
    };
    // Column-major columns of the tall matrix, orthonormalised in place.
    let mut q: Vec<Vec<f64>> = (0..n).map(|j| (0..m).map(|i| at(i, j)).collect()).collect();
    for j in 0..n {
        let (done, rest) = q.split_at_mut(j);
        let v = &mut rest[0];
        // Modified Gram–Schmidt, twice ("twice is enough") for orthogonality to rounding.
        for _ in 0..2 {
            for u in done.iter() {
                let dot: f64 = u.iter().zip(v.iter()).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(u).for_each(|(x, y)| *x -= dot * y);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
    }
    // Q is [m, n]. Tall: Q = W_pt [out, in], so ours [in, out] is Qᵀ: w[i][o] = Q[o][i] =
    // column i, row o. Wide: W_pt = Qᵀ with Q [in, out], so ours is Q: w[i][o] = column o,
    // row i.
    let scaled = |x: f64| (gain * x) as f32;
    if tall {
        q.iter()
            .flat_map(|col| col.iter().map(|&x| scaled(x)))
            .collect()
    } else {
        (0..d_in)
            .flat_map(|i| q.iter().map(move |col| scaled(col[i])))
            .collect()
    }
}

/// A `[d_in, d_out]` weight ~ U(±gain·√(6/(d_in + d_out))) (PyTorch's `xavier_uniform_`).
pub fn xavier_uniform(d_in: usize, d_out: usize, gain: f64, rng: &mut impl Rng) -> Vec<f32> {
    let bound = (gain * (6.0 / (d_in + d_out) as f64).sqrt()) as f32;
    (0..d_in * d_out)
        .map(|_| rng.random_range(-bound..=bound))
        .collect()
}
