//! The environment tour behind `subgoal tour`: a short rollout in every environment, a summary table, and a picture of each maze with the path
//! a scripted controller drove.
//!
//! Locomotion and antmaze use uniform random actions on the vectorised runner; maze2d uses the
//! BFS-waypoint PD controller, so its rows show the goal being reached.

use crate::env::maze::{MazeFrame, MazeGrid, WaypointPd};
use crate::env::vector::VecEnv;
use crate::env::{ENV_NAMES, make};
use crate::error::Result;
use crate::report::canvas::Canvas;
use crate::report::table::Table;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone)]
pub struct TourRow {
    pub env: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub policy: &'static str,
    pub steps: usize,
    pub episodes_ended: usize,
    pub mean_step_reward: f64,
    pub success: Option<bool>,
    pub steps_per_s: f64,
}

#[derive(Debug, Clone)]
pub struct TourReport {
    pub rows: Vec<TourRow>,
    pub pictures: Vec<PathBuf>,
}

impl TourReport {
    pub fn table(&self) -> String {
        let mut t = Table::new([
            "env",
            "obs",
            "act",
            "policy",
            "steps",
            "ended",
            "reward/step",
            "goal reached",
            "steps/s",
        ]);
        for r in &self.rows {
            t.row([
                r.env.to_string(),
                r.obs_dim.to_string(),
                r.act_dim.to_string(),
                r.policy.to_string(),
                r.steps.to_string(),
                r.episodes_ended.to_string(),
                format!("{:.3}", r.mean_step_reward),
                r.success
                    .map_or("-".into(), |s| if s { "yes".into() } else { "no".into() }),
                format!("{:.0}", r.steps_per_s),
            ]);
        }
        t.render()
    }
}

/// Runs the tour: `steps` env steps per environment (at least 1), pictures under `out`.
pub fn run(out: &Path, steps: usize, seed: u64) -> Result<TourReport> {
    if steps == 0 {
        return Err(crate::error::Error::VecEnv(
            "tour --steps 0 takes no step; fix: pass --steps 1 or more".into(),
        ));
    }
    let mut rows = Vec::new();
    let mut pictures = Vec::new();
    for &name in ENV_NAMES {
        let (row, trail) = if name.starts_with("maze2d") {
            scripted_maze2d(name, steps, seed)?
        } else {
            random_rollout(name, steps, seed)?
        };
        if let Some((grid, frame, path, goal)) = trail {
            let file = out.join(format!("{name}.png"));
            draw_maze(&grid, frame, &path, goal).save_png(&file)?;
            pictures.push(file);
        }
        rows.push(row);
    }
    Ok(TourReport { rows, pictures })
}

type Trail = Option<(MazeGrid, MazeFrame, Vec<[f64; 2]>, [f64; 2])>;

fn random_rollout(name: &'static str, steps: usize, seed: u64) -> Result<(TourRow, Trail)> {
    const COPIES: usize = 4;
    let mut venv = VecEnv::new(name, COPIES, 0, seed)?;
    let spec = venv.envs()[0].spec().clone();
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut actions = vec![0.0f32; COPIES * spec.act_dim];
    let (mut ended, mut reward, mut success) = (0, 0.0, false);
    let mut trail = vec![[venv.obs[0] as f64, venv.obs[1] as f64]];
    // The copies step together; the last round counts only the copies that make `steps`.
    let rounds = steps.div_ceil(COPIES);
    let start = Instant::now();
    for round in 0..rounds {
        let counted = (steps - round * COPIES).min(COPIES);
        for (i, a) in actions.iter_mut().enumerate() {
            let d = i % spec.act_dim;
            *a = rng.random_range(spec.action_low[d]..=spec.action_high[d]);
        }
        venv.step(&actions)?;
        for i in 0..counted {
            let o = venv.outcomes[i];
            reward += o.reward as f64;
            ended += venv.done(i) as usize;
            success |= o.success.unwrap_or(false);
        }
        trail.push([venv.obs[0] as f64, venv.obs[1] as f64]);
    }
    let elapsed = start.elapsed().as_secs_f64();
    let total = steps;
    let picture = if name.starts_with("antmaze") {
        let layout = crate::env::maze::MazeLayout::from_name(name.trim_start_matches("antmaze-"))
            .expect("antmaze layout");
        let goal = venv.envs()[0]
            .desired_goal()
            .map(|g| [g[0] as f64, g[1] as f64])
            .unwrap_or_default();
        Some((layout.grid(), MazeFrame::ANTMAZE, trail, goal))
    } else {
        None
    };
    let row = TourRow {
        env: name,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        policy: "random",
        steps: total,
        episodes_ended: ended,
        mean_step_reward: reward / total as f64,
        success: spec.goal.as_ref().map(|_| success),
        steps_per_s: total as f64 / elapsed.max(1e-9),
    };
    Ok((row, picture))
}

