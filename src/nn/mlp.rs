//! Multi-layer perceptrons, optionally as an ensemble of independent members evaluated in one
//! batched matrix product.
//!
//! Every layer stores its weight as `[E, in, out]` and its bias as `[E, 1, out]`, E being the
//! number of members (1 for an ordinary network, 2 for a twin critic). Input `[1 or E, B, in]`
//! goes through `x.matmul(W) + b` per layer, so a twin Q is one batched product per layer
//! instead of two networks: half the kernel launches, autodiff nodes and optimizer tensors.
//! Hidden layers are `Linear → [LayerNorm] → activation`; the output layer is linear.
//!
//! Initialisation follows PyTorch's `nn.Linear` default (what CORL's reference agents use):
//! weight and bias ~ U(−1/√in, 1/√in), drawn from a host RNG so a seed gives the same network
//! on every backend and regardless of what other threads do with burn's global RNG.
//! [`Mlp::with_init`] draws the hidden and output layers by other schemes ([`MlpInit`], e.g.
//! CORL's orthogonal init of CQL's critics).

use super::init::{LayerInit, MlpInit};
use burn::module::{Module, Param};
use burn::tensor::activation;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Hidden-layer nonlinearity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    Relu,
    Tanh,
    Gelu,
}

impl Activation {
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::Relu => activation::relu(x),
            Self::Tanh => activation::tanh(x),
            Self::Gelu => activation::gelu(x),
        }
    }
}

/// Shape of an MLP's hidden part. The input and output widths come from the network using it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    /// Hidden widths, input side first (CORL: `[256, 256]`).
    pub hidden: Vec<usize>,
    pub activation: Activation,
    /// LayerNorm after each hidden linear layer, before the activation.
    pub layer_norm: bool,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            activation: Activation::Relu,
            layer_norm: false,
        }
    }
}

impl MlpConfig {
    pub fn new(hidden: &[usize]) -> Self {
        Self {
            hidden: hidden.to_vec(),
            ..Self::default()
        }
    }

    /// Errors for an unusable shape (a zero width).
    pub fn check(&self, agent: &'static str, key: &'static str) -> crate::Result<()> {
        if self.hidden.contains(&0) {
            return Err(crate::Error::AgentConfig {
                agent,
                key,
                value: format!("{:?}", self.hidden),
                message: "hidden widths must be positive".into(),
            });
        }
        Ok(())
    }
}

/// Which members of an ensemble a forward pass runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Members {
    /// Every member: `[E, B, ·]` out.
    All,
    /// Member e alone: `[1, B, ·]` out.
    One(usize),
    /// The first member of every group of k consecutive ones (members 0, k, 2k, …):
    /// `[E / k, B, ·]` out. The first head of each member's twin critic in a batched agent.
    FirstOf(usize),
}

impl Members {
    /// The chosen members' rows of a per-member parameter `[E, ·, ·]`.
    fn pick(self, p: Tensor<3>) -> Tensor<3> {
        match self {
            Self::All => p,
            Self::One(e) => p.narrow(0, e, 1),
            Self::FirstOf(k) => {
                let [e, r, c] = p.dims();
                p.reshape([e / k, k, r, c])
                    .narrow(1, 0, 1)
                    .reshape([e / k, r, c])
            }
        }
    }
}

/// One linear layer of an ensemble: `y[e] = x[e] · W[e] + b[e]`.
#[derive(Module, Debug)]
pub struct Dense {
    /// `[E, in, out]`.
    pub weight: Param<Tensor<3>>,
    /// `[E, 1, out]`.
    pub bias: Param<Tensor<3>>,
}

/// How parameters enter a forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Params {
    /// As trainable leaves (gradients reach them).
    Train,
    /// Detached: gradients still flow to the input, but no weight gradient is computed. Used
    /// where a loss backpropagates through a network it does not update (TD3+BC's actor loss
    /// through Q1), which saves one matrix product per layer in the backward pass.
    Frozen,
}

impl Dense {
    fn new(
        ensemble: usize,
        d_in: usize,
        d_out: usize,
        init: LayerInit,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        // Draw member by member (weight then bias) so member e of an ensemble is the network a
        // single-member MLP with the same RNG state would be.
        let mut w = Vec::with_capacity(ensemble * d_in * d_out);
        let mut b = Vec::with_capacity(ensemble * d_out);
        for _ in 0..ensemble {
            let (we, be) = init.draw(d_in, d_out, rng);
            w.extend(we);
            b.extend(be);
        }
        Self {
            weight: Param::from_data(TensorData::new(w, [ensemble, d_in, d_out]), device),
            bias: Param::from_data(TensorData::new(b, [ensemble, 1, d_out]), device),
        }
    }

    fn forward(&self, x: Tensor<3>, members: Members, params: Params) -> Tensor<3> {
        let (mut w, mut b) = (
            members.pick(self.weight.val()),
            members.pick(self.bias.val()),
        );
        if params == Params::Frozen {
            w = w.detach();
            b = b.detach();
        }
        x.matmul(w) + b
    }
}

