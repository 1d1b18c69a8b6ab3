//! The HiGOC comparison report: one table (success rate, normalised score, episode wall time,
//! plans per episode), `report.json`, `report.md`, and maze path plots in the style of seed
//! 000's Figures 9–11 (trajectory, every planned subgoal, the goal).

use super::control::{EpisodeTrace, MethodResult};
use crate::env::maze::{MazeFrame, MazeLayout};
use crate::error::Result;
use crate::files::write_atomic;
use crate::report::canvas::Canvas;
use crate::report::table::Table;
use crate::tour::draw_maze;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Which flat baseline a report's `flat` row is (seed 000's margins are taken against the
/// other one).
pub const FLAT_BASELINE_NOTE: &str = "`flat` is the goal-conditioned low level alone, given \
the goal. The baseline a HiGOC − flat margin is taken against (seed 000's Table 5 columns) is \
the flat agent trained on the task's own reward, a separate run: configs/<maze>/iql.toml or \
td3_bc.toml.";

/// One row of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct ReportRow {
    pub method: &'static str,
    pub episodes: usize,
    pub success_rate: f64,
    pub normalized_score: Option<f64>,
    pub normalized_score_std: Option<f64>,
    pub return_mean: f64,
    pub episode_wall_s: f64,
    pub plans_per_episode: f64,
}

impl From<&MethodResult> for ReportRow {
    fn from(r: &MethodResult) -> Self {
        Self {
            method: r.method.name(),
            episodes: r.episodes,
            success_rate: r.success_rate,
            normalized_score: r.normalized_score,
            normalized_score_std: r.normalized_score_std,
            return_mean: r.return_mean,
            episode_wall_s: r.episode_wall_s,
            plans_per_episode: r.plans_per_episode,
        }
    }
}

/// The `method` of a report's task-trained baseline row (`plan --baseline RUN`).
pub const TASK_TRAINED: &str = "task-trained";

/// Everything `report.json` records.
#[derive(Debug, Clone, Serialize)]
pub struct PlanReport {
    pub env: String,
    pub low_level: String,
    pub seed: u64,
    pub planner_backend: String,
    pub rows: Vec<ReportRow>,
    /// The flat agent trained on the task's own reward (`plan --baseline RUN`): its run and
    /// agent; its results are the [`TASK_TRAINED`] row, the one margins are taken against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<BaselineRun>,
    #[serde(skip)]
    pub results: Vec<MethodResult>,
    /// Where `plan` wrote it (empty until written).
    #[serde(skip)]
    pub folder: PathBuf,
}

/// Where a report's task-trained baseline came from.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineRun {
    pub run: String,
    pub agent: String,
}

impl PlanReport {
    /// Adds the task-trained baseline's evaluation as the [`TASK_TRAINED`] row.
    pub fn with_baseline(
        mut self,
        run: &Path,
        agent: &str,
        eval: &crate::eval::EvalReport,
    ) -> Self {
        self.rows.push(ReportRow {
            method: TASK_TRAINED,
            episodes: eval.episodes,
            success_rate: eval.success_rate.unwrap_or(f64::NAN),
            normalized_score: eval.score_mean,
            normalized_score_std: eval.score_std,
            return_mean: eval.return_mean,
            // Its episodes run side by side on the env copies: no per-episode wall time.
            episode_wall_s: f64::NAN,
            plans_per_episode: 0.0,
        });
        self.baseline = Some(BaselineRun {
            run: run.display().to_string(),
            agent: agent.to_string(),
        });
        self
    }

    /// Each method's normalised-score margin over the task-trained baseline, where there is
    /// one: `(method, method − baseline)`.
    pub fn margins(&self) -> Vec<(&'static str, f64)> {
        let Some(base) = self
            .rows
            .iter()
            .find(|r| r.method == TASK_TRAINED)
            .and_then(|r| r.normalized_score)
        else {
            return Vec::new();
        };
        self.rows
            .iter()
            .filter(|r| r.method != TASK_TRAINED)
            .filter_map(|r| Some((r.method, r.normalized_score? - base)))
            .collect()
    }

    /// The sentence under a table that names the baseline behind its margins.
    pub fn margins_text(&self) -> Option<String> {
        let b = self.baseline.as_ref()?;
        let list: Vec<String> = self
            .margins()
            .iter()
            .map(|(m, d)| format!("{m} {d:+.1}"))
            .collect();
        Some(format!(
            "Margins in normalised score against the task-trained flat `{}` ({}): {}.",
            b.agent,
            b.run,
            list.join(", ")
        ))
    }

    pub fn new(
        env: &str,
        low_level: &str,
        seed: u64,
        planner_backend: &str,
        results: Vec<MethodResult>,
    ) -> Self {
        Self {
            env: env.to_string(),
            low_level: low_level.to_string(),
            seed,
            planner_backend: planner_backend.to_string(),
            rows: results.iter().map(ReportRow::from).collect(),
            baseline: None,
            results,
            folder: PathBuf::new(),
        }
    }

