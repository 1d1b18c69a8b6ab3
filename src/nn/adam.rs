//! Adam (Kingma & Ba, ICLR 2015) with PyTorch's defaults (β = (0.9, 0.999), ε = 1e-8), as
//! CORL's agents use it:
//!
//! m ← β₁m + (1 − β₁)g,  v ← β₂v + (1 − β₂)g²,
//! θ ← θ − lr · (m / (1 − β₁ᵗ)) / (√v / √(1 − β₂ᵗ) + ε).
//!
//! Two implementations of that formula, with the same element arithmetic and the same saved
//! moments (`*.adam`), so a checkpoint continues on either device:
//! - On burn flex (the CPU backend) the update runs as one fused pass over host memory: a
//!   uniquely owned flex tensor converts to and from `TensorData` without copying, so each
//!   parameter is read and written once, where tensor ops make about a dozen elementwise
//!   passes and several allocations per parameter (at CORL shapes that was a large share of
//!   an update).
//! - On every other device (wgpu) it is tensor ops on the parameter's device, where the
//!   fusion backend turns them into a few kernels; the moments stay there between steps and
//!   are read back only when a checkpoint saves them. burn's own Adam would do the same
//!   arithmetic, but burn 0.22 loads optimizer records onto `Device::default()`, so its state
//!   cannot be restored onto a chosen GPU: a resumed run would restart its moments.

use super::members::PerMember;
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use std::borrow::Cow;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};

pub const BETA_1: f32 = 0.9;
pub const BETA_2: f32 = 0.999;
pub const EPSILON: f32 = 1e-8;

/// Adam over one module's parameters.
pub enum Adam {
    /// Fused host loop (flex).
    Host(HashMap<ParamId, Moments>),
    /// Tensor ops on `device` (any other device), moments kept there.
    Tensors {
        device: Device,
        state: HashMap<ParamId, DeviceMoments>,
    },
    /// burn's tensor-op Adam (the reference for tests; its state is not saved).
    Burn(Box<ModuleOptimizer>),
}

/// First and second moments of one parameter, and its step count.
#[derive(Clone)]
pub struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

/// [`Moments`] on a device, flattened.
pub struct DeviceMoments {
    m: Tensor<1>,
    v: Tensor<1>,
    t: i32,
}

impl Adam {
    /// The fused host path when `device` is flex, else tensor ops on `device`.
    pub fn new(device: &Device) -> Self {
        if device.clone().without_autodiff() == Device::flex() {
            Self::Host(HashMap::new())
        } else {
            Self::on_device(device)
        }
    }

    /// The tensor-op path on `device`, whatever it is (on flex: what tests compare the fused
    /// loop with).
    pub fn on_device(device: &Device) -> Self {
        Self::Tensors {
            device: device.clone().without_autodiff(),
            state: HashMap::new(),
        }
    }

    /// burn's tensor-op Adam regardless of device (the reference for tests).
    pub fn burn() -> Self {
        Self::Burn(Box::new(
            AdamConfig::new()
                .with_beta_1(BETA_1)
                .with_beta_2(BETA_2)
                .with_epsilon(EPSILON)
                .init(),
        ))
    }

    pub fn is_fused(&self) -> bool {
        matches!(self, Self::Host(_))
    }

    /// Whether [`Adam::save_moments`] writes this optimizer's state (all but burn's Adam).
    pub fn saves_moments(&self) -> bool {
        !matches!(self, Self::Burn(_))
    }

    /// One step on every parameter of `module` that has a gradient in `grads`, at learning
    /// rate `lr`: one for all, or one per member of a batched module (chunk e of every
    /// flattened parameter is member e's, `nn::members`), which then steps exactly as each
    /// member would alone.
    pub fn step<M: Module>(
        &mut self,
        lr: impl Into<PerMember>,
        module: M,
        mut grads: GradientsParams,
    ) -> M {
        let lr: Vec<f32> = match lr.into() {
            PerMember::All(lr) => vec![lr as f32],
            PerMember::Each(lrs) => lrs.iter().map(|&lr| lr as f32).collect(),
        };
        match self {
            Self::Burn(optim) => {
                assert!(
                    lr.len() == 1,
                    "burn's Adam (the tests' reference) takes one learning rate for all members"
                );
                optim.step(f64::from(lr[0]), module, grads)
            }
            Self::Host(state) => module.map(&mut HostStep {
                grads: &mut grads,
                state,
                lr: &lr,
            }),
            Self::Tensors { state, .. } => module.map(&mut DeviceStep {
                grads: &mut grads,
                state,
                lr: &lr,
            }),
        }
    }

