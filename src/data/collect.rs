//! `subgoal collect`: datasets made by D4RL's procedures, written in the D4RL layout.
//!
//! maze2d (D4RL `generate_maze2d_datasets.py` + `WaypointController`):
//! - one continuous trajectory: the env is reset once; when the commanded target is reached
//!   (distance < 0.1 and per-step displacement < 0.1) or the step budget of an episode is hit,
//!   the row gets `timeouts = 1` and only a new target is drawn (random free cell + U(±0.1));
//! - waypoints come from tabular Q-iteration on the grid (50 iterations, γ 0.99, actions
//!   stay/±row/±col), greedy rollout of at most 100 cells; non-final waypoints are the cell
//!   minus U(0, 0.2) per axis;
//! - PD control a = clip(10·(waypoint − pos) − 1·vel, −1, 1), optional N(0, σ²) action noise
//!   then clip (D4RL's noisy variant uses σ = 0.5);
//! - reward[t] = 1 if ||obs[t][:2] − eval target|| <= 0.5 (D4RL's relabeling, current obs).
//!
//! One deliberate difference: D4RL's script keeps the stale observation in the row after a
//! target switch (it skips `s = ns`); here every row holds the true state, so the data replays
//! in the env exactly (`infos/qpos`, `infos/qvel` match `observations`).
//!
//! Locomotion: rollouts of a random (or any) policy with D4RL's flags (terminals on
//! termination, timeouts at the time limit) and `next_observations`.
//!
//! antmaze: `collect_antmaze` drives any goal-reaching policy through BFS waypoints over cells
//! (non-final waypoint = cell + U(0, 1) per axis, D4RL's convention) with N(0, 0.2²) action
//! noise, in fixed-goal, diverse or play mode, 1001-step episodes, rewards and terminals as
//! antmaze-v2 relabels them (against the evaluation target).

use super::dataset::{Dataset, DatasetParts, Infos, Rows};
use crate::env::antmaze::AntMaze;
use crate::env::maze::{MazeFrame, MazeGrid, MazeLayout, MazeWaypoints};
use crate::env::{Env, StepOutcome, make};
use crate::error::{Error, Result};
use indicatif::ProgressBar;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;

/// Column buffers shared by every collector.
#[derive(Debug, Clone)]
struct Columns {
    obs: Vec<f32>,
    next_obs: Option<Vec<f32>>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    goals: Option<Vec<f32>>,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    dims: (usize, usize, usize, usize),
}

impl Columns {
    fn new(env: &dyn Env, steps: usize, next_obs: bool, goals: bool) -> Self {
        let (o, a) = (env.spec().obs_dim, env.spec().act_dim);
        let (q, v) = (env.qpos().len(), env.qvel().len());
        Self {
            obs: Vec::with_capacity(steps * o),
            next_obs: next_obs.then(|| Vec::with_capacity(steps * o)),
            actions: Vec::with_capacity(steps * a),
            rewards: Vec::with_capacity(steps),
            terminals: Vec::with_capacity(steps),
            timeouts: Vec::with_capacity(steps),
            goals: goals.then(|| Vec::with_capacity(steps * 2)),
            qpos: Vec::with_capacity(steps * q),
            qvel: Vec::with_capacity(steps * v),
            dims: (o, a, q, v),
        }
    }

    /// Columns without physics states (qpos/qvel are optional D4RL keys), with s'.
    fn empty(o: usize, a: usize) -> Self {
        Self {
            obs: Vec::new(),
            next_obs: Some(Vec::new()),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminals: Vec::new(),
            timeouts: Vec::new(),
            goals: None,
            qpos: Vec::new(),
            qvel: Vec::new(),
            dims: (o, a, 0, 0),
        }
    }