    pub fn table(&self) -> Table {
        let mut t = Table::new([
            "method",
            "episodes",
            "success",
            "normalized score",
            "episode wall s",
            "plans/episode",
        ]);
        for r in &self.rows {
            t.row([
                r.method.to_string(),
                r.episodes.to_string(),
                format!("{:.0}%", 100.0 * r.success_rate),
                match (r.normalized_score, r.normalized_score_std) {
                    (Some(m), Some(s)) => format!("{m:.1} ± {s:.1}"),
                    _ => "-".into(),
                },
                if r.episode_wall_s.is_finite() {
                    format!("{:.3}", r.episode_wall_s)
                } else {
                    "-".into()
                },
                format!("{:.1}", r.plans_per_episode),
            ]);
        }
        t
    }

    /// Writes `report.json`, `report.md` and (maze envs) `paths/*.png` for the first
    /// `plots_per_method` episodes of each method. Returns the files written.
    pub fn write(&self, out: &Path, plots_per_method: usize) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(out).map_err(|e| crate::Error::Io {
            path: out.to_path_buf(),
            source: e,
        })?;
        let mut files = Vec::new();
        let json = out.join("report.json");
        let text = serde_json::to_string_pretty(self).expect("plain data");
        write_atomic(&json, text.as_bytes())?;
        files.push(json);
        let plots = self.write_plots(&out.join("paths"), plots_per_method)?;
        let md = out.join("report.md");
        let mut doc = format!(
            "# HiGOC on {}\n\nLow level: `{}`; planner backend: `{}`; seed {}.\n\n{}\n{}\n",
            self.env,
            self.low_level,
            self.planner_backend,
            self.seed,
            self.table().render(),
            match self.margins_text() {
                Some(m) => format!("{m}\n\n{FLAT_BASELINE_NOTE}"),
                None => FLAT_BASELINE_NOTE.to_string(),
            }
        );
        if !plots.is_empty() {
            doc.push_str(
                "\nPath plots (blue: trajectory, orange: planned subgoals, red: goal):\n\n",
            );
            for p in &plots {
                let rel = p.strip_prefix(out).unwrap_or(p);
                doc.push_str(&format!("![{}]({})\n", rel.display(), rel.display()));
            }
        }
        write_atomic(&md, doc.as_bytes())?;
        files.push(md);
        files.extend(plots);
        Ok(files)
    }

    fn write_plots(&self, dir: &Path, per_method: usize) -> Result<Vec<PathBuf>> {
        let Some((layout, frame)) = maze_of(&self.env) else {
            return Ok(Vec::new());
        };
        let mut files = Vec::new();
        for r in &self.results {
            for trace in r.traces.iter().take(per_method) {
                let canvas = path_plot(layout, frame, trace);
                std::fs::create_dir_all(dir).map_err(|e| crate::Error::Io {
                    path: dir.to_path_buf(),
                    source: e,
                })?;
                let path = dir.join(format!("{}_episode{}.png", r.method.name(), trace.episode));
                canvas.save_png(&path)?;
                files.push(path);
            }
        }
        Ok(files)
    }
}

/// The maze layout and frame of a maze env name.
pub fn maze_of(env: &str) -> Option<(MazeLayout, MazeFrame)> {
    if let Some(l) = env.strip_prefix("maze2d-") {
        return MazeLayout::from_name(l).map(|m| (m, MazeFrame::MAZE2D));
    }
    let l = env.strip_prefix("antmaze-")?;
    let l = l.split('-').next()?;
    MazeLayout::from_name(l).map(|m| (m, MazeFrame::ANTMAZE))
}

/// The trajectory (blue), every planned subgoal (orange; each plan's first subgoal, the one
/// the low level followed, darker) and the goal (red).
pub fn path_plot(layout: MazeLayout, frame: MazeFrame, trace: &EpisodeTrace) -> Canvas {
    let xy = |v: &[f32]| [v[0] as f64, v[1] as f64];
    let gd = trace.goal.len();
    let path: Vec<[f64; 2]> = trace.path.chunks(gd).map(xy).collect();
    let grid = layout.grid();
    let mut canvas = draw_maze(&grid, frame, &path, xy(&trace.goal));
    let to_px = crate::tour::maze_pixel(frame);
    for plan in &trace.plans {
        for (i, sg) in plan.subgoals.chunks(gd).enumerate() {
            let (x, y) = to_px(xy(sg));
            let (radius, color) = if i == 0 {
                (5.0, [200, 100, 0])
            } else {
                (3.0, [250, 170, 60])
            };
            canvas.disc(x, y, radius, color);
        }
    }
    canvas
}

/// `subgoal plan` on a `--seeds` folder: every member's comparison (each on its own seed's
/// episodes unless `--seed` fixes them for all, as `plan` on that member gives it) and, per
/// method, the mean ± std over seeds of
/// the members' success rates and normalised scores.
#[derive(Debug, Clone, Serialize)]
pub struct PlanSeedsReport {
    /// (seed, its report), by seed.
    pub members: Vec<(u64, PlanReport)>,
    pub over_seeds: Vec<MethodOverSeeds>,
    /// Where `plan` wrote it (empty until written).
    #[serde(skip)]
    pub folder: PathBuf,
}