    /// Every parameter's moments in host memory (read back from the device for
    /// [`Adam::Tensors`]); `None` for burn's Adam, which keeps them to itself.
    fn host_moments(&self) -> crate::Result<Option<Cow<'_, HashMap<ParamId, Moments>>>> {
        let state = match self {
            Self::Host(state) => return Ok(Some(Cow::Borrowed(state))),
            Self::Burn(_) => return Ok(None),
            Self::Tensors { state, .. } => state,
        };
        let host = |t: &Tensor<1>| {
            t.clone()
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| crate::Error::Readback {
                    what: "Adam moments",
                    message: format!("{e:?}"),
                })
        };
        let mut out = HashMap::with_capacity(state.len());
        for (id, s) in state {
            let (m, v) = (host(&s.m)?, host(&s.v)?);
            out.insert(*id, Moments { m, v, t: s.t });
        }
        Ok(Some(Cow::Owned(out)))
    }

    /// Replaces every parameter's moments (uploaded for [`Adam::Tensors`]); `false` for
    /// burn's Adam, which cannot take them.
    fn set_host_moments(&mut self, moments: HashMap<ParamId, Moments>) -> bool {
        match self {
            Self::Host(state) => *state = moments,
            Self::Tensors { device, state } => {
                *state = moments
                    .into_iter()
                    .map(|(id, s)| {
                        let n = s.m.len();
                        let upload =
                            |x: Vec<f32>| Tensor::from_data(TensorData::new(x, [n]), &*device);
                        let moments = DeviceMoments {
                            m: upload(s.m),
                            v: upload(s.v),
                            t: s.t,
                        };
                        (id, moments)
                    })
                    .collect()
            }
            Self::Burn(_) => return false,
        }
        true
    }
}

/// Adam's bias corrections at step `t` folded into (lr / (1 − β₁ᵗ), 1 / √(1 − β₂ᵗ)).
fn bias_corrections(lr: f32, t: i32) -> (f32, f32) {
    (
        lr / (1.0 - BETA_1.powi(t)),
        1.0 / (1.0 - BETA_2.powi(t)).sqrt(),
    )
}

/// The length of each of `members` equal chunks of a parameter of `n` elements.
fn member_chunk(n: usize, members: usize) -> usize {
    assert!(
        n.is_multiple_of(members),
        "Adam: a parameter of {n} elements does not split into {members} members"
    );
    n / members
}

/// An updated parameter value back as a parameter: autodiff and trainable as it was.
fn updated_param<const D: usize>(
    id: ParamId,
    value: Tensor<D>,
    like: (bool, bool),
    mapper: burn::module::ParamMapper<Tensor<D>>,
) -> Param<Tensor<D>> {
    let (autodiff, require_grad) = like;
    let mut value = if autodiff { value.autodiff() } else { value };
    if require_grad {
        value = value.require_grad();
    }
    Param::from_mapped_value(id, value, mapper)
}

struct HostStep<'a> {
    grads: &'a mut GradientsParams,
    state: &'a mut HashMap<ParamId, Moments>,
    /// One rate, or one per member chunk.
    lr: &'a [f32],
}

impl ModuleMapper for HostStep<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(grad) = self.grads.remove::<D>(param.id) else {
            return param;
        };
        let (id, tensor, mapper) = param.consume();
        let (autodiff, require_grad) = (tensor.is_autodiff(), tensor.is_require_grad());
        let inner = tensor.without_autodiff();
        let device = inner.device();
        // Zero-copy when the parameter buffer is uniquely owned (agents move their networks
        // through updates for exactly this reason); a copy otherwise.
        let mut data = inner.into_data().convert::<f32>();
        let grad = grad.without_autodiff().into_data().convert::<f32>();
        let g = grad.as_slice::<f32>().expect("Adam: f32 gradient");
        let p = data.as_mut_slice::<f32>().expect("Adam: f32 parameter");
        let s = self.state.entry(id).or_insert_with(|| Moments {
            m: vec![0.0; p.len()],
            v: vec![0.0; p.len()],
            t: 0,
        });
        s.t += 1;
        let chunk = member_chunk(p.len(), self.lr.len());
        for (e, &lr) in self.lr.iter().enumerate() {
            let (step_size, inv_bc2_sqrt) = bias_corrections(lr, s.t);
            let r = e * chunk..(e + 1) * chunk;
            adam_update(
                &mut p[r.clone()],
                &g[r.clone()],
                &mut s.m[r.clone()],
                &mut s.v[r],
                step_size,
                inv_bc2_sqrt,
            );
        }
        let updated = Tensor::<D>::from_data(data, &device);
        updated_param(id, updated, (autodiff, require_grad), mapper)
    }
}