    fn append(&mut self, mut other: Columns) {
        self.obs.append(&mut other.obs);
        if let (Some(a), Some(b)) = (self.next_obs.as_mut(), other.next_obs.as_mut()) {
            a.append(b);
        }
        self.actions.append(&mut other.actions);
        self.rewards.append(&mut other.rewards);
        self.terminals.append(&mut other.terminals);
        self.timeouts.append(&mut other.timeouts);
        self.qpos.append(&mut other.qpos);
        self.qvel.append(&mut other.qvel);
    }

    /// Takes the last `rows` rows off into columns of their own (the inverse of `append`,
    /// for columns without physics states).
    fn split_off_rows(&mut self, rows: usize) -> Columns {
        let (o, a, _, _) = self.dims;
        let at = self.rewards.len() - rows;
        Columns {
            obs: self.obs.split_off(at * o),
            next_obs: self.next_obs.as_mut().map(|n| n.split_off(at * o)),
            actions: self.actions.split_off(at * a),
            rewards: self.rewards.split_off(at),
            terminals: self.terminals.split_off(at),
            timeouts: self.timeouts.split_off(at),
            goals: None,
            qpos: Vec::new(),
            qvel: Vec::new(),
            dims: self.dims,
        }
    }

    /// Records the state *before* the action, as D4RL does.
    fn push_state(&mut self, env: &dyn Env, obs: &[f32]) {
        self.obs.extend_from_slice(obs);
        self.qpos.extend(env.qpos().iter().map(|&x| x as f32));
        self.qvel.extend(env.qvel().iter().map(|&x| x as f32));
    }

    fn finish(self, origin: &str) -> Result<Dataset> {
        let (o, a, q, v) = self.dims;
        Dataset::new(DatasetParts {
            origin: PathBuf::from(origin),
            observations: Rows::new(self.obs, o),
            actions: Rows::new(self.actions, a),
            rewards: self.rewards,
            terminals: self.terminals,
            timeouts: self.timeouts,
            next_observations: self.next_obs.map(|n| Rows::new(n, o)),
            infos: Infos {
                goal: self.goals.map(|g| Rows::new(g, 2)),
                qpos: (q > 0).then(|| Rows::new(self.qpos, q)),
                qvel: (v > 0).then(|| Rows::new(self.qvel, v)),
            },
            source: Some(origin.to_string()),
        })
    }
}

/// Labels and styles a collector's progress bar (a hidden bar stays hidden).
fn label_bar(progress: &ProgressBar, name: &str) {
    progress.set_style(crate::progress::bar_style("rows"));
    progress.set_message(format!("collect {name}"));
}

/// Ends a collection on Ctrl-C / SIGTERM (`train::interrupt`): nothing is written, as the
/// dataset is only saved whole.
fn check_interrupt(name: &str, row: usize, steps: usize) -> Result<()> {
    if crate::interrupt::requested() {
        return Err(crate::interrupt::stopped(
            format!("collecting {name} stopped at row {row} of {steps}; nothing was written"),
            "run the same command again (collection starts over)".into(),
        ));
    }
    Ok(())
}

/// D4RL's maze2d waypoint controller: Q-iteration waypoints + PD control.
pub struct MazeWaypointController {
    grid: MazeGrid,
    target: Option<(i64, i64)>,
    waypoints: Vec<[f64; 2]>,
    index: usize,
    prev_loc: [f64; 2],
    pub solve_thresh: f64,
    pub vel_thresh: f64,
    pub p_gain: f64,
    pub d_gain: f64,
}

impl MazeWaypointController {
    pub fn new(grid: MazeGrid) -> Self {
        Self {
            grid,
            target: None,
            waypoints: Vec::new(),
            index: 0,
            prev_loc: [0.0; 2],
            solve_thresh: 0.1,
            vel_thresh: 0.1,
            p_gain: 10.0,
            d_gain: -1.0,
        }
    }

    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    fn gridify(p: [f64; 2]) -> (i64, i64) {
        (p[0].round() as i64, p[1].round() as i64)
    }

