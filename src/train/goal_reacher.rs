//! Goal-conditioned TD3 with hindsight goals (`[online] algorithm = "goal_td3"`): the
//! learner that trains `ant-reacher`'s waypoint controller, the goal-reaching ant the
//! antmaze datasets are collected with (`subgoal collect --env antmaze-* --policy RUN`).
//!
//! TD3 (`agents::td3`, Fujimoto et al. 2018) acts on [`policy_input`]: the ant's state in its
//! heading frame and the goal relative to its torso. Hindsight experience replay
//! (Andrychowicz et al. 2017, "future" strategy): a finished episode s_0..s_T with goal g
//! enters the buffer once with g and `future_goals` more times, each transition t with the
//! xy reached at a uniformly drawn later step t' ∈ [t + 1, T] as its goal; every copy's
//! reward and mask are recomputed for its goal ([`ant_reacher::reward`]: speed towards the
//! goal, a bonus and the episode's end on arrival). So even a stumbling ant's first episodes
//! teach it how to reach the places it did reach.
//!
//! The episodes in flight live in the learner until they end; a checkpoint keeps them
//! (`learner.json`), so a resume that continues the env copies' episodes relabels them whole.

use super::online::{
    OnlineLearner, RolloutPolicy, next_observations, random_actions, read_json_if_present,
    replay_update, write_json,
};
use crate::agents::td3::Td3;
use crate::agents::{Agent, Batch, Metrics};
use crate::data::columns::WriteStats;
use crate::data::replay::{ReplayBuffer, Transition};
use crate::env::ant_reacher::{
    OBS_DIM, POLICY_INPUT_DIM, STATE_DIM, policy_input, reward, upside_down,
};
use crate::env::vector::{VecEnv, episode_seed};
use crate::error::{Error, Result};
use crate::rng::StreamRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `[online.hindsight]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HindsightConfig {
    /// Relabeled copies of each transition (HER's k; 4 in the paper).
    pub future_goals: usize,
}

impl Default for HindsightConfig {
    fn default() -> Self {
        Self { future_goals: 4 }
    }
}

/// The replay buffer's file in a checkpoint folder.
const REPLAY: &str = "replay.bin";
const LEARNER_FILE: &str = "learner.json";

/// One env step of an episode in flight: the env observations (state ++ goal) before and
/// after, and the action.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Step {
    obs: Vec<f32>,
    action: Vec<f32>,
    next_obs: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct InFlight {
    rng: StreamRng,
    relabel_rng: StreamRng,
    episodes: Vec<Vec<Step>>,
}

/// The transitions of one finished episode, its own goal's first: `(input, action, reward,
/// next_input, mask)` per row, handed to `push`. `dt` is the env's control period.
pub fn hindsight_transitions(
    episode: &[(Vec<f32>, Vec<f32>, Vec<f32>)],
    future_goals: usize,
    dt: f32,
    rng: &mut impl Rng,
    push: &mut dyn FnMut(&[f32], &[f32], f32, &[f32], f32) -> Result<()>,
) -> Result<()> {
    let (mut input, mut next_input) = ([0.0f32; POLICY_INPUT_DIM], [0.0f32; POLICY_INPUT_DIM]);
    let mut one = |obs: &[f32], action: &[f32], next: &[f32], goal: &[f32]| {
        policy_input(&obs[..STATE_DIM], goal, &mut input);
        policy_input(&next[..STATE_DIM], goal, &mut next_input);
        let (r, arrived) = reward(&obs[..2], &next[..2], goal, dt);
        push(
            &input,
            action,
            r,
            &next_input,
            if arrived { 0.0 } else { 1.0 },
        )
    };
    let n = episode.len();
    for (t, (obs, action, next)) in episode.iter().enumerate() {
        one(obs, action, next, &obs[STATE_DIM..OBS_DIM])?;
        for _ in 0..future_goals {
            // The xy reached after step t' ≥ t, i.e. at time t' + 1 ∈ [t + 1, T].
            let later = rng.random_range(t..n);
            let goal = [episode[later].2[0], episode[later].2[1]];
            one(obs, action, next, &goal)?;
        }
    }
    Ok(())
}

/// TD3 on `ant-reacher` with hindsight goals.
pub struct GoalTd3Learner {
    pub agent: Box<dyn Agent>,
    buffer: ReplayBuffer,
    config: HindsightConfig,
    dt: f32,
    /// The warm-up's random actions.
    rng: StreamRng,
    /// The hindsight goals' draws.
    relabel_rng: StreamRng,
    episodes: Vec<Vec<Step>>,
    batch: Batch,
}

impl GoalTd3Learner {
    /// `agent` (a TD3 of [`POLICY_INPUT_DIM`] inputs) with an empty buffer.
    pub fn new(
        agent: Box<dyn Agent>,
        config: HindsightConfig,
        buffer_size: usize,
        dt: f32,
        seed: u64,
    ) -> Result<Self> {
        check_dims(&*agent)?;
        Ok(Self {
            buffer: ReplayBuffer::new(buffer_size, agent.dims(), episode_seed(seed, 11, 0))?,
            rng: StreamRng::seed_from_u64(episode_seed(seed, 12, 0)),
            relabel_rng: StreamRng::seed_from_u64(episode_seed(seed, 15, 0)),
            agent,
            config,
            dt,
            episodes: Vec::new(),
            batch: Batch::default(),
        })
    }

    fn finish_episode(&mut self, i: usize) -> Result<()> {
        let steps = std::mem::take(&mut self.episodes[i]);
        let rows: Vec<_> = steps
            .into_iter()
            .map(|s| (s.obs, s.action, s.next_obs))
            .collect();
        let buffer = &mut self.buffer;
        hindsight_transitions(
            &rows,
            self.config.future_goals,
            self.dt,
            &mut self.relabel_rng,
            &mut |obs, action, reward, next_obs, mask| {
                buffer
                    .push(Transition {
                        obs,
                        action,
                        reward,
                        next_obs,
                        mask,
                        goal: None,
                        next_goal: None,
                    })
                    .map(|_| ())
            },
        )
    }
}

/// A TD3 agent fits this learner when it takes [`POLICY_INPUT_DIM`] inputs and no goal.
pub fn check_dims(agent: &dyn Agent) -> Result<()> {
    let d = agent.dims();
    if d.obs_dim != POLICY_INPUT_DIM || d.goal_dim != 0 {
        return Err(Error::AgentInput {
            agent: "goal_td3",
            field: "obs_dim",
            expected: POLICY_INPUT_DIM,
            got: d.obs_dim,
            what: "the ant-reacher controller's input (policy_input)".into(),
        });
    }
    Ok(())
}

/// The policy inputs of env observations `obs` (`[n, 31]`, state ++ goal).
pub fn inputs_of(obs: &[f32]) -> Vec<f32> {
    let n = obs.len() / OBS_DIM;
    let mut out = vec![0.0; n * POLICY_INPUT_DIM];
    for (o, row) in out
        .chunks_exact_mut(POLICY_INPUT_DIM)
        .zip(obs.chunks_exact(OBS_DIM))
    {
        policy_input(&row[..STATE_DIM], &row[STATE_DIM..], o);
    }
    out
}

/// The deterministic controller on env observations.
pub struct ReacherPolicy<'a>(pub &'a dyn Agent);