fn scripted_maze2d(name: &'static str, steps: usize, seed: u64) -> Result<(TourRow, Trail)> {
    let mut env = make(name)?;
    let spec = env.spec().clone();
    let layout = crate::env::maze::MazeLayout::from_name(name.trim_start_matches("maze2d-"))
        .expect("maze2d layout");
    let driver = WaypointPd::new(layout.grid(), MazeFrame::MAZE2D);
    let goal = env
        .desired_goal()
        .map(|g| [g[0] as f64, g[1] as f64])
        .expect("maze2d has a goal");
    let mut obs = env.reset(seed);
    let mut trail = vec![[obs[0] as f64, obs[1] as f64]];
    let (mut reward, mut success, mut ended, mut taken) = (0.0, false, 0, 0);
    let start = Instant::now();
    for _ in 0..steps {
        let a = driver.action(
            [obs[0] as f64, obs[1] as f64],
            [obs[2] as f64, obs[3] as f64],
            goal,
        );
        let s = env.step(&a)?;
        taken += 1;
        reward += s.reward as f64;
        success |= s.info.success.unwrap_or(false);
        obs = s.obs;
        trail.push([obs[0] as f64, obs[1] as f64]);
        if s.terminated || s.truncated {
            ended += 1;
            break;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let row = TourRow {
        env: name,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        policy: "bfs-waypoint pd",
        steps: taken,
        episodes_ended: ended,
        mean_step_reward: reward / taken.max(1) as f64,
        success: Some(success),
        steps_per_s: taken as f64 / elapsed.max(1e-9),
    };
    Ok((row, Some((layout.grid(), MazeFrame::MAZE2D, trail, goal))))
}

/// Pixels per maze cell in [`draw_maze`] pictures.
const PX: f64 = 48.0;

/// Env coordinates → picture pixels of a [`draw_maze`] picture: column → right, row → down,
/// cell centres at (c + 0.5, r + 0.5)·PX.
pub fn maze_pixel(frame: MazeFrame) -> impl Fn([f64; 2]) -> (f64, f64) {
    move |xy: [f64; 2]| {
        let (a, b) = (
            (xy[0] - frame.origin[0]) / frame.scale,
            (xy[1] - frame.origin[1]) / frame.scale,
        );
        let (row, col) = if frame.x_is_row { (a, b) } else { (b, a) };
        ((col + 0.5) * PX, (row + 0.5) * PX)
    }
}

/// Draws walls, the driven path (blue, start green) and the goal (red).
pub fn draw_maze(grid: &MazeGrid, frame: MazeFrame, path: &[[f64; 2]], goal: [f64; 2]) -> Canvas {
    let (w, h) = (grid.cols * PX as usize, grid.rows * PX as usize);
    let mut canvas = Canvas::new(w, h, [245, 245, 240]);
    for (r, c) in grid.wall_cells() {
        let (x, y) = (c as i64 * PX as i64, r as i64 * PX as i64);
        canvas.fill_rect(x, y, x + PX as i64, y + PX as i64, [110, 80, 50]);
    }
    let to_px = maze_pixel(frame);
    for pair in path.windows(2) {
        canvas.line(to_px(pair[0]), to_px(pair[1]), 3.0, [40, 90, 200]);
    }
    if let Some(&first) = path.first() {
        let (x, y) = to_px(first);
        canvas.disc(x, y, 7.0, [40, 160, 60]);
    }
    let (gx, gy) = to_px(goal);
    // Drawn at the success radius (0.5 in env units).
    canvas.disc(gx, gy, 0.5 / frame.scale * PX, [200, 40, 40]);
    canvas
}

/// The maze picture frame of a maze env name (antmaze-* or maze2d-*, any accepted spelling):
/// its grid, its env → cell frame and its evaluation goal cell's centre; None for other envs.
pub fn maze_picture(env: &str) -> Option<(MazeGrid, MazeFrame, [f64; 2])> {
    use crate::env::maze::MazeLayout;
    let name = crate::env::canonical_name(env)?;
    let (layout, frame, cell) = match name.split_once('-')? {
        ("antmaze", l) => {
            let layout = MazeLayout::from_name(l)?;
            (layout, MazeFrame::ANTMAZE, layout.antmaze_goal_cell())
        }
        ("maze2d", l) => {
            let layout = MazeLayout::from_name(l)?;
            (layout, MazeFrame::MAZE2D, layout.maze2d_goal_cell())
        }
        _ => return None,
    };
    Some((layout.grid(), frame, frame.cell_center(cell)))
}

/// Evaluation episodes over a maze: every episode's xy path (green where it reached the goal,
/// blue where it did not), a dark end marker per failed episode, the start in green and the
/// goal region (the success radius around `goal`) in red.
pub fn draw_paths(
    grid: &MazeGrid,
    frame: MazeFrame,
    paths: &[Vec<[f64; 2]>],
    success: &[bool],
    goal: [f64; 2],
) -> Canvas {
    let mut canvas = draw_maze(grid, frame, &[], goal);
    let to_px = maze_pixel(frame);
    for (k, path) in paths.iter().enumerate() {
        let reached = success.get(k).copied().unwrap_or(false);
        let color = if reached {
            [40, 150, 70]
        } else {
            [40, 90, 200]
        };
        for pair in path.windows(2) {
            canvas.line(to_px(pair[0]), to_px(pair[1]), 1.5, color);
        }
        if let (false, Some(&last)) = (reached, path.last()) {
            let (x, y) = to_px(last);
            canvas.disc(x, y, 3.5, [20, 20, 60]);
        }
    }
    if let Some(&first) = paths.first().and_then(|p| p.first()) {
        let (x, y) = to_px(first);
        canvas.disc(x, y, 6.0, [40, 160, 60]);
    }
    canvas
}

/// A dataset's coverage of a maze: walls, and every row's xy as a pixel shaded by how many
/// rows fell on it (log scale, light blue → dark blue), the evaluation goal in red.
pub fn draw_coverage(grid: &MazeGrid, frame: MazeFrame, xy: &[[f64; 2]], goal: [f64; 2]) -> Canvas {
    let mut canvas = draw_maze(grid, frame, &[], goal);
    let (w, h) = (canvas.width, canvas.height);
    let to_px = maze_pixel(frame);
    let mut counts = vec![0u32; w * h];
    for &p in xy {
        let (x, y) = to_px(p);
        if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
            counts[y as usize * w + x as usize] += 1;
        }
    }
    let top = (*counts.iter().max().unwrap_or(&1)).max(2) as f64;
    for (i, &n) in counts.iter().enumerate() {
        if n > 0 {
            let t = ((n as f64).ln() / top.ln()).clamp(0.0, 1.0);
            let lerp = |a: f64, b: f64| (a + (b - a) * t) as u8;
            let color = [lerp(150.0, 10.0), lerp(190.0, 30.0), lerp(250.0, 120.0)];
            canvas.set((i % w) as i64, (i / w) as i64, color);
        }
    }
    let (gx, gy) = to_px(goal);
    canvas.disc(gx, gy, 0.5 / frame.scale * PX, [200, 40, 40]);
    canvas
}
