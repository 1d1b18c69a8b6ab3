//! Every float parameter of a network with its path, shape and values: what a reference
//! implementation needs to run the very same networks (`tools/reference_losses.py`), and a
//! readable dump of an agent's weights.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// One parameter: `name` is its path from the agent's field (`critic.layers.0.weight`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NamedParam {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

struct Collect {
    path: Vec<String>,
    out: Vec<NamedParam>,
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let values = value.clone().try_into_vec_as::<f32>().unwrap_or_default();
        self.out.push(NamedParam {
            name: self.path.join("."),
            shape: value.dims().to_vec(),
            values,
        });
    }
}

/// The float parameters of `module` in traversal order, named `prefix.path.to.param`.
pub fn named_params<M: Module>(prefix: &str, module: &M) -> Vec<NamedParam> {
    let mut visitor = Collect {
        path: vec![prefix.to_string()],
        out: Vec::new(),
    };
    module.visit(&mut visitor);
    visitor.out
}
