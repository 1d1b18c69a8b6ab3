//! Weights export: a trained burn [`Mlp`] member → a host [`FlatMlp`] the planner evaluates.
//!
//! The agents normalise their inputs on the host before the network sees them
//! (x̂ = (x − m) / s per feature). The export folds that affine map into the first layer so
//! the planner feeds raw goal-space values: with y = x̂·W + b,
//!   y = x·W' + b',  W'_ij = W_ij / s_i,  b'_j = b_j − Σ_i (m_i / s_i)·W_ij.
//! One fewer pass over every candidate row, and the same weights serve the WGSL backend.

use super::mlp::{Activation, Dense, FlatMlp};
use crate::error::{Error, Result};
use crate::nn::mlp::{Activation as NetActivation, Mlp};

fn export_err(message: String) -> Error {
    Error::Planner { message }
}

/// Per-feature input statistics to fold into the first layer (`mean`, `std` of equal length).
#[derive(Debug, Clone, Copy)]
pub struct InputAffine<'a> {
    pub mean: &'a [f32],
    pub std: &'a [f32],
}

/// `net`'s member 0 with its outputs cut to the first `keep` (a mean head without its
/// log-std head) and `output` applied to them.
pub fn export_head(
    net: &Mlp,
    input: Option<InputAffine<'_>>,
    keep: usize,
    output: Activation,
) -> Result<FlatMlp> {
    let full = export_mlp(net, 0, input, output)?;
    let mut layers = full.layers;
    let last = layers.last_mut().expect("an MLP has a layer");
    if keep > last.outputs {
        return Err(export_err(format!(
            "keeping {keep} of {} outputs",
            last.outputs
        )));
    }
    *last = first_outputs(last, keep);
    FlatMlp::new(layers, full.hidden, full.output)
}

/// Member `member` of `net` as a [`FlatMlp`] whose last layer applies `output`.
/// `input`: the normaliser that the network's callers apply, folded into layer 0.
pub fn export_mlp(
    net: &Mlp,
    member: usize,
    input: Option<InputAffine<'_>>,
    output: Activation,
) -> Result<FlatMlp> {
    if !net.norms.is_empty() {
        return Err(export_err(
            "the network uses layer norm, which the planner's flat MLP does not implement; \
             train it with layer_norm = false"
                .into(),
        ));
    }
    let hidden = match net.activation {
        NetActivation::Relu => Activation::Relu,
        NetActivation::Tanh => Activation::Tanh,
        NetActivation::Gelu => {
            return Err(export_err(
                "the network uses GELU, which the planner's flat MLP does not implement; \
                 train it with activation = \"relu\" or \"tanh\""
                    .into(),
            ));
        }
    };
    if member >= net.ensemble {
        return Err(export_err(format!(
            "member {member} of an ensemble of {}",
            net.ensemble
        )));
    }
    let mut layers = Vec::with_capacity(net.layers.len());
    for layer in &net.layers {
        let [_, inputs, outputs] = layer.weight.dims();
        let w = layer
            .weight
            .val()
            .narrow(0, member, 1)
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| export_err(format!("reading a weight: {e:?}")))?;
        let b = layer
            .bias
            .val()
            .narrow(0, member, 1)
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| export_err(format!("reading a bias: {e:?}")))?;
        layers.push(Dense {
            inputs,
            outputs,
            weight: w,
            bias: b,
        });
    }
    if let Some(affine) = input {
        fold_input_affine(&mut layers[0], affine)?;
    }
    FlatMlp::new(layers, hidden, output)
}

/// Folds x̂ = (x − mean) / std into `layer` (see the module docs).
pub fn fold_input_affine(layer: &mut Dense, affine: InputAffine<'_>) -> Result<()> {
    let (k, m) = (layer.inputs, layer.outputs);
    if affine.mean.len() != k || affine.std.len() != k {
        return Err(export_err(format!(
            "input statistics for {}/{} features, the layer takes {k}",
            affine.mean.len(),
            affine.std.len()
        )));
    }
    for i in 0..k {
        let s = affine.std[i];
        if !(s.is_finite() && s > 0.0) || !affine.mean[i].is_finite() {
            return Err(export_err(format!(
                "input feature {i}: std {s} / mean {} cannot be folded",
                affine.mean[i]
            )));
        }
        let shift = affine.mean[i] / s;
        let row = &mut layer.weight[i * m..(i + 1) * m];
        for (j, w) in row.iter_mut().enumerate() {
            layer.bias[j] -= shift * *w;
            *w /= s;
        }
    }
    Ok(())
}

/// Columns `0..keep` of `layer` (its first `keep` outputs).
pub fn first_outputs(layer: &Dense, keep: usize) -> Dense {
    let m = layer.outputs;
    Dense {
        inputs: layer.inputs,
        outputs: keep,
        weight: layer
            .weight
            .chunks_exact(m)
            .flat_map(|row| &row[..keep])
            .copied()
            .collect(),
        bias: layer.bias[..keep].to_vec(),
    }
}

/// Folds y = ŷ·std + mean (denormalising the outputs) into `layer`:
/// W'_ij = W_ij·std_j, b'_j = b_j·std_j + mean_j.
pub fn fold_output_affine(layer: &mut Dense, mean: &[f32], std: &[f32]) -> Result<()> {
    let m = layer.outputs;
    if mean.len() != m || std.len() != m {
        return Err(export_err(format!(
            "output statistics for {}/{} features, the layer gives {m}",
            mean.len(),
            std.len()
        )));
    }
    if let Some(j) = (0..m).find(|&j| !(std[j].is_finite() && std[j] > 0.0 && mean[j].is_finite()))
    {
        return Err(export_err(format!(
            "output feature {j}: std {} / mean {} cannot be folded",
            std[j], mean[j]
        )));
    }
    for row in layer.weight.chunks_exact_mut(m) {
        for (w, s) in row.iter_mut().zip(std) {
            *w *= s;
        }
    }
    for ((b, s), mu) in layer.bias.iter_mut().zip(std).zip(mean) {
        *b = *b * s + mu;
    }
    Ok(())
}