/// LayerNorm over the feature axis with a per-member scale and shift.
#[derive(Module, Debug)]
pub struct EnsembleLayerNorm {
    /// `[E, 1, width]`, initialised to 1.
    pub gamma: Param<Tensor<3>>,
    /// `[E, 1, width]`, initialised to 0.
    pub beta: Param<Tensor<3>>,
}

impl EnsembleLayerNorm {
    const EPS: f64 = 1e-5;

    fn new(ensemble: usize, width: usize, device: &Device) -> Self {
        Self {
            gamma: Param::from_data(
                TensorData::new(vec![1.0f32; ensemble * width], [ensemble, 1, width]),
                device,
            ),
            beta: Param::from_data(
                TensorData::new(vec![0.0f32; ensemble * width], [ensemble, 1, width]),
                device,
            ),
        }
    }

    fn forward(&self, x: Tensor<3>, members: Members, params: Params) -> Tensor<3> {
        let (mut g, mut b) = (
            members.pick(self.gamma.val()),
            members.pick(self.beta.val()),
        );
        if params == Params::Frozen {
            g = g.detach();
            b = b.detach();
        }
        let mean = x.clone().mean_dim(2);
        let centred = x - mean;
        let var = centred.clone().square().mean_dim(2);
        centred / (var + Self::EPS).sqrt() * g + b
    }
}

/// An ensemble of E identically shaped MLPs.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Dense>,
    /// One per hidden layer when layer norm is on, else empty.
    pub norms: Vec<EnsembleLayerNorm>,
    #[module(skip)]
    pub activation: Activation,
    pub ensemble: usize,
    pub d_in: usize,
    pub d_out: usize,
}

impl Mlp {
    /// `ensemble` members mapping `d_in` features to `d_out`, initialised as PyTorch's
    /// `nn.Linear` ([`MlpInit::default`]).
    pub fn new(
        d_in: usize,
        d_out: usize,
        config: &MlpConfig,
        ensemble: usize,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::with_init(
            d_in,
            d_out,
            config,
            ensemble,
            MlpInit::default(),
            device,
            rng,
        )
    }

    /// [`Mlp::new`] with each layer drawn by `init` (hidden layers, then the output layer;
    /// see `init.rs`).
    pub fn with_init(
        d_in: usize,
        d_out: usize,
        config: &MlpConfig,
        ensemble: usize,
        init: MlpInit,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        assert!(
            ensemble >= 1 && d_in >= 1 && d_out >= 1,
            "Mlp::new: zero-sized network"
        );
        let mut widths = vec![d_in];
        widths.extend(&config.hidden);
        widths.push(d_out);
        let last = widths.len() - 2;
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let layer = if i == last { init.last } else { init.hidden };
                Dense::new(ensemble, w[0], w[1], layer, device, rng)
            })
            .collect();
        let norms = if config.layer_norm {
            config
                .hidden
                .iter()
                .map(|&h| EnsembleLayerNorm::new(ensemble, h, device))
                .collect()
        } else {
            Vec::new()
        };
        Self {
            layers,
            norms,
            activation: config.activation,
            ensemble,
            d_in,
            d_out,
        }
    }

    /// `[1 or E, B, d_in]` → `[E, B, d_out]` (a leading 1 is broadcast to every member).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.run(x, Members::All, Params::Train)
    }

    /// Full control: a subset of the members ([`Members`]) and/or frozen parameters.
    pub fn forward_with(&self, x: Tensor<3>, members: Members, params: Params) -> Tensor<3> {
        match members {
            Members::All => {}
            Members::One(e) => assert!(
                e < self.ensemble,
                "Mlp: member {e} of an ensemble of {}",
                self.ensemble
            ),
            Members::FirstOf(k) => assert!(
                k > 0 && self.ensemble.is_multiple_of(k),
                "Mlp: groups of {k} in an ensemble of {}",
                self.ensemble
            ),
        }
        self.run(x, members, params)
    }

    /// `[B, d_in]` → `[B, d_out]` for a single-member network.
    pub fn forward2(&self, x: Tensor<2>) -> Tensor<2> {
        assert_eq!(
            self.ensemble, 1,
            "Mlp::forward2 is for single-member networks"
        );
        let [b, _] = x.dims();
        self.forward(x.unsqueeze::<3>()).reshape([b, self.d_out])
    }

    fn run(&self, mut x: Tensor<3>, members: Members, params: Params) -> Tensor<3> {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x, members, params);
            if i < last {
                if let Some(norm) = self.norms.get(i) {
                    x = norm.forward(x, members, params);
                }
                x = self.activation.apply(x);
            }
        }
        x
    }

    /// (fan-in, fan-out) of every linear layer, for FLOP counts.
    pub fn layer_shapes(&self) -> Vec<(usize, usize)> {
        self.layers
            .iter()
            .map(|l| {
                let [_, i, o] = l.weight.dims();
                (i, o)
            })
            .collect()
    }
}