struct DeviceStep<'a> {
    grads: &'a mut GradientsParams,
    state: &'a mut HashMap<ParamId, DeviceMoments>,
    /// One rate, or one per member chunk.
    lr: &'a [f32],
}

impl ModuleMapper for DeviceStep<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(grad) = self.grads.remove::<D>(param.id) else {
            return param;
        };
        let (id, tensor, mapper) = param.consume();
        let like = (tensor.is_autodiff(), tensor.is_require_grad());
        let p = tensor.without_autodiff();
        let shape = p.shape();
        let n = shape.num_elements();
        let (p, g) = (p.reshape([n]), grad.without_autodiff().reshape([n]));
        // Taken out of the map so that each moment tensor is uniquely owned and its update
        // can run in place.
        let mut s = self.state.remove(&id).unwrap_or_else(|| DeviceMoments {
            m: Tensor::zeros([n], &p.device()),
            v: Tensor::zeros([n], &p.device()),
            t: 0,
        });
        s.t += 1;
        member_chunk(n, self.lr.len());
        let corrections: Vec<(f32, f32)> = self
            .lr
            .iter()
            .map(|&lr| bias_corrections(lr, s.t))
            .collect();
        let inv_bc2_sqrt = corrections[0].1;
        let step_size = match corrections.as_slice() {
            [(step, _)] => PerMember::All(f64::from(*step)),
            each => PerMember::Each(each.iter().map(|(step, _)| f64::from(*step)).collect()),
        };
        // The host loop's arithmetic, op for op (so flex gives the same bits): m·β₁ +
        // g·(1 − β₁); v·β₂ + (g·(1 − β₂))·g; p − (m·step) / (√v·c₂ + ε).
        s.m =
            s.m.mul_scalar(BETA_1)
                .add(g.clone().mul_scalar(1.0 - BETA_1));
        s.v =
            s.v.mul_scalar(BETA_2)
                .add(g.clone().mul_scalar(1.0 - BETA_2).mul(g));
        let denom =
            s.v.clone()
                .sqrt()
                .mul_scalar(inv_bc2_sqrt)
                .add_scalar(EPSILON);
        let p = p.sub(step_size.mul_chunks(s.m.clone()).div(denom));
        self.state.insert(id, s);
        updated_param(id, p.reshape(shape), like, mapper)
    }
}

/// The benchmarks' baseline switch: when set, [`adam_update`] runs the portable loop on one
/// thread, as before it picked vector widths and threads (`benches/online_train.rs` times
/// both in one run). Off unless a bench turns it on.
static PORTABLE_ONLY: AtomicBool = AtomicBool::new(false);

/// Sets the baseline switch above.
pub fn use_portable_adam(on: bool) {
    PORTABLE_ONLY.store(on, Ordering::Relaxed);
}

/// One Adam step over a parameter's elements in place: m, v and p as in the module docs, with
/// the bias corrections folded into `step_size` = lr / (1 − β₁ᵗ) and `inv_bc2_sqrt` =
/// 1 / √(1 − β₂ᵗ). Every element's arithmetic is the same on every path (no FMA contraction,
/// so the results are bit-identical); what differs is the vector width and the threads:
/// - AVX-512 where the CPU has it (picked at run time: the default x86-64 target compiles
///   the loop to 4-lane SSE; `perf` put this loop at about a fifth of a HIRO run's time);
/// - tensors of 64k elements or more in chunks on the rayon pool (its workers are awake
///   during an update; timed alone, with them asleep, the chunking costs more than it gains).
pub fn adam_update(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    step_size: f32,
    inv_bc2_sqrt: f32,
) {
    use rayon::prelude::*;
    const CHUNK: usize = 32 * 1024;
    assert!(
        g.len() == p.len() && m.len() == p.len() && v.len() == p.len(),
        "Adam: parameter, gradient and moment sizes differ"
    );
    let k = (step_size, inv_bc2_sqrt);
    if PORTABLE_ONLY.load(Ordering::Relaxed) {
        return adam_update_portable(p, g, m, v, step_size, inv_bc2_sqrt);
    }
    if p.len() < 2 * CHUNK {
        return widest((p, g, m, v), k);
    }
    p.par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK))
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .for_each(|(((p, g), m), v)| widest((p, g, m, v), k));
}