impl RolloutPolicy for ReacherPolicy<'_> {
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        self.0.act(&inputs_of(obs), None, true)
    }
}

/// A loaded controller driving the ant towards any xy: `act(state, goal)` for one ant state
/// (29, D4RL's antmaze observation) and goal, deterministic.
pub struct Reacher {
    agent: Td3,
}

impl Reacher {
    /// The controller of a `goal_td3` run folder (`subgoal train --config
    /// configs/antmaze/ant_reacher.toml --out RUN`) or a released one (`models/ant-reacher`):
    /// its `config.toml` must name `goal_td3`, and its checkpoint holds the agent. A run of
    /// any other agent is refused (it is not a goal-reaching ant).
    pub fn load(run: &Path, device: &burn::tensor::Device) -> Result<Self> {
        let fix = "pass models/ant-reacher (the released controller) or a run trained with \
                   configs/antmaze/ant_reacher.toml";
        let refuse = |message: String| Error::Run {
            path: run.to_path_buf(),
            message,
            fix: fix.into(),
        };
        let config = run.join("config.toml");
        if !config.is_file() {
            return Err(refuse(
                "no config.toml: not a `subgoal train` run folder".into(),
            ));
        }
        let cfg = super::config::ExperimentConfig::load(&config)?;
        match cfg.online.as_ref().map(|o| o.algorithm) {
            Some(super::online::OnlineAlgorithm::GoalTd3) => {}
            Some(other) => {
                return Err(refuse(format!(
                    "a {} run is not goal-conditioned: antmaze data needs a controller that walks to \
                     given waypoints (goal_td3)",
                    other.name()
                )));
            }
            None => {
                return Err(refuse(
                    "an offline run is not the goal-reaching ant (goal_td3) that antmaze data needs"
                        .into(),
                ));
            }
        }
        let dir = super::checkpoint::checkpoint_dir(run).ok_or_else(|| {
            refuse("no checkpoint/ folder: the run has not saved its agent".into())
        })?;
        let agent = Td3::from_checkpoint(&dir, device)?;
        check_dims(&agent)?;
        Ok(Self { agent })
    }

