//! Stacking E single networks into one network with an ensemble axis, and taking member e
//! back out: what batched multi-seed training (`agents::batched`) is built on.
//!
//! Every parameter of an ensemble network carries the members along its first axis (`mlp.rs`:
//! `[E, in, out]` weights, `[E, 1, out]` biases; a policy's free log-std is `[E·act]`), so
//! member e of a module is chunk e of every flattened parameter, and stacking is the
//! concatenation of the members' flattened parameters. Parameters pair up by traversal order,
//! which is the same for modules of the same type; the shapes come from a *template*: a
//! module of the wanted type and size (freshly built, its values are replaced), so fields that
//! are not parameters (an MLP's `ensemble`, a policy's widths) are right by construction.
//!
//! Built this way, member e of a stack of agents initialised from seeds s_0 … s_{E−1} is
//! exactly the network the single agent with seed s_e starts from.

use super::polyak::flat_params;
use burn::module::{Module, ModuleMapper, Param};
use burn::tensor::Tensor;

/// Replaces every parameter value (traversal order) with the next flattened tensor, keeping
/// the template's ids, autodiff and gradient settings.
struct Assign {
    values: std::vec::IntoIter<Tensor<1>>,
    what: &'static str,
}

impl ModuleMapper for Assign {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let value = self
            .values
            .next()
            .unwrap_or_else(|| panic!("{}: the template has more parameters", self.what));
        let (id, template, mapper) = param.consume();
        let shape = template.shape();
        assert_eq!(
            value.dims()[0],
            shape.num_elements(),
            "{}: a parameter of {} elements does not fit the template's {:?}",
            self.what,
            value.dims()[0],
            shape
        );
        let mut value: Tensor<D> = value.reshape(shape);
        if template.is_autodiff() {
            value = value.autodiff();
        }
        if template.is_require_grad() {
            value = value.require_grad();
        }
        Param::from_mapped_value(id, value, mapper)
    }
}

fn assign<M: Module>(template: M, values: Vec<Tensor<1>>, what: &'static str) -> M {
    let mut assign = Assign {
        values: values.into_iter(),
        what,
    };
    let out = template.map(&mut assign);
    assert!(
        assign.values.next().is_none(),
        "{what}: the template has fewer parameters"
    );
    out
}

/// `members` concatenated along every parameter's first axis, in the shapes of `template`
/// (a module built for `members.len()` times each member's ensemble size).
pub fn stack<M: Module>(template: M, members: &[&M]) -> M {
    assert!(!members.is_empty(), "stack: no members");
    let flats: Vec<Vec<Tensor<1>>> = members.iter().map(|m| flat_params(*m)).collect();
    let count = flats[0].len();
    assert!(
        flats.iter().all(|f| f.len() == count),
        "stack: the members have different parameter counts"
    );
    let values = (0..count)
        .map(|i| Tensor::cat(flats.iter().map(|f| f[i].clone()).collect(), 0))
        .collect();
    assign(template, values, "stack")
}

/// Member `index` of a stack of `count` members, in the shapes of `template` (a module built
/// for one member).
pub fn member<M: Module>(stacked: &M, template: M, index: usize, count: usize) -> M {
    assert!(
        index < count,
        "member: member {index} of a stack of {count}"
    );
    let values = flat_params(stacked)
        .into_iter()
        .map(|p| {
            let n = p.dims()[0];
            assert_eq!(
                n % count,
                0,
                "member: a parameter of {n} elements in {count} members"
            );
            p.narrow(0, index * (n / count), n / count)
        })
        .collect();
    assign(template, values, "member")
}

/// A hyperparameter of E batched members: one value for all of them (a plain scalar op, so
/// a batch of identical members computes exactly what one member does) or one per member
/// (member e's value applied to its chunk of the member axis).
#[derive(Clone, Debug, PartialEq)]
pub enum PerMember {
    All(f64),
    Each(Vec<f64>),
}

impl From<f64> for PerMember {
    fn from(value: f64) -> Self {
        Self::All(value)
    }
}

impl PerMember {
    /// `value` of every member's config: [`PerMember::All`] when they agree.
    pub fn of<C>(configs: &[C], value: impl Fn(&C) -> f64) -> Self {
        let values: Vec<f64> = configs.iter().map(value).collect();
        match values.first() {
            Some(&first) if values.iter().all(|v| v.to_bits() == first.to_bits()) => {
                Self::All(first)
            }
            _ => Self::Each(values),
        }
    }

    /// Member `e`'s value.
    pub fn get(&self, e: usize) -> f64 {
        match self {
            Self::All(v) => *v,
            Self::Each(values) => values[e],
        }
    }

