//! The learners an online run trains (TD3, HIRO; the goal-reaching ant's is in
//! `train::goal_reacher`) behind one [`OnlineLearner`] trait, the policies that drive their
//! rollouts, and how a fresh run builds its learner.

use super::*;

/// What the online loop drives: a learner acting in every env copy and learning from what
/// they return.
pub trait OnlineLearner {
    fn name(&self) -> &'static str;
    /// Actions `[n, act_dim]` in [−1, 1] for the copies' current `obs`.
    fn act(&mut self, obs: &[f32], random: bool) -> Result<Vec<f32>>;
    /// Stores the step every copy just took: `obs` before it, the `actions`, and `venv`
    /// after it (outcomes; `final_obs` where an episode ended).
    fn observe(&mut self, obs: &[f32], actions: &[f32], venv: &VecEnv) -> Result<()>;
    /// One update; its metrics per part (a name prefix, "" for a flat agent), empty while
    /// the buffers are empty.
    fn update(&mut self, batch_size: usize) -> Result<Vec<(&'static str, Metrics)>>;
    /// A deterministic policy for `n` fresh copies.
    fn policy(&self, n: usize) -> Box<dyn RolloutPolicy + '_>;
    /// Writes the agent, its replay buffer(s) and its random streams and rollout state
    /// (`learner.json`) into the checkpoint folder `dir`; the buffers' chunks that are
    /// unchanged from the `previous` checkpoint folder are linked from there, not written
    /// again. What the buffers' writes cost.
    fn save(&self, dir: &Path, previous: Option<&Path>) -> Result<WriteStats>;
    /// Writes the agent alone (the policy `subgoal eval` loads) into `dir`.
    fn save_policy(&self, dir: &Path) -> Result<()>;
    /// The replay files [`OnlineLearner::save`] writes beside the agent.
    fn replay_files(&self) -> &'static [&'static str];
    /// Refills the replay buffer(s) from checkpoint `dir` (this learner holds the agent
    /// loaded from it) and restores its random streams, or reseeds them from `seed` where
    /// the checkpoint predates their saving. `episodes`: the env copies continue the
    /// episodes they were in (their state was restored), so the rollout state in flight
    /// (HIRO's goals and open segments) is restored too; else it starts afresh.
    fn restore(&mut self, dir: &Path, seed: u64, episodes: bool) -> Result<()>;
    fn param_norms(&self) -> Vec<(&'static str, f32)>;
    /// Extra values for the `train` metrics line.
    fn extra_metrics(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

/// A (possibly stateful) policy over env copies, for evaluation.
pub trait RolloutPolicy {
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>>;
    /// Called after each env step, with the obs the actions were chosen on.
    fn after_step(&mut self, _obs: &[f32], _venv: &VecEnv) {}
}

/// Each copy's s_{t+1}: the current obs, or the final obs where the episode just ended.
pub fn next_observations(venv: &VecEnv) -> Vec<f32> {
    let d = venv.obs_dim();
    let mut next = venv.obs.clone();
    for i in 0..venv.len() {
        if venv.done(i) {
            next[i * d..(i + 1) * d].copy_from_slice(&venv.final_obs[i * d..(i + 1) * d]);
        }
    }
    next
}

/// The TD3 learner's replay buffer in its checkpoint folder.
pub(super) const TD3_REPLAY: &str = "replay.bin";
/// A learner's random streams and rollout state in flight, in its checkpoint folder.
pub(super) const LEARNER_FILE: &str = "learner.json";
/// The env copies and their episodes in flight, in a checkpoint folder.
pub(super) const ROLLOUT_FILE: &str = "rollout.json";
/// The in-flight files every online checkpoint writes (`TrainState::online_files`).
pub(super) const ONLINE_FILES: [&str; 2] = [LEARNER_FILE, ROLLOUT_FILE];

/// Writes `value` as JSON into a checkpoint's staging folder (atomic with the checkpoint).
pub(in crate::train) fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string(value).expect("plain fields serialise");
    std::fs::write(path, text).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a checkpoint's JSON file, `None` where it is absent (checkpoints written before it
/// was kept).
pub(in crate::train) fn read_json_if_present<T: serde::de::DeserializeOwned>(
    path: &Path,
) -> Result<Option<T>> {
    if !path.exists() {
        return Ok(None);
    }
    let key = path
        .file_name()
        .map_or_else(String::new, |f| f.to_string_lossy().into_owned());
    let bad = |message: String| Error::Checkpoint {
        path: path.to_path_buf(),
        key: key.clone(),
        message,
    };
    let text = crate::files::read_text(path, &key)?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| bad(e.to_string()))
}

/// One update of a flat `agent` on a batch drawn from `buffer` (none while it is empty).
pub(in crate::train) fn replay_update(
    agent: &mut dyn Agent,
    buffer: &mut ReplayBuffer,
    batch: &mut Batch,
    batch_size: usize,
) -> Result<Vec<(&'static str, Metrics)>> {
    if buffer.is_empty() {
        return Ok(Vec::new());
    }
    buffer.sample_into(batch_size, batch)?;
    Ok(vec![("", agent.update(batch)?)])
}

/// `n` warm-up action values, uniform in [−1, 1].
pub(in crate::train) fn random_actions(rng: &mut StreamRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0..=1.0)).collect()
}

