//! Target networks: independent copies and the Polyak (soft) update θ' ← (1 − τ)θ' + τθ.
//!
//! A target must be a separate copy. `module.clone().no_grad()` is not one in burn 0.22:
//! clones of a parameter share its lazy-initialisation state, so switching gradients off on a
//! clone that has not been initialised yet switches them off for the online network too.
//! [`target_copy`] instead builds every parameter afresh: a new `ParamId` (so an optimizer
//! never confuses the two), a value detached from any graph and moved off autodiff (the
//! target's forward passes then record nothing), and no gradient requirement.
//!
//! [`polyak_update`] pairs the parameters of the two modules by traversal order, which is
//! the same for two modules of the same type and shape, and asserts that each pair has the
//! same number of elements.

use super::members::PerMember;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;

struct FreshCopy;

impl ModuleMapper for FreshCopy {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let value = param
            .val()
            .detach()
            .without_autodiff()
            .set_require_grad(false);
        Param::initialized(ParamId::new(), value)
    }
}

/// An independent, gradient-free copy of `online` for use as a target network.
pub fn target_copy<M: Module>(online: &M) -> M {
    online.clone().map(&mut FreshCopy)
}

/// Every float parameter of a module, detached and flattened, in traversal order.
struct Flatten(Vec<Tensor<1>>);

/// The float parameters of `module`, detached, off autodiff and flattened, in traversal order.
pub(crate) fn flat_params<M: Module>(module: &M) -> Vec<Tensor<1>> {
    let mut flat = Flatten(Vec::new());
    module.visit(&mut flat);
    flat.0
}

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().detach().without_autodiff();
        let n = value.shape().num_elements();
        self.0.push(value.reshape([n]));
    }
}

struct Blend {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: PerMember,
    keep: PerMember,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self
            .online
            .next()
            .expect("polyak_update: online module has fewer parameters than the target");
        let (id, target, mapper) = param.consume();
        let shape = target.shape();
        assert_eq!(
            online.dims()[0],
            shape.num_elements(),
            "polyak_update: parameter shapes differ"
        );
        let n = shape.num_elements();
        let target = target.reshape([n]);
        let blended = self.keep.mul_chunks(target) + self.tau.mul_chunks(online);
        Param::from_mapped_value(id, blended.reshape(shape), mapper)
    }
}

/// θ' ← (1 − τ)θ' + τθ for every parameter; the target keeps its ids and stays gradient-free,
/// the online module is only read. `tau`: one rate, or one per member of a batched module
/// (chunk e of every flattened parameter is member e's, `nn::members`).
pub fn polyak_update<M: Module>(target: M, online: &M, tau: impl Into<PerMember>) -> M {
    let flat = flat_params(online);
    let count = flat.len();
    let tau = tau.into();
    let mut blend = Blend {
        online: flat.into_iter(),
        keep: tau.map(|tau| 1.0 - tau),
        tau,
    };
    let target = target.map(&mut blend);
    assert!(
        blend.online.next().is_none(),
        "polyak_update: online module has more parameters than the target ({count})"
    );
    target
}