    /// Actions for `n` ant states `[n, 29]` and goals `[n, 2]`.
    pub fn act(&self, states: &[f32], goals: &[f32]) -> Result<Vec<f32>> {
        let n = goals.len() / 2;
        let mut inputs = vec![0.0; n * POLICY_INPUT_DIM];
        for i in 0..n {
            policy_input(
                &states[i * STATE_DIM..(i + 1) * STATE_DIM],
                &goals[i * 2..i * 2 + 2],
                &mut inputs[i * POLICY_INPUT_DIM..(i + 1) * POLICY_INPUT_DIM],
            );
        }
        self.agent.act(&inputs, None, true)
    }
}

impl OnlineLearner for GoalTd3Learner {
    fn name(&self) -> &'static str {
        "goal_td3"
    }

    fn act(&mut self, obs: &[f32], random: bool) -> Result<Vec<f32>> {
        if random {
            let rows = obs.len() / OBS_DIM;
            return Ok(random_actions(
                &mut self.rng,
                rows * self.agent.dims().act_dim,
            ));
        }
        self.agent.act(&inputs_of(obs), None, false)
    }

    fn observe(&mut self, obs: &[f32], actions: &[f32], venv: &VecEnv) -> Result<()> {
        let (o, a) = (venv.obs_dim(), venv.act_dim());
        let next = next_observations(venv);
        if self.episodes.len() != venv.len() {
            self.episodes = vec![Vec::new(); venv.len()];
        }
        for i in 0..venv.len() {
            self.episodes[i].push(Step {
                obs: obs[i * o..(i + 1) * o].to_vec(),
                action: actions[i * a..(i + 1) * a].to_vec(),
                next_obs: next[i * o..(i + 1) * o].to_vec(),
            });
            if venv.done(i) {
                self.finish_episode(i)?;
            }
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
        Box::new(ReacherPolicy(&*self.agent))
    }

    fn save(&self, dir: &Path, previous: Option<&Path>) -> Result<WriteStats> {
        self.agent.save(dir)?;
        let stats = self.buffer.save(&dir.join(REPLAY), previous)?;
        write_json(
            &dir.join(LEARNER_FILE),
            &InFlight {
                rng: self.rng.clone(),
                relabel_rng: self.relabel_rng.clone(),
                episodes: self.episodes.clone(),
            },
        )?;
        Ok(stats)
    }

    fn save_policy(&self, dir: &Path) -> Result<()> {
        self.agent.save(dir)
    }

    fn replay_files(&self) -> &'static [&'static str] {
        &[REPLAY]
    }

    fn restore(&mut self, dir: &Path, seed: u64, episodes: bool) -> Result<()> {
        self.buffer
            .restore(&dir.join(REPLAY), episode_seed(seed, 11, 0))?;
        match read_json_if_present::<InFlight>(&dir.join(LEARNER_FILE))? {
            Some(saved) => {
                self.rng = saved.rng;
                self.relabel_rng = saved.relabel_rng;
                // Episodes the env copies do not continue are dropped, not relabeled
                // half-done.
                self.episodes = if episodes { saved.episodes } else { Vec::new() };
            }
            None => {
                self.rng = StreamRng::seed_from_u64(episode_seed(seed, 12, 0));
                self.relabel_rng = StreamRng::seed_from_u64(episode_seed(seed, 15, 0));
                self.episodes.clear();
            }
        }
        Ok(())
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        self.agent.param_norms()
    }

    fn extra_metrics(&self) -> Vec<(&'static str, f64)> {
        vec![("buffer", self.buffer.len() as f64)]
    }
}

