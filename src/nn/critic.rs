//! Critics: an ensemble of Q(s, g, a) networks (two members: the twin critic of TD3, IQL, CQL)
//! and a state value V(s, g).
//!
//! The ensemble is one [`Mlp`] with an ensemble axis, so both twin heads are evaluated by one
//! batched matrix product per layer rather than two networks (see `mlp.rs`).

use super::init::MlpInit;
use super::mlp::{Members, Mlp, MlpConfig, Params};
use super::net_input;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::Rng;

/// E independent Q(s, g, a) heads over the input `[obs | goal | act]`.
#[derive(Module, Debug)]
pub struct QEnsemble {
    pub net: Mlp,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
}

impl QEnsemble {
    pub fn new(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        let init = MlpInit::default();
        Self::with_init(
            members, obs_dim, goal_dim, act_dim, config, init, device, rng,
        )
    }

    /// [`QEnsemble::new`] with the layers drawn by `init` (CQL: CORL's orthogonal init).
    #[allow(clippy::too_many_arguments)]
    pub fn with_init(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        init: MlpInit,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        let d_in = obs_dim + goal_dim + act_dim;
        let net = Mlp::with_init(d_in, 1, config, members, init, device, rng);
        Self {
            net,
            obs_dim,
            goal_dim,
            act_dim,
        }
    }

    /// The twin critic.
    pub fn twin(
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::new(2, obs_dim, goal_dim, act_dim, config, device, rng)
    }

    pub fn members(&self) -> usize {
        self.net.ensemble
    }

    /// Every head: `[E, B]`.
    pub fn forward(&self, obs: Tensor<2>, goal: Option<Tensor<2>>, act: Tensor<2>) -> Tensor<2> {
        let [b, _] = obs.dims();
        let x = net_input(obs, goal, Some(act), self.goal_dim).unsqueeze::<3>();
        self.net.forward(x).reshape([self.members(), b])
    }

    /// The elementwise minimum over heads: `[B]` (the pessimistic target of TD3 and IQL).
    pub fn min(&self, obs: Tensor<2>, goal: Option<Tensor<2>>, act: Tensor<2>) -> Tensor<1> {
        self.forward(obs, goal, act).min_dim(0).squeeze_dim::<1>(0)
    }

    /// Per-member inputs `[G, B, ·]` for G groups of `members / G` consecutive heads (E
    /// batched agents' twin critics: G = E, two heads each): `[G, members / G, B]`.
    pub fn forward_groups(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
    ) -> Tensor<3> {
        self.forward_groups_with(obs, goal, act, Params::Train)
    }

    /// Heads per group when the heads are split into `groups` equal groups.
    fn heads_per_group(&self, groups: usize) -> usize {
        let heads = self.members() / groups;
        assert_eq!(
            heads * groups,
            self.members(),
            "QEnsemble: {groups} groups of {}",
            self.members()
        );
        heads
    }

    /// [`QEnsemble::forward_groups`] with trainable or frozen parameters.
    pub fn forward_groups_with(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
        params: Params,
    ) -> Tensor<3> {
        let [g, b, _] = obs.dims();
        let heads = self.heads_per_group(g);
        let x = net_input(obs, goal, Some(act), self.goal_dim);
        let d = x.dims()[2];
        // Each group's rows feed each of its heads: [G, B, d] → [G·heads, B, d].
        let x = x
            .unsqueeze_dim::<4>(1)
            .expand([g, heads, b, d])
            .reshape([g * heads, b, d]);
        self.net
            .forward_with(x, Members::All, params)
            .reshape([g, heads, b])
    }

    /// The first head of each group with frozen weights: obs `[G, B, ·]` → `[G, B]`, group g
    /// on its own rows (Q_{e,1} of every member of a batched agent). Gradients reach `act` but
    /// not the critic; the other heads are not run.
    pub fn first_heads_frozen(
        &self,
        obs: Tensor<3>,
        goal: Option<Tensor<3>>,
        act: Tensor<3>,
    ) -> Tensor<2> {
        let [g, b, _] = obs.dims();
        let heads = self.heads_per_group(g);
        let x = net_input(obs, goal, Some(act), self.goal_dim);
        self.net
            .forward_with(x, Members::FirstOf(heads), Params::Frozen)
            .reshape([g, b])
    }
}

/// State value V(s, g) over the input `[obs | goal]`.
#[derive(Module, Debug)]
pub struct ValueNet {
    pub net: Mlp,
    pub obs_dim: usize,
    pub goal_dim: usize,
}

impl ValueNet {
    pub fn new(
        obs_dim: usize,
        goal_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self::with_members(1, obs_dim, goal_dim, config, device, rng)
    }

    /// `members` independent value networks (batched agents, one per member).
    pub fn with_members(
        members: usize,
        obs_dim: usize,
        goal_dim: usize,
        config: &MlpConfig,
        device: &Device,
        rng: &mut impl Rng,
    ) -> Self {
        Self {
            net: Mlp::new(obs_dim + goal_dim, 1, config, members, device, rng),
            obs_dim,
            goal_dim,
        }
    }

    /// Per-member inputs `[E, B, ·]` → `[E, B]`.
    pub fn forward_members(&self, obs: Tensor<3>, goal: Option<Tensor<3>>) -> Tensor<2> {
        let [e, b, _] = obs.dims();
        self.net
            .forward(net_input(obs, goal, None, self.goal_dim))
            .reshape([e, b])
    }

    /// `[B]`.
    pub fn forward(&self, obs: Tensor<2>, goal: Option<Tensor<2>>) -> Tensor<1> {
        let [b, _] = obs.dims();
        self.net
            .forward2(net_input(obs, goal, None, self.goal_dim))
            .reshape([b])
    }
}