    /// Greedy rollout of Q-iteration values from `start` to `target` (grid cells, qpos frame).
    fn plan(&mut self, start: (i64, i64), target: (i64, i64), rng: &mut SmallRng) {
        let (rows, cols) = (self.grid.rows as i64, self.grid.cols as i64);
        let free = |r: i64, c: i64| {
            r >= 0 && c >= 0 && r < rows && c < cols && !self.grid.is_wall(r as usize, c as usize)
        };
        let idx = |r: i64, c: i64| (r * cols + c) as usize;
        const MOVES: [(i64, i64); 5] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)];
        let step = |r: i64, c: i64, m: (i64, i64)| {
            if free(r + m.0, c + m.1) {
                (r + m.0, c + m.1)
            } else {
                (r, c)
            }
        };
        // Q(s, a) = R(s) + γ·max_a' Q(s', a'), reward on being at the target, 50 sweeps.
        let n = (rows * cols) as usize;
        let mut v = vec![0.0f64; n];
        let mut q = vec![[0.0f64; 5]; n];
        for _ in 0..50 {
            for r in 0..rows {
                for c in 0..cols {
                    if !free(r, c) {
                        continue;
                    }
                    let reward = if (r, c) == target { 1.0 } else { 0.0 };
                    for (a, &m) in MOVES.iter().enumerate() {
                        let (nr, nc) = step(r, c, m);
                        q[idx(r, c)][a] = reward + 0.99 * v[idx(nr, nc)];
                    }
                }
            }
            for (vi, qi) in v.iter_mut().zip(&q) {
                *vi = qi.iter().copied().fold(f64::MIN, f64::max);
            }
        }
        self.waypoints.clear();
        let mut s = start;
        for _ in 0..100 {
            let qs = q[idx(s.0, s.1)];
            // First maximal action, as numpy's argmax.
            let best = (0..5).fold(0, |b, a| if qs[a] > qs[b] { a } else { b });
            s = step(s.0, s.1, MOVES[best]);
            let mut wp = [s.0 as f64, s.1 as f64];
            if s != target {
                wp[0] -= rng.random::<f64>() * 0.2;
                wp[1] -= rng.random::<f64>() * 0.2;
            }
            self.waypoints.push(wp);
            if s == target {
                break;
            }
        }
        self.index = 0;
        self.prev_loc = [start.0 as f64, start.1 as f64];
        self.target = Some(target);
    }

    /// The action for `location`/`velocity` towards `target`, and whether the target is solved.
    pub fn action(
        &mut self,
        location: [f64; 2],
        velocity: [f64; 2],
        target: [f64; 2],
        rng: &mut SmallRng,
    ) -> ([f64; 2], bool) {
        let t = Self::gridify(target);
        if self.target != Some(t) {
            self.plan(Self::gridify(location), t, rng);
        }
        let tgt = [t.0 as f64, t.1 as f64];
        let norm =
            |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let dist = norm(location, tgt);
        let vel_norm = norm(self.prev_loc, location);
        let not_solved = dist >= self.solve_thresh || vel_norm >= self.vel_thresh;
        let next = if not_solved {
            self.waypoints[self.index.min(self.waypoints.len() - 1)]
        } else {
            tgt
        };
        let mut a = [0.0; 2];
        for i in 0..2 {
            a[i] = (self.p_gain * (next[i] - location[i]) + self.d_gain * velocity[i])
                .clamp(-1.0, 1.0);
        }
        if not_solved
            && norm(location, next) < self.solve_thresh
            && vel_norm < self.vel_thresh
            && self.index + 1 < self.waypoints.len()
        {
            self.index += 1;
        }
        self.prev_loc = location;
        (a, !not_solved)
    }
}

/// Random free cell + U(±0.1): D4RL's `set_target()`.
fn random_target(grid: &MazeGrid, rng: &mut SmallRng) -> [f64; 2] {
    let cells = grid.free_cells();
    let (r, c) = cells[rng.random_range(0..cells.len())];
    [
        r as f64 + rng.random_range(-0.1..0.1),
        c as f64 + rng.random_range(-0.1..0.1),
    ]
}