/// Flat TD3 with its replay buffer.
pub struct Td3Learner {
    /// The TD3 agent, or its place in a batched model of lockstep members
    /// ([`super::lockstep`]).
    pub agent: Box<dyn Agent>,
    buffer: ReplayBuffer,
    /// The warm-up's random actions.
    rng: StreamRng,
    batch: Batch,
}

impl Td3Learner {
    pub fn new(
        config: Td3Config,
        obs_dim: usize,
        act_dim: usize,
        buffer_size: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let agent = fresh_td3(config, obs_dim, act_dim, device)?;
        Self::with_agent(Box::new(agent), buffer_size, seed)
    }

    /// `agent` (fresh, or loaded from a checkpoint) with an empty buffer of `buffer_size`.
    pub fn with_agent(agent: Box<dyn Agent>, buffer_size: usize, seed: u64) -> Result<Self> {
        Ok(Self {
            buffer: ReplayBuffer::new(buffer_size, agent.dims(), episode_seed(seed, 11, 0))?,
            rng: StreamRng::seed_from_u64(episode_seed(seed, 12, 0)),
            agent,
            batch: Batch::default(),
        })
    }
}

impl Td3Learner {
    /// Pushes every row of a recorded dataset (`record_dataset`'s layout: s' per row) into
    /// the replay buffer, oldest first.
    pub fn prefill(&mut self, ds: &crate::data::Dataset) -> Result<usize> {
        let next = ds.next_observations().ok_or_else(|| Error::Run {
            path: PathBuf::from(ds.source().unwrap_or("replay")),
            message: "the recorded replay has no next_observations".into(),
            fix: "prefill from a replay.hdf5 written by `record_dataset`".into(),
        })?;
        let (obs, actions) = (ds.observations(), ds.actions());
        for i in 0..ds.len() {
            self.buffer.push(Transition {
                obs: obs.row(i),
                action: actions.row(i),
                reward: ds.rewards()[i],
                next_obs: next.row(i),
                mask: if ds.terminals()[i] { 0.0 } else { 1.0 },
                goal: None,
                next_goal: None,
            })?;
        }
        Ok(ds.len())
    }
}

pub(super) struct AgentPolicy<'a>(pub(super) &'a dyn Agent);

impl RolloutPolicy for AgentPolicy<'_> {
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        self.0.act(obs, None, true)
    }
}