/// One method over a `--seeds` run's members.
#[derive(Debug, Clone, Serialize)]
pub struct MethodOverSeeds {
    pub method: &'static str,
    pub seeds: usize,
    /// (mean, std) over seeds of each seed's success rate.
    pub success_rate: (f64, f64),
    pub normalized_score: Option<(f64, f64)>,
    pub plans_per_episode: f64,
}

impl PlanSeedsReport {
    pub fn new(members: Vec<(u64, PlanReport)>) -> Self {
        let methods: Vec<&'static str> = members
            .first()
            .map(|(_, r)| r.rows.iter().map(|row| row.method).collect())
            .unwrap_or_default();
        let over_seeds = methods
            .into_iter()
            .map(|method| {
                let rows: Vec<&ReportRow> = members
                    .iter()
                    .filter_map(|(_, r)| r.rows.iter().find(|row| row.method == method))
                    .collect();
                let over = |f: &dyn Fn(&ReportRow) -> Option<f64>| {
                    let xs: Option<Vec<f64>> = rows.iter().map(|r| f(r)).collect();
                    xs.filter(|x| !x.is_empty())
                        .map(|x| crate::eval::mean_std(&x))
                };
                MethodOverSeeds {
                    method,
                    seeds: rows.len(),
                    success_rate: over(&|r| Some(r.success_rate)).unwrap_or((f64::NAN, f64::NAN)),
                    normalized_score: over(&|r| r.normalized_score),
                    plans_per_episode: over(&|r| Some(r.plans_per_episode))
                        .map_or(f64::NAN, |m| m.0),
                }
            })
            .collect();
        Self {
            members,
            over_seeds,
            folder: PathBuf::new(),
        }
    }

    /// The margins over seeds: each method's mean normalised score minus the task-trained
    /// baseline's (where `plan --baseline` gave one), named.
    pub fn margins_text(&self) -> Option<String> {
        let b = self.members.first()?.1.baseline.as_ref()?;
        // Members were paired with the baseline's members: name the baseline's folder.
        let run = Path::new(&b.run);
        let folder = match run.file_name().and_then(|n| n.to_str()) {
            Some(n) if n.starts_with("seed-") => run.parent().unwrap_or(run),
            _ => run,
        };
        let base = self
            .over_seeds
            .iter()
            .find(|m| m.method == TASK_TRAINED)?
            .normalized_score?
            .0;
        let list: Vec<String> = self
            .over_seeds
            .iter()
            .filter(|m| m.method != TASK_TRAINED)
            .filter_map(|m| Some(format!("{} {:+.1}", m.method, m.normalized_score?.0 - base)))
            .collect();
        Some(format!(
            "Margins in mean normalised score over seeds against the task-trained flat `{}` \
             ({}): {}.",
            b.agent,
            folder.display(),
            list.join(", ")
        ))
    }

    /// Per method: one row per seed, then the row over seeds.
    pub fn table(&self) -> Table {
        let mut t = Table::new([
            "method",
            "seed",
            "success",
            "normalized score",
            "plans/episode",
        ]);
        let pm = |(m, s): (f64, f64)| format!("{m:.1} ± {s:.1}");
        for m in &self.over_seeds {
            for (seed, r) in &self.members {
                if let Some(row) = r.rows.iter().find(|row| row.method == m.method) {
                    t.row([
                        m.method.to_string(),
                        seed.to_string(),
                        format!("{:.0}%", 100.0 * row.success_rate),
                        row.normalized_score
                            .map_or("-".into(), |x| format!("{x:.1}")),
                        format!("{:.1}", row.plans_per_episode),
                    ]);
                }
            }
            let (sm, ss) = m.success_rate;
            t.row([
                m.method.to_string(),
                format!("{} seeds", m.seeds),
                format!("{:.0}% ± {:.0}%", 100.0 * sm, 100.0 * ss),
                m.normalized_score.map_or("-".into(), pm),
                format!("{:.1}", m.plans_per_episode),
            ]);
        }
        t
    }

    /// Writes `report.json` and `report.md` into `out` (the members' own reports are in
    /// their folders).
    pub fn write(&self, out: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(out).map_err(|e| crate::Error::Io {
            path: out.to_path_buf(),
            source: e,
        })?;
        let json = out.join("report.json");
        let text = serde_json::to_string_pretty(self).expect("plain data");
        write_atomic(&json, text.as_bytes())?;
        let md = out.join("report.md");
        let env = self.members.first().map_or("", |(_, r)| r.env.as_str());
        let doc = format!(
            "# HiGOC on {env} over {} seeds\n\nMean ± std over seeds of each seed's result; \
             every member's own report is in its member folder (`seed-<s>/`, \
             `seed-<s>/plan-<env>/` for another env).\n\n{}\n{}\n",
            self.members.len(),
            self.table().render(),
            self.margins_text()
                .unwrap_or_else(|| FLAT_BASELINE_NOTE.to_string())
        );
        write_atomic(&md, doc.as_bytes())?;
        Ok(vec![json, md])
    }
}