fn gaussian(rng: &mut SmallRng) -> f64 {
    crate::env::standard_normal(rng)
}

/// A maze2d dataset of `steps` rows by D4RL's procedure.
pub fn collect_maze2d(
    layout: MazeLayout,
    steps: usize,
    seed: u64,
    noise: Option<f64>,
    progress: &ProgressBar,
) -> Result<Dataset> {
    let name = format!("maze2d-{}", layout.name());
    label_bar(progress, &name);
    let mut env = make(&name)?;
    let grid = layout.grid();
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut controller = MazeWaypointController::new(grid.clone());
    let eval_target = {
        let (r, c) = layout.maze2d_goal_cell();
        [r as f64, c as f64]
    };
    let budget = env.spec().max_episode_steps;
    let mut cols = Columns::new(env.as_ref(), steps, false, true);
    let mut target = random_target(&grid, &mut rng);
    let mut obs = env.reset(seed);
    let mut ts = 0;
    for row in 0..steps {
        check_interrupt(&name, row, steps)?;
        let (pos, vel) = (
            [obs[0] as f64, obs[1] as f64],
            [obs[2] as f64, obs[3] as f64],
        );
        let (mut a, solved) = controller.action(pos, vel, target, &mut rng);
        if let Some(sigma) = noise {
            for x in &mut a {
                *x = (*x + sigma * gaussian(&mut rng)).clamp(-1.0, 1.0);
            }
        }
        let done = solved || ts >= budget;
        cols.push_state(env.as_ref(), &obs);
        let action = [a[0] as f32, a[1] as f32];
        cols.actions.extend_from_slice(&action);
        let at_eval =
            ((pos[0] - eval_target[0]).powi(2) + (pos[1] - eval_target[1]).powi(2)).sqrt() <= 0.5;
        cols.rewards.push(if at_eval { 1.0 } else { 0.0 });
        cols.terminals.push(false);
        cols.timeouts.push(done);
        cols.goals
            .as_mut()
            .unwrap()
            .extend_from_slice(&[target[0] as f32, target[1] as f32]);
        obs = env.step(&action)?.obs;
        ts += 1;
        if done {
            target = random_target(&grid, &mut rng);
            ts = 0;
        }
        progress.inc(1);
    }
    cols.finish(&format!(
        "subgoal collect {name} (D4RL maze2d procedure, seed {seed})"
    ))
}

/// Rollouts of `policy` (obs → action) with resets; `None` = uniform random actions.
pub fn collect_rollouts(
    env_name: &str,
    steps: usize,
    seed: u64,
    mut policy: Option<&mut dyn FnMut(&[f32]) -> Vec<f32>>,
    noise: Option<f64>,
    progress: &ProgressBar,
) -> Result<Dataset> {
    label_bar(progress, env_name);
    let mut env = make(env_name)?;
    let spec = env.spec().clone();
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut cols = Columns::new(env.as_ref(), steps, true, false);
    let mut episode = 0u64;
    let mut obs = env.reset(seed);
    for t in 0..steps {
        check_interrupt(env_name, t, steps)?;
        let mut action: Vec<f32> = match policy.as_mut() {
            Some(p) => p(&obs),
            None => (0..spec.act_dim)
                .map(|i| rng.random_range(spec.action_low[i]..=spec.action_high[i]))
                .collect(),
        };
        if let Some(sigma) = noise {
            for (i, x) in action.iter_mut().enumerate() {
                *x = (*x as f64 + sigma * gaussian(&mut rng))
                    .clamp(spec.action_low[i] as f64, spec.action_high[i] as f64)
                    as f32;
            }
        }
        cols.push_state(env.as_ref(), &obs);
        let s = env.step(&action)?;
        cols.actions.extend_from_slice(&action);
        cols.rewards.push(s.reward);
        cols.next_obs.as_mut().unwrap().extend_from_slice(&s.obs);
        // The last collected row closes its episode as a timeout, so no episode is left open.
        let timeout = s.truncated || t + 1 == steps;
        cols.terminals.push(s.terminated);
        cols.timeouts.push(timeout && !s.terminated);
        obs = s.obs;
        if s.terminated || s.truncated {
            episode += 1;
            obs = env.reset(crate::env::vector::episode_seed(seed, 0, episode));
        }
        progress.inc(1);
    }
    cols.finish(&format!(
        "subgoal collect {env_name} (rollouts, seed {seed})"
    ))
}

