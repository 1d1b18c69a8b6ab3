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
    pub fn apply(self, x: &mut [f32]) {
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

/// Reusable activations for [`FlatMlp::forward`]: two ping-pong buffers, and one scratch per
/// thread's share of the rows.
#[derive(Debug, Default)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    parts: Vec<Scratch>,
}

/// Rows a layer's GEMM takes at once: a block's activations (256 rows × 256 wide = 256 KB)
/// stay in L2 from one layer to the next, where one GEMM over all rows of a large batch
/// streams every hidden layer through memory (at 45k rows the 256×256 layer then ran at
/// ~55% of its in-cache speed, and the bias/activation pass over it cost as much again).
const BLOCK_ROWS: usize = 256;

/// Below this many multiply-adds a forward pass stays on the calling thread (waking the
/// pool costs more than the work).
const PARALLEL_MACS: usize = 1 << 20;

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
    ///
    /// Large batches are split into one contiguous share of rows per pool thread, and each
    /// share runs every layer block by block ([`BLOCK_ROWS`]) with single-threaded GEMMs: one
    /// pool dispatch per pass instead of one per layer, and the activations stay in cache.
    pub fn forward(&self, x: &[f32], rows: usize, scratch: &mut Scratch, out: &mut [f32]) {
        let ind = self.input_dim();
        assert_eq!(x.len(), rows * ind, "planner MLP input");
        let first = &self.layers[0];
        let act = if self.layers.len() == 1 {
            self.output
        } else {
            self.hidden
        };
        self.forward_with_first(
            rows,
            |start, n, dst| affine(first, &x[start * ind..(start + n) * ind], n, dst, act),
            self.macs_per_row(),
            scratch,
            out,
        );
    }

    /// [`FlatMlp::forward`] with the first layer's activations supplied by `first(start, n,
    /// dst)`, which writes rows `start..start + n` of act(x·W₀ + b₀) into `dst` `[n,
    /// layers[0].outputs]`; for callers whose inputs have structure a GEMM cannot see (the
    /// planner's value rows differ only in a few goal entries). `macs_per_row` is the work
    /// per row, for the threading decision. A one-layer MLP's output is `first` itself.
    pub fn forward_with_first(
        &self,
        rows: usize,
        first: impl Fn(usize, usize, &mut [f32]) + Sync,
        macs_per_row: usize,
        scratch: &mut Scratch,
        out: &mut [f32],
    ) {
        let outd = self.output_dim();
        assert_eq!(out.len(), rows * outd, "planner MLP output");
        let parts = if rows * macs_per_row >= PARALLEL_MACS {
            rayon::current_num_threads().min(rows.div_ceil(BLOCK_ROWS))
        } else {
            1
        };
        if parts <= 1 {
            return self.forward_blocks(0, rows, &first, scratch, out);
        }
        use rayon::prelude::*;
        let per = rows.div_ceil(parts);
        scratch.parts.resize_with(parts, Scratch::default);
        out.par_chunks_mut(per * outd)
            .zip(scratch.parts.par_iter_mut())
            .enumerate()
            .for_each(|(i, (out, scratch))| {
                self.forward_blocks(i * per, out.len() / outd, &first, scratch, out)
            });
    }

    fn forward_blocks(
        &self,
        at: usize,
        rows: usize,
        first: &(impl Fn(usize, usize, &mut [f32]) + Sync),
        scratch: &mut Scratch,
        out: &mut [f32],
    ) {
        let outd = self.output_dim();
        for start in (0..rows).step_by(BLOCK_ROWS) {
            let n = BLOCK_ROWS.min(rows - start);
            let out = &mut out[start * outd..(start + n) * outd];
            if self.layers.len() == 1 {
                first(at + start, n, out);
                continue;
            }
            let Scratch { a, b, .. } = scratch;
            a.resize(n * self.layers[0].outputs, 0.0);
            first(at + start, n, a);
            let last = self.layers.len() - 1;
            for (i, layer) in self.layers.iter().enumerate().skip(1) {
                // Odd layers read `a` and write `b`, even layers the reverse.
                let (src, dst): (&[f32], &mut Vec<f32>) = if i % 2 == 1 {
                    (a.as_slice(), b)
                } else {
                    (b.as_slice(), a)
                };
                if i == last {
                    affine(layer, src, n, out, self.output);
                } else {
                    dst.resize(n * layer.outputs, 0.0);
                    affine(layer, src, n, dst, self.hidden);
                }
            }
        }
    }
}

/// act(base + Σ_j coef_j · row_j) for one output row: the first layer of an MLP whose input
/// differs from a precomputed `base` (bias + the fixed inputs' product) only in a few
/// entries, with `rows[j]` the weight rows of those entries.
pub fn structured_first(
    base: &[f32],
    coefs: &[f32],
    rows: &[&[f32]],
    act: Activation,
    out: &mut [f32],
) {
    if let ([c0, c1, c2, c3], [w0, w1, w2, w3]) = (coefs, rows) {
        // 2-D goals (the mazes): one fused pass over the outputs.
        let n = out.len();
        let (w0, w1, w2, w3, base) = (&w0[..n], &w1[..n], &w2[..n], &w3[..n], &base[..n]);
        for o in 0..n {
            out[o] = base[o] + c0 * w0[o] + c1 * w1[o] + c2 * w2[o] + c3 * w3[o];
        }
    } else {
        out.copy_from_slice(base);
        for (&c, w) in coefs.iter().zip(rows) {
            for (o, &wv) in out.iter_mut().zip(w.iter()) {
                *o += c * wv;
            }
        }
    }
    act.apply(out);
}

/// `y = act(x·W + b)` for a block of rows, on the calling thread.
fn affine(layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], act: Activation) {
    let (k, m) = (layer.inputs, layer.outputs);
    if m == 1 {
        // A value head: one dot product per row (a GEMM with one output column wastes most
        // of its microkernel's width).
        for (row, v) in x.chunks_exact(k).zip(y.iter_mut()) {
            *v = dot(row, &layer.weight) + layer.bias[0];
        }
        act.apply(&mut y[..rows]);
        return;
    }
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
            gemm::Parallelism::None,
        );
    }
    // Bias and activation in one pass over the product (not a bias copy per row before
    // the GEMM: with narrow layers those small copies cost as much as the product).
    let rows_out = y[..rows * m].chunks_exact_mut(m);
    match act {
        // One fused pass for the common hidden activation.
        Activation::Relu => rows_out.for_each(|row| {
            for (v, b) in row.iter_mut().zip(&layer.bias) {
                let x = *v + b;
                *v = if x > 0.0 { x } else { 0.0 };
            }
        }),
        _ => rows_out.for_each(|row| {
            for (v, b) in row.iter_mut().zip(&layer.bias) {
                *v += b;
            }
            act.apply(row);
        }),
    }
}

/// Σ a·b in 16 independent lanes (a strict left-to-right sum would not vectorise).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            lanes[i] += x[i] * y[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}