impl OnlineLearner for Td3Learner {
    fn name(&self) -> &'static str {
        "td3"
    }

    fn act(&mut self, obs: &[f32], random: bool) -> Result<Vec<f32>> {
        if random {
            let rows = obs.len() / self.agent.dims().obs_dim;
            return Ok(random_actions(
                &mut self.rng,
                rows * self.agent.dims().act_dim,
            ));
        }
        self.agent.act(obs, None, false)
    }

    fn observe(&mut self, obs: &[f32], actions: &[f32], venv: &VecEnv) -> Result<()> {
        let (o, a) = (venv.obs_dim(), venv.act_dim());
        let next = next_observations(venv);
        for i in 0..venv.len() {
            let out = venv.outcomes[i];
            self.buffer.push(Transition {
                obs: &obs[i * o..(i + 1) * o],
                action: &actions[i * a..(i + 1) * a],
                reward: out.reward,
                next_obs: &next[i * o..(i + 1) * o],
                mask: if out.terminated { 0.0 } else { 1.0 },
                goal: None,
                next_goal: None,
            })?;
        }
        Ok(())
    }

    fn update(&mut self, batch_size: usize) -> Result<Vec<(&'static str, Metrics)>> {
        replay_update(
            &mut *self.agent,
            &mut self.buffer,
            &mut self.batch,
            batch_size,
        )
    }

    fn policy(&self, _n: usize) -> Box<dyn RolloutPolicy + '_> {
        Box::new(AgentPolicy(&*self.agent))
    }

    fn save(&self, dir: &Path, previous: Option<&Path>) -> Result<WriteStats> {
        self.agent.save(dir)?;
        let stats = self.buffer.save(&dir.join(TD3_REPLAY), previous)?;
        write_json(
            &dir.join(LEARNER_FILE),
            &Td3InFlight {
                rng: self.rng.clone(),
            },
        )?;
        Ok(stats)
    }

    fn save_policy(&self, dir: &Path) -> Result<()> {
        self.agent.save(dir)
    }

    fn replay_files(&self) -> &'static [&'static str] {
        &[TD3_REPLAY]
    }

    fn restore(&mut self, dir: &Path, seed: u64, _episodes: bool) -> Result<()> {
        self.buffer
            .restore(&dir.join(TD3_REPLAY), episode_seed(seed, 11, 0))?;
        self.rng = match read_json_if_present::<Td3InFlight>(&dir.join(LEARNER_FILE))? {
            Some(saved) => saved.rng,
            None => StreamRng::seed_from_u64(episode_seed(seed, 12, 0)),
        };
        Ok(())
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        self.agent.param_norms()
    }

    fn extra_metrics(&self) -> Vec<(&'static str, f64)> {
        vec![("buffer", self.buffer.len() as f64)]
    }
}

/// [`Td3Learner`]'s `learner.json`.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Td3InFlight {
    rng: StreamRng,
}

/// [`HiroLearner`]'s `learner.json`.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct HiroLearnerInFlight {
    agent: crate::agents::hiro::HiroInFlight,
    /// The goals and segment positions of the copies (none before the first step).
    rollout: Option<HiroRollout>,
}

/// HIRO with its training rollout state.
pub struct HiroLearner {
    pub agent: Hiro,
    rollout: Option<HiroRollout>,
}

impl HiroLearner {
    pub fn new(agent: Hiro) -> Self {
        Self {
            agent,
            rollout: None,
        }
    }
}

pub(super) struct HiroPolicy<'a> {
    pub(super) agent: &'a Hiro,
    pub(super) rollout: HiroRollout,
    pub(super) rng: SmallRng,
}

impl RolloutPolicy for HiroPolicy<'_> {
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        self.agent.act_with(
            &mut self.rollout,
            obs,
            ActMode::Deterministic,
            &mut self.rng,
        )
    }

    fn after_step(&mut self, obs: &[f32], venv: &VecEnv) {
        let done: Vec<bool> = (0..venv.len()).map(|i| venv.done(i)).collect();
        self.agent
            .advance(&mut self.rollout, obs, &next_observations(venv), &done);
    }
}