/// How antmaze episodes choose their start and goal (D4RL's dataset variants).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AntmazeVariant {
    /// Fixed start (the origin cell) and the fixed evaluation goal cell (`antmaze-umaze`).
    FixedGoal,
    /// Random start and random goal cell (`*-diverse`).
    Diverse,
    /// Random start, goal from a hand-picked set of cells (`*-play`).
    Play,
}

/// Hand-picked goal cells for the play variant (junctions and dead ends of each maze).
fn play_cells(layout: MazeLayout) -> &'static [(usize, usize)] {
    match layout {
        MazeLayout::UMaze => &[(1, 3), (3, 1), (3, 3)],
        MazeLayout::Medium => &[(1, 6), (2, 4), (4, 1), (4, 6), (6, 3), (6, 6)],
        MazeLayout::Large => &[
            (1, 4),
            (1, 10),
            (3, 6),
            (3, 10),
            (5, 4),
            (7, 1),
            (7, 6),
            (7, 9),
        ],
    }
}

/// An antmaze dataset by D4RL's procedure: `policy(obs, waypoint_xy)` is any goal-reaching
/// ant controller (`train::goal_reacher::Reacher`), driven through BFS waypoints over the
/// maze's cells. Each 1001-step episode (D4RL's length) starts at the origin cell (fixed) or
/// a random free cell (diverse, play) and heads for the evaluation goal cell, a random free
/// cell, or one of the play cells; the waypoint is the centre of the next cell on the BFS
/// path plus U(0, 1) per axis (drawn once per cell and episode, as D4RL's controller keeps its
/// waypoints), the episode's goal itself in the goal cell. Actions get N(0, 0.2²) noise, then
/// clip. Rewards as antmaze-v2 has them: `rewards[t] = terminals[t] = 1` where the state
/// reached is within 0.5 of the episode's evaluation target, the episode running on;
/// `timeouts` on each episode's last row; `infos/goal` the episode's goal. The evaluation
/// target is a draw of the env's evaluation-goal sampler per episode (goal cell + noise, as
/// the v2 env draws one at every reset): in fixed-goal data the episode's goal itself, in
/// diverse and play data a draw of its own (from a separate stream, so the trajectories do
/// not depend on it), whatever cell the ant is sent to. So the task reward covers the region
/// the evaluation goals fall in, not one point of it: a flat agent trained on it is asked for
/// what the evaluation asks.
pub fn collect_antmaze(
    layout: MazeLayout,
    variant: AntmazeVariant,
    steps: usize,
    seed: u64,
    policy: &mut dyn FnMut(&[f32], [f64; 2]) -> Result<Vec<f32>>,
    progress: &ProgressBar,
) -> Result<Dataset> {
    const EPISODE: usize = 1001;
    const NOISE: f64 = 0.2;
    let name = format!("antmaze-{}", layout.name());
    label_bar(progress, &name);
    let mut env = make(&name)?;
    let grid = layout.grid();
    let frame = MazeFrame::ANTMAZE;
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut target_rng = SmallRng::seed_from_u64(seed ^ 0x7A26_E7C1_D2B4_9F03);
    let mut cols = Columns::new(env.as_ref(), steps, false, true);
    let free = grid.free_cells();
    let mut row = 0;
    let mut episode = 0u64;
    while row < steps {
        check_interrupt(&name, row, steps)?;
        env.reset(crate::env::vector::episode_seed(seed, 0, episode));
        let start = match variant {
            AntmazeVariant::FixedGoal => (1, 1),
            _ => free[rng.random_range(0..free.len())],
        };
        let goal_cell = match variant {
            AntmazeVariant::FixedGoal => layout.antmaze_goal_cell(),
            AntmazeVariant::Diverse => free[rng.random_range(0..free.len())],
            AntmazeVariant::Play => {
                let cells = play_cells(layout);
                cells[rng.random_range(0..cells.len())]
            }
        };
        if start != (1, 1) {
            let (mut q, v) = (env.qpos().to_vec(), env.qvel().to_vec());
            let c = frame.cell_center(start);
            q[0] += c[0];
            q[1] += c[1];
            env.reset_to_state(&q, &v)?;
        }
        let goal = AntMaze::eval_goal_at(goal_cell, &mut rng);
        let target = match variant {
            AntmazeVariant::FixedGoal => goal,
            _ => AntMaze::eval_goal(layout, &mut target_rng),
        };
        env.set_desired_goal(&[goal[0] as f32, goal[1] as f32])?;
        let mut waypoints = MazeWaypoints::new(&grid, frame, goal);
        let mut obs = vec![0.0f32; env.spec().obs_dim];
        env.observe(&mut obs);
        for t in 0..EPISODE.min(steps - row) {
            let waypoint = waypoints.next([obs[0] as f64, obs[1] as f64], start, &mut rng);
            let mut action = policy(&obs, waypoint)?;
            for x in &mut action {
                *x = (*x as f64 + NOISE * gaussian(&mut rng)).clamp(-1.0, 1.0) as f32;
            }
            cols.push_state(env.as_ref(), &obs);
            let s = env.step(&action)?;
            let reached = ((s.obs[0] as f64 - target[0]).powi(2)
                + (s.obs[1] as f64 - target[1]).powi(2))
            .sqrt()
                <= crate::env::antmaze::SUCCESS_RADIUS;
            cols.actions.extend_from_slice(&action);
            cols.rewards.push(if reached { 1.0 } else { 0.0 });
            cols.terminals.push(reached);
            cols.timeouts.push(t + 1 == EPISODE || row + 1 == steps);
            cols.goals
                .as_mut()
                .unwrap()
                .extend_from_slice(&[goal[0] as f32, goal[1] as f32]);
            obs = s.obs;
            row += 1;
            progress.inc(1);
        }
        episode += 1;
    }
    cols.finish(&format!(
        "subgoal collect {name} ({variant:?}, seed {seed}; rewards: a drawn evaluation target per episode)"
    ))
}