    /// `f` of every member's value.
    pub fn map(&self, f: impl Fn(f64) -> f64) -> Self {
        match self {
            Self::All(v) => Self::All(f(*v)),
            Self::Each(values) => Self::Each(values.iter().map(|&v| f(v)).collect()),
        }
    }

    /// The values as an `[E, 1, …, 1]` column that broadcasts along `like`'s member axis
    /// (its first): each value rounded to f32 as a scalar op rounds it.
    fn column<const D: usize>(values: &[f64], like: &Tensor<D>) -> Tensor<D> {
        let e = like.dims()[0];
        assert_eq!(
            values.len(),
            e,
            "PerMember: {} values for a member axis of {e}",
            values.len()
        );
        let mut shape = [1; D];
        shape[0] = e;
        let values: Vec<f32> = values.iter().map(|&v| v as f32).collect();
        Tensor::from_data(burn::tensor::TensorData::new(values, shape), &like.device())
    }

    /// `scalar(t, value)` for one value, else `column(t, the values' column)`.
    fn elementwise<const D: usize>(
        &self,
        t: Tensor<D>,
        scalar: impl FnOnce(Tensor<D>, f64) -> Tensor<D>,
        column: impl FnOnce(Tensor<D>, Tensor<D>) -> Tensor<D>,
    ) -> Tensor<D> {
        match self {
            Self::All(v) => scalar(t, *v),
            Self::Each(values) => {
                let values = Self::column(values, &t);
                column(t, values)
            }
        }
    }

    /// `t · value`, member e's rows (index e of the first axis) by member e's value.
    pub fn mul<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        self.elementwise(t, |t, v| t.mul_scalar(v), Tensor::mul)
    }

    /// `t / value`, member e's rows by member e's value.
    pub fn div<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        self.elementwise(t, |t, v| t.div_scalar(v), Tensor::div)
    }

    /// `t + value`, member e's rows by member e's value.
    pub fn add<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        self.elementwise(t, |t, v| t.add_scalar(v), Tensor::add)
    }

    /// `t − value`, member e's rows by member e's value.
    pub fn sub<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        self.elementwise(t, |t, v| t.sub_scalar(v), Tensor::sub)
    }

    /// `t.clamp_min(value)`, member e's rows by member e's value; −∞ bounds nothing (one −∞
    /// for all leaves `t` as it is). Per member it is burn's own `clamp_min` with a tensor
    /// bound (the bound where `t` lies below it, `t` elsewhere, gradient included).
    pub fn clamp_min<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        if *self == Self::All(f64::NEG_INFINITY) {
            return t;
        }
        self.elementwise(
            t,
            |t, v| t.clamp_min(v),
            |t, bound| {
                let bound = bound.expand(t.shape());
                let below = t.clone().lower(bound.clone());
                t.mask_where(below, bound)
            },
        )
    }

    /// `t.clamp_max(value)`, member e's rows by member e's value; +∞ bounds nothing (see
    /// [`PerMember::clamp_min`]).
    pub fn clamp_max<const D: usize>(&self, t: Tensor<D>) -> Tensor<D> {
        if *self == Self::All(f64::INFINITY) {
            return t;
        }
        self.elementwise(
            t,
            |t, v| t.clamp_max(v),
            |t, bound| {
                let bound = bound.expand(t.shape());
                let above = t.clone().greater(bound.clone());
                t.mask_where(above, bound)
            },
        )
    }

    /// Each member's value `k` times in a row: the values for a tensor whose first axis
    /// holds `k` consecutive entries per member (a batched twin critic's 2E heads).
    pub fn repeat_each(&self, k: usize) -> Self {
        match self {
            Self::All(v) => Self::All(*v),
            Self::Each(values) => Self::Each(
                values
                    .iter()
                    .flat_map(|&v| std::iter::repeat_n(v, k))
                    .collect(),
            ),
        }
    }

    /// [`PerMember::mul`] on a flattened parameter whose chunk e (of E equal chunks) is member
    /// e's, as every ensemble parameter is laid out (module docs).
    pub fn mul_chunks(&self, flat: Tensor<1>) -> Tensor<1> {
        match self {
            Self::All(v) => flat.mul_scalar(*v),
            Self::Each(values) => {
                let (e, n) = (values.len(), flat.dims()[0]);
                assert_eq!(n % e, 0, "PerMember: {n} elements in {e} members");
                self.mul(flat.reshape([e, n / e])).reshape([n])
            }
        }
    }
}