impl OnlineLearner for HiroLearner {
    fn name(&self) -> &'static str {
        "hiro"
    }

    fn act(&mut self, obs: &[f32], random: bool) -> Result<Vec<f32>> {
        let n = obs.len() / self.agent.obs_dim();
        let mut r = match self.rollout.take() {
            Some(r) => r,
            None => self.agent.rollout(n),
        };
        let mode = if random {
            ActMode::Random
        } else {
            ActMode::Explore
        };
        let out = self.agent.act(&mut r, obs, mode);
        self.rollout = Some(r);
        out
    }

    fn observe(&mut self, obs: &[f32], actions: &[f32], venv: &VecEnv) -> Result<()> {
        let mut r = self
            .rollout
            .take()
            .unwrap_or_else(|| self.agent.rollout(venv.len()));
        let n = venv.len();
        let rewards: Vec<f32> = venv.outcomes.iter().map(|o| o.reward).collect();
        let terminated: Vec<bool> = venv.outcomes.iter().map(|o| o.terminated).collect();
        let done: Vec<bool> = (0..n).map(|i| venv.done(i)).collect();
        let next = next_observations(venv);
        let out = self
            .agent
            .observe(&mut r, obs, actions, &rewards, &next, &terminated, &done);
        self.rollout = Some(r);
        out
    }

    fn update(&mut self, batch_size: usize) -> Result<Vec<(&'static str, Metrics)>> {
        Ok(match self.agent.update(batch_size)? {
            None => Vec::new(),
            Some((low, None)) => vec![("low_", low)],
            Some((low, Some(high))) => vec![("low_", low), ("high_", high)],
        })
    }

    fn policy(&self, n: usize) -> Box<dyn RolloutPolicy + '_> {
        Box::new(HiroPolicy {
            agent: &self.agent,
            rollout: self.agent.rollout(n),
            rng: SmallRng::seed_from_u64(0),
        })
    }

    fn save(&self, dir: &Path, previous: Option<&Path>) -> Result<WriteStats> {
        self.agent.save(dir)?;
        let stats = self.agent.save_replay(dir, previous)?;
        let in_flight = HiroLearnerInFlight {
            agent: self.agent.in_flight(),
            rollout: self.rollout.clone(),
        };
        write_json(&dir.join(LEARNER_FILE), &in_flight)?;
        Ok(stats)
    }

    fn save_policy(&self, dir: &Path) -> Result<()> {
        self.agent.save(dir)
    }

    fn replay_files(&self) -> &'static [&'static str] {
        &crate::agents::hiro::REPLAY_FILES
    }

    fn restore(&mut self, dir: &Path, seed: u64, episodes: bool) -> Result<()> {
        self.rollout = None;
        self.agent.restore_replay(dir, seed)?;
        let path = dir.join(LEARNER_FILE);
        if let Some(saved) = read_json_if_present::<HiroLearnerInFlight>(&path)? {
            let rollout = saved.rollout.filter(|_| episodes);
            self.agent
                .resume_in_flight(saved.agent, rollout.as_ref())
                .map_err(|message| Error::Checkpoint {
                    path,
                    key: "rollout".into(),
                    message,
                })?;
            self.rollout = rollout;
        }
        Ok(())
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        self.agent.param_norms()
    }

    fn extra_metrics(&self) -> Vec<(&'static str, f64)> {
        let s = self.agent.stats();
        let (lo, hi) = self.agent.buffer_lens();
        vec![
            ("high_updates", s.high_updates as f64),
            ("correction_kept_original", s.kept_original),
            ("correction_took_delta", s.took_delta),
            ("low_buffer", lo as f64),
            ("high_buffer", hi as f64),
        ]
    }
}

/// The TD3 agent of `from` (a run folder with a checkpoint, or a checkpoint folder), checked
/// against the env's dims.
pub(super) fn initial_td3(
    from: &Path,
    obs_dim: usize,
    act_dim: usize,
    device: &Device,
) -> Result<Td3> {
    let dir = crate::train::checkpoint::checkpoint_dir(from).unwrap_or_else(|| from.to_path_buf());
    let agent = Td3::from_checkpoint(&dir, device)?;
    let want = AgentDims {
        obs_dim,
        act_dim,
        goal_dim: 0,
    };
    if agent.dims() != want {
        return Err(Error::Run {
            path: from.to_path_buf(),
            message: format!(
                "online.init_from: the agent has dims {:?}, this env needs {want:?}",
                agent.dims()
            ),
            fix: "start from a TD3 run on the same env".into(),
        });
    }
    Ok(agent)
}