/// A parameter's (p, g, m, v) slices, and the step's (step size, 1 / √(1 − β₂ᵗ)).
type Slices<'a> = (&'a mut [f32], &'a [f32], &'a mut [f32], &'a mut [f32]);

/// [`adam_update_portable`] compiled for the widest vectors this CPU has.
fn widest(s: Slices<'_>, k: (f32, f32)) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (just checked), all that this function requires.
        return unsafe { avx512(s, k) };
    }
    adam_update_portable(s.0, s.1, s.2, s.3, k.0, k.1)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn avx512(s: Slices<'_>, k: (f32, f32)) {
    adam_update_portable(s.0, s.1, s.2, s.3, k.0, k.1)
}

/// The element loop, for the target the caller is compiled for.
#[inline(always)]
pub fn adam_update_portable(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    step_size: f32,
    inv_bc2_sqrt: f32,
) {
    for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = BETA_1 * *m + (1.0 - BETA_1) * g;
        *v = BETA_2 * *v + (1.0 - BETA_2) * g * g;
        *p -= step_size * *m / (v.sqrt() * inv_bc2_sqrt + EPSILON);
    }
}

/// Parameter ids of a module in traversal order (stable across a checkpoint round trip,
/// unlike the ids themselves).
struct ParamOrder(Vec<ParamId>);

impl burn::module::ModuleVisitor for ParamOrder {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.id);
    }
}

const MOMENTS_MAGIC: &[u8; 8] = b"SGADAM1\0";