/// The controller's two bars (`subgoal reacher --run RUN`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReacherReport {
    /// Fresh `ant-reacher` episodes (waypoints 1–5 m off, random start headings).
    pub waypoints: usize,
    /// Of them, reached within 0.5 m inside 150 steps.
    pub waypoint_success: f64,
    /// Mean steps of the reached ones.
    pub waypoint_steps: f64,
    /// antmaze-umaze episodes from the fixed start, following BFS waypoints to the evaluation
    /// goal (no action noise).
    pub maze_episodes: usize,
    /// Of them, the goal reached within 700 steps (the env's limit).
    pub maze_success: f64,
    pub maze_steps: f64,
    /// The failed ones that ended upside down.
    pub maze_flipped: usize,
    /// The cells the other failed ones ended in, with their counts.
    pub maze_stuck: Vec<((usize, usize), usize)>,
}

impl ReacherReport {
    pub fn render(&self) -> String {
        format!(
            "ant-reacher: {:.1}% of {} fresh waypoints (1–5 m) reached within 0.5 m inside 150 steps \
             (bar ≥ 90%; mean {:.0} steps when reached)\n\
             antmaze-umaze: goal reached from the fixed start in {:.1}% of {} episodes within \
             700 steps following BFS waypoints (bar ≥ 80%; mean {:.0} steps when reached; \
             failed: {} upside down, the others ended in cells {:?})\n",
            100.0 * self.waypoint_success,
            self.waypoints,
            self.waypoint_steps,
            100.0 * self.maze_success,
            self.maze_episodes,
            self.maze_steps,
            self.maze_flipped,
            self.maze_stuck,
        )
    }
}

/// Mean of the lengths of the successful episodes (0 where none succeeded).
fn mean_success_length(lengths: &[usize], success: &[bool]) -> f64 {
    let reached: Vec<f64> = lengths
        .iter()
        .zip(success)
        .filter(|(_, s)| **s)
        .map(|(&l, _)| l as f64)
        .collect();
    if reached.is_empty() {
        0.0
    } else {
        reached.iter().sum::<f64>() / reached.len() as f64
    }
}

/// How a [`follow_maze`] episode went.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MazeEpisode {
    pub success: bool,
    pub steps: usize,
    /// The torso ended upside down (its up axis below the horizon).
    pub flipped: bool,
    /// The cell the ant ended in (row, col), where it is on the grid.
    pub final_cell: Option<(usize, usize)>,
}