/// A fresh online TD3 agent on raw observations (online runs take no input statistics).
pub(super) fn fresh_td3(
    config: Td3Config,
    obs_dim: usize,
    act_dim: usize,
    device: &Device,
) -> Result<Td3> {
    let dims = AgentDims {
        obs_dim,
        act_dim,
        goal_dim: 0,
    };
    Td3::new(config, dims, InputNormalizer::identity(obs_dim, 0), device)
}

/// The TD3 agent (of `level`: HIRO's low 0, high 1) of a member in lockstep
/// ([`super::lockstep`]): its place in the members' batched model (or the agent itself,
/// where they train as separate runs); without a seat, the agent.
pub(super) fn seated(
    agent: Td3,
    seat: Option<&LockstepSeat>,
    level: usize,
) -> Result<Box<dyn Agent>> {
    match seat {
        Some(seat) => seat.seat(level, agent),
        None => Ok(Box::new(agent)),
    }
}

/// HIRO's levels seated among lockstep members ([`seated`]).
pub(super) fn seat_levels(
    seat: Option<&LockstepSeat>,
) -> impl FnMut(Level, Td3) -> Result<Box<dyn Agent>> {
    move |level, agent| {
        let index = match level {
            Level::Low => 0,
            Level::High => 1,
        };
        seated(agent, seat, index)
    }
}

/// `ant-reacher`'s control period (the hindsight rewards' dt).
pub(super) fn reacher_dt() -> Result<f32> {
    Ok(crate::env::make(ant_reacher::NAME)?.spec().dt as f32)
}

/// Builds the learner an `[online]` section names for `env` (obs / act dims); a TD3 agent
/// takes its `seat` among lockstep members when given.
pub fn build_learner(
    online: &OnlineSection,
    obs_dim: usize,
    act_dim: usize,
    seed: u64,
    device: &Device,
    seat: Option<&LockstepSeat>,
) -> Result<Box<dyn OnlineLearner>> {
    Ok(match online.algorithm {
        OnlineAlgorithm::Td3 => {
            let config = Td3Config {
                seed,
                ..online.td3.clone()
            };
            let agent = match &online.init_from {
                Some(from) => initial_td3(from, obs_dim, act_dim, device)?,
                None => fresh_td3(config, obs_dim, act_dim, device)?,
            };
            let mut learner =
                Td3Learner::with_agent(seated(agent, seat, 0)?, online.buffer_size, seed)?;
            if let Some(from) = &online.init_from {
                // The earlier run's recorded experience, when it kept it: a continuation
                // that trains on it rather than on a fresh buffer of its own first steps
                // (that alone dragged the medium policy from ~1000 to ~250 within 5k steps).
                let replay = from.join("replay.hdf5");
                if replay.exists() {
                    learner.prefill(&crate::data::d4rl::load(&replay)?)?;
                }
            }
            Box::new(learner)
        }
        OnlineAlgorithm::GoalTd3 => {
            let config = Td3Config {
                seed,
                ..online.td3.clone()
            };
            let agent = fresh_td3(config, ant_reacher::POLICY_INPUT_DIM, act_dim, device)?;
            Box::new(GoalTd3Learner::new(
                seated(agent, seat, 0)?,
                online.hindsight.clone(),
                online.buffer_size,
                reacher_dt()?,
                seed,
            )?)
        }
        OnlineAlgorithm::Hiro => Box::new(HiroLearner::new(Hiro::new_seated(
            HiroConfig {
                seed,
                ..online.hiro.clone()
            },
            obs_dim,
            act_dim,
            device,
            &mut seat_levels(seat),
        )?)),
    })
}