impl Adam {
    /// Writes the moments of `module`'s parameters (in traversal order) to `path`, the same
    /// file from either path. burn's Adam (tests only) has no exported state: nothing is
    /// written and `false` is returned.
    pub fn save_moments<M: Module>(
        &self,
        module: &M,
        path: &std::path::Path,
    ) -> crate::Result<bool> {
        let Some(state) = self.host_moments()? else {
            return Ok(false);
        };
        let order = param_order(module);
        let mut out = Vec::with_capacity(16);
        out.extend_from_slice(MOMENTS_MAGIC);
        out.extend_from_slice(&(order.len() as u64).to_le_bytes());
        for id in &order {
            match state.get(id) {
                None => out.push(0),
                Some(s) => {
                    out.push(1);
                    out.extend_from_slice(&s.t.to_le_bytes());
                    out.extend_from_slice(&(s.m.len() as u64).to_le_bytes());
                    out.extend_from_slice(bytemuck::cast_slice(&s.m));
                    out.extend_from_slice(bytemuck::cast_slice(&s.v));
                }
            }
        }
        std::fs::write(path, out).map_err(|source| crate::Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(true)
    }

    /// Restores moments written by [`Adam::save_moments`] for the same module layout. A
    /// missing file leaves fresh moments (`Ok(false)`); so does burn's Adam.
    pub fn load_moments<M: Module>(
        &mut self,
        module: &M,
        path: &std::path::Path,
    ) -> crate::Result<bool> {
        if !self.saves_moments() || !path.exists() {
            return Ok(false);
        }
        let bytes = std::fs::read(path).map_err(|source| crate::Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |message: &str| crate::Error::Checkpoint {
            path: path.to_path_buf(),
            key: "adam".into(),
            message: message.to_string(),
        };
        let order = param_order(module);
        let mut at = 0usize;
        let mut take = |n: usize| -> crate::Result<&[u8]> {
            let s = bytes
                .get(at..at + n)
                .ok_or_else(|| bad("file is truncated"))?;
            at += n;
            Ok(s)
        };
        if take(8)? != MOMENTS_MAGIC {
            return Err(bad("not an Adam moments file"));
        }
        let count = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes")) as usize;
        if count != order.len() {
            return Err(bad(&format!(
                "{count} parameters saved, the network has {}",
                order.len()
            )));
        }
        let floats = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect()
        };
        let mut restored = HashMap::new();
        for id in order {
            if take(1)?[0] == 0 {
                continue;
            }
            let t = i32::from_le_bytes(take(4)?.try_into().expect("4 bytes"));
            let len = u64::from_le_bytes(take(8)?.try_into().expect("8 bytes")) as usize;
            let m = floats(take(len * 4)?);
            let v = floats(take(len * 4)?);
            restored.insert(id, Moments { m, v, t });
        }
        Ok(self.set_host_moments(restored))
    }
}

fn param_order<M: Module>(module: &M) -> Vec<ParamId> {
    let mut order = ParamOrder(Vec::new());
    module.visit(&mut order);
    order.0
}

impl Adam {
    /// The optimizer of a stacked module (`nn::members::stack`): each parameter's moments are
    /// the members' moments concatenated, so member e continues exactly as its own optimizer
    /// would have. burn's Adam (tests only) keeps no exported state: a fresh one.
    pub fn stack<M: Module>(
        parts: &[(&Adam, &M)],
        stacked: &M,
        device: &Device,
    ) -> crate::Result<Adam> {
        let mut out = Adam::new(device);
        let hosts = parts
            .iter()
            .map(|(adam, _)| adam.host_moments())
            .collect::<crate::Result<Vec<_>>>()?;
        let Some(hosts) = hosts.into_iter().collect::<Option<Vec<_>>>() else {
            return Ok(out);
        };
        let orders: Vec<Vec<ParamId>> = parts.iter().map(|(_, m)| param_order(*m)).collect();
        let mut state = HashMap::new();
        for (i, id) in param_order(stacked).into_iter().enumerate() {
            let moments: Vec<Option<&Moments>> = hosts
                .iter()
                .zip(&orders)
                .map(|(host, order)| host.get(&order[i]))
                .collect();
            // A parameter that no member has stepped yet stays fresh; members that stepped a
            // different number of times cannot share one step count.
            if moments.iter().all(Option::is_none) {
                continue;
            }
            let t = moments[0].map_or(-1, |m| m.t);
            assert!(
                moments.iter().all(|m| m.is_some_and(|m| m.t == t)),
                "Adam::stack: the members have taken different numbers of steps"
            );
            let (mut m, mut v) = (Vec::new(), Vec::new());
            for s in moments.into_iter().flatten() {
                m.extend_from_slice(&s.m);
                v.extend_from_slice(&s.v);
            }
            state.insert(id, Moments { m, v, t });
        }
        out.set_host_moments(state);
        Ok(out)
    }

    /// Member `index` of `count`'s share of a stacked module's moments, keyed by `member`'s
    /// parameters (the inverse of [`Adam::stack`]).
    pub fn member<S: Module, M: Module>(
        &self,
        stacked: &S,
        member: &M,
        index: usize,
        count: usize,
        device: &Device,
    ) -> crate::Result<Adam> {
        let mut out = Adam::new(device);
        let pairs = param_order(stacked).into_iter().zip(param_order(member));
        // On a device the member's share is a slice there: reading every member's moments
        // back to split off one would move E times the model per member saved.
        if let (Self::Tensors { state: from, .. }, Self::Tensors { state: to, .. }) =
            (self, &mut out)
        {
            for (sid, mid) in pairs {
                if let Some(s) = from.get(&sid) {
                    let n = s.m.dims()[0] / count;
                    let moments = DeviceMoments {
                        m: s.m.clone().narrow(0, index * n, n),
                        v: s.v.clone().narrow(0, index * n, n),
                        t: s.t,
                    };
                    to.insert(mid, moments);
                }
            }
            return Ok(out);
        }
        let Some(from) = self.host_moments()? else {
            return Ok(out);
        };
        let mut state = HashMap::new();
        for (sid, mid) in pairs {
            if let Some(s) = from.get(&sid) {
                let n = s.m.len() / count;
                let range = index * n..(index + 1) * n;
                let moments = Moments {
                    m: s.m[range.clone()].to_vec(),
                    v: s.v[range].to_vec(),
                    t: s.t,
                };
                state.insert(mid, moments);
            }
        }
        out.set_host_moments(state);
        Ok(out)
    }
}