/// Builds a D4RL-layout dataset from several env copies stepped side by side (an online
/// run's experience): each copy's steps go to its own open episode, and a finished episode is
/// appended whole, so the rows of every episode stay contiguous as D4RL's files have them.
/// `finish` closes the episodes still open as time-limit ends.
#[derive(Debug, Clone)]
pub struct TrajectoryRecorder {
    obs_dim: usize,
    act_dim: usize,
    open: Vec<Columns>,
    done: Columns,
}

impl TrajectoryRecorder {
    pub fn new(copies: usize, obs_dim: usize, act_dim: usize) -> Self {
        let empty = || Columns::empty(obs_dim, act_dim);
        Self {
            obs_dim,
            act_dim,
            open: (0..copies).map(|_| empty()).collect(),
            done: empty(),
        }
    }

    /// Continues a recording saved by [`TrajectoryRecorder::snapshot`], for `copies` env
    /// copies. `open`: the row counts of the copies' episodes in flight, which the snapshot
    /// closed (as time-limit ends, appended in copy order) and which go on now; `None` where
    /// the copies start fresh episodes, so the closed ones stay closed.
    pub fn resume(recorded: Dataset, copies: usize, open: Option<&[usize]>) -> Result<Self> {
        let (o, a) = (recorded.obs_dim(), recorded.act_dim());
        let source = recorded.origin().display().to_string();
        let parts = recorded.into_parts();
        let next_obs = parts.next_observations.ok_or_else(|| Error::DataConfig {
            key: "next_observations".into(),
            message: format!("{source} has no next_observations, which a recording keeps"),
            fix: "resume only from a replay.hdf5 that the run itself wrote".into(),
        })?;
        let mut done = Columns::empty(o, a);
        done.obs = parts.observations.into_vec();
        done.next_obs = Some(next_obs.into_vec());
        done.actions = parts.actions.into_vec();
        (done.rewards, done.terminals, done.timeouts) =
            (parts.rewards, parts.terminals, parts.timeouts);
        let mut recorder = Self::new(copies, o, a);
        if let Some(lengths) = open {
            let held = done.rewards.len();
            let in_flight: usize = lengths.iter().sum();
            if lengths.len() != copies || in_flight > held {
                return Err(Error::DataConfig {
                    key: "timeouts".into(),
                    message: format!(
                        "{source}: {in_flight} rows of {} episodes in flight do not fit its \
                         {held} rows for {copies} env copies",
                        lengths.len()
                    ),
                    fix: "resume only from a replay.hdf5 that the run itself wrote, with \
                          the checkpoint it was saved with"
                        .into(),
                });
            }
            // Last copy first: its rows are the last ones.
            for (i, &rows) in lengths.iter().enumerate().rev() {
                let mut episode = done.split_off_rows(rows);
                // The snapshot marked the end of each open episode as a time limit; an
                // episode in flight had neither ended nor timed out.
                if let Some(t) = episode.timeouts.last_mut() {
                    if !*t {
                        return Err(Error::DataConfig {
                            key: "timeouts".into(),
                            message: format!(
                                "{source}: the episode in flight of env copy {i} ({rows} rows) \
                                 does not end where the checkpoint's snapshot closed it"
                            ),
                            fix: "resume only from a replay.hdf5 that the run itself wrote, \
                                  with the checkpoint it was saved with"
                                .into(),
                        });
                    }
                    *t = false;
                }
                recorder.open[i] = episode;
            }
        }
        recorder.done = done;
        Ok(recorder)
    }

