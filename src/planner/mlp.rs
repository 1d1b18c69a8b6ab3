//! Host-side MLPs for planning: weights in flat buffers (exported once per checkpoint), a
//! batched forward pass built on a blocked GEMM (the `gemm` crate burn's CPU backend uses).
//!
//! The same flat layout is what the WGSL backend uploads into storage buffers: per layer a
//! row-major `[in, out]` weight matrix and an `[out]` bias.

use crate::error::{Error, Result};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Identity,
    Relu,
    Tanh,
}

impl Activation {
    fn apply(self, x: &mut [f32]) {
        match self {
            Activation::Identity => {}
            Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Tanh => x.iter_mut().for_each(|v| *v = v.tanh()),
        }
    }
}

/// One affine layer: `y = x·W + b`, W row-major `[inputs, outputs]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// An MLP: hidden layers use `hidden`, the last layer `output`.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatMlp {
    pub layers: Vec<Dense>,
    pub hidden: Activation,
    pub output: Activation,
}

/// Reusable activations for [`FlatMlp::forward`] (two ping-pong buffers).
#[derive(Debug, Default)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl FlatMlp {
    pub fn new(layers: Vec<Dense>, hidden: Activation, output: Activation) -> Result<Self> {
        let bad = |message: String| Err(Error::Planner { message });
        if layers.is_empty() {
            return bad("an MLP needs at least one layer".into());
        }
        for (i, l) in layers.iter().enumerate() {
            if l.weight.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
                return bad(format!(
                    "layer {i}: weight {} / bias {} values for {}×{}",
                    l.weight.len(),
                    l.bias.len(),
                    l.inputs,
                    l.outputs
                ));
            }
            if i > 0 && layers[i - 1].outputs != l.inputs {
                return bad(format!(
                    "layer {i} takes {} inputs but layer {} gives {}",
                    l.inputs,
                    i - 1,
                    layers[i - 1].outputs
                ));
            }
        }
        Ok(Self {
            layers,
            hidden,
            output,
        })
    }

    /// Random weights (uniform ±1/√fan_in, PyTorch's default scale), for tests and benches.
    pub fn random(sizes: &[usize], hidden: Activation, output: Activation, seed: u64) -> Self {
        let mut rng = SmallRng::seed_from_u64(seed);
        let layers = sizes
            .windows(2)
            .map(|w| {
                let bound = 1.0 / (w[0] as f32).sqrt();
                Dense {
                    inputs: w[0],
                    outputs: w[1],
                    weight: (0..w[0] * w[1])
                        .map(|_| rng.random_range(-bound..bound))
                        .collect(),
                    bias: (0..w[1]).map(|_| rng.random_range(-bound..bound)).collect(),
                }
            })
            .collect();
        Self {
            layers,
            hidden,
            output,
        }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].inputs
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().expect("non-empty").outputs
    }

    /// Multiply-adds per input row (×2 for FLOPs).
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.inputs * l.outputs).sum()
    }

    /// `out[rows, output_dim] = mlp(x[rows, input_dim])`.
    pub fn forward(&self, x: &[f32], rows: usize, scratch: &mut Scratch, out: &mut [f32]) {
        assert_eq!(x.len(), rows * self.input_dim(), "planner MLP input");
        assert_eq!(out.len(), rows * self.output_dim(), "planner MLP output");
        let n = self.layers.len();
        let Scratch { a, b } = scratch;
        for (i, layer) in self.layers.iter().enumerate() {
            // Even layers write `a`, odd layers write `b`; each reads what the previous wrote.
            let (src, dst): (&[f32], &mut Vec<f32>) = if i % 2 == 0 {
                (if i == 0 { x } else { b.as_slice() }, a)
            } else {
                (a.as_slice(), b)
            };
            if i + 1 == n {
                affine(layer, src, rows, out, self.output);
            } else {
                dst.resize(rows * layer.outputs, 0.0);
                affine(layer, src, rows, dst, self.hidden);
            }
        }
    }
}

/// `y = act(x·W + b)` for a block of rows.
fn affine(layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], act: Activation) {
    let (k, m) = (layer.inputs, layer.outputs);
    let parallelism = if rows * m * k >= 1 << 18 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every pointer covers the [rows×m], [rows×k] and [k×m] row-major extents the
    // strides describe; dst does not alias the inputs.
    unsafe {
        gemm::gemm(
            rows,
            m,
            k,
            y.as_mut_ptr(),
            1,
            m as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            layer.weight.as_ptr(),
            1,
            m as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
    // Bias and activation in one pass over the product (not a bias copy per row before
    // the GEMM: with narrow layers those small copies cost as much as the product).
    for row in y[..rows * m].chunks_exact_mut(m) {
        for (v, b) in row.iter_mut().zip(&layer.bias) {
            *v += b;
        }
        act.apply(row);
    }
}