/// Drives `reacher` through `layout`'s maze from D4RL's evaluation start to its evaluation
/// goal (`episodes` resets of the env), following [`MazeWaypoints`], without action noise.
pub fn follow_maze(
    reacher: &Reacher,
    layout: crate::env::maze::MazeLayout,
    episodes: usize,
    seed: u64,
) -> Result<Vec<MazeEpisode>> {
    use crate::env::maze::{MazeFrame, MazeWaypoints};
    let name = format!("antmaze-{}", layout.name());
    let grid = layout.grid();
    (0..episodes)
        .map(|e| {
            let mut env = crate::env::make(&name)?;
            let mut obs = env.reset(episode_seed(seed, 0, e as u64));
            let goal = env.desired_goal().expect("antmaze has a goal");
            let goal = [goal[0] as f64, goal[1] as f64];
            let mut rng = rand::rngs::SmallRng::seed_from_u64(episode_seed(seed, 1, e as u64));
            let mut waypoints = MazeWaypoints::new(&grid, MazeFrame::ANTMAZE, goal);
            let mut success = false;
            for _ in 0..env.spec().max_episode_steps {
                let w = waypoints.next([obs[0] as f64, obs[1] as f64], (1, 1), &mut rng);
                let action = reacher.act(&obs, &[w[0] as f32, w[1] as f32])?;
                let step = env.step(&action)?;
                obs = step.obs;
                if step.info.success == Some(true) {
                    success = true;
                    break;
                }
                if step.terminated || step.truncated {
                    break;
                }
            }
            Ok(MazeEpisode {
                success,
                steps: env.elapsed_steps(),
                flipped: upside_down(&obs),
                final_cell: MazeFrame::ANTMAZE.cell_of(&grid, [obs[0] as f64, obs[1] as f64]),
            })
        })
        .collect()
}

/// The controller's bars: `waypoints` fresh ant-reacher episodes and `maze_episodes`
/// antmaze-umaze ones, from `seed` (not the training evaluations' seed).
pub fn reacher_report(
    reacher: &Reacher,
    waypoints: usize,
    maze_episodes: usize,
    seed: u64,
) -> Result<ReacherReport> {
    let mut policy = ReacherPolicy(&reacher.agent);
    let mut venv = VecEnv::new(crate::env::ant_reacher::NAME, waypoints.max(1), 0, seed)?;
    let n = venv.len();
    let (mut success, mut lengths, mut done) = (vec![false; n], vec![0usize; n], vec![false; n]);
    while !done.iter().all(|&d| d) {
        let actions = policy.act(&venv.obs)?;
        venv.step(&actions)?;
        for i in 0..n {
            if done[i] {
                continue;
            }
            lengths[i] += 1;
            success[i] = venv.outcomes[i].success == Some(true);
            done[i] = venv.done(i);
        }
    }
    let maze = follow_maze(
        reacher,
        crate::env::maze::MazeLayout::UMaze,
        maze_episodes,
        seed,
    )?;
    let maze_ok: Vec<bool> = maze.iter().map(|m| m.success).collect();
    let maze_len: Vec<usize> = maze.iter().map(|m| m.steps).collect();
    let failed: Vec<&MazeEpisode> = maze.iter().filter(|m| !m.success).collect();
    let mut stuck = std::collections::BTreeMap::<(usize, usize), usize>::new();
    for m in failed.iter().filter(|m| !m.flipped) {
        *stuck.entry(m.final_cell.unwrap_or((0, 0))).or_default() += 1;
    }
    let rate = |s: &[bool]| s.iter().filter(|&&x| x).count() as f64 / s.len().max(1) as f64;
    Ok(ReacherReport {
        waypoints: n,
        waypoint_success: rate(&success),
        waypoint_steps: mean_success_length(&lengths, &success),
        maze_episodes,
        maze_success: rate(&maze_ok),
        maze_steps: mean_success_length(&maze_len, &maze_ok),
        maze_flipped: failed.iter().filter(|m| m.flipped).count(),
        maze_stuck: stuck.into_iter().collect(),
    })
}