    /// Rows recorded so far (finished episodes and open ones).
    pub fn len(&self) -> usize {
        self.done.rewards.len() + self.open.iter().map(|c| c.rewards.len()).sum::<usize>()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// One step of copy `i`: (s, a, r, s') and how it ended.
    pub fn push(
        &mut self,
        i: usize,
        obs: &[f32],
        action: &[f32],
        next_obs: &[f32],
        out: StepOutcome,
    ) {
        assert_eq!((obs.len(), action.len()), (self.obs_dim, self.act_dim));
        let c = &mut self.open[i];
        c.obs.extend_from_slice(obs);
        c.actions.extend_from_slice(action);
        c.rewards.push(out.reward);
        c.next_obs
            .as_mut()
            .expect("recorder columns keep s'")
            .extend_from_slice(next_obs);
        c.terminals.push(out.terminated);
        c.timeouts.push(out.truncated && !out.terminated);
        if out.terminated || out.truncated {
            self.close(i);
        }
    }

    fn close(&mut self, i: usize) {
        let c = std::mem::replace(
            &mut self.open[i],
            Columns::empty(self.obs_dim, self.act_dim),
        );
        self.done.append(c);
    }

    /// The dataset so far, without ending the recording (for checkpoints).
    pub fn snapshot(&self, origin: &str) -> Result<Dataset> {
        self.clone().finish(origin)
    }

    /// The dataset, open episodes closed as time-limit ends (their last row a timeout).
    pub fn finish(mut self, origin: &str) -> Result<Dataset> {
        for i in 0..self.open.len() {
            if let Some(t) = self.open[i].timeouts.last_mut() {
                *t = true;
                self.close(i);
            }
        }
        self.done.finish(origin)
    }
}
