//! `subgoal compare`: one series of several runs on one chart (TD3 against HIRO on an env,
//! agents against each other), with a table of where each run ended and its best value.
//!
//! Series are those of [`run_series`] — the names of the PNGs in `RUN/plots/`:
//! `eval_return_mean`, `reward_per_episode`, `episode_return`, `train_<metric>`, …

use super::runner::{io, run_err, run_series, x_axis};
use crate::error::{Error, Result};
use crate::report::plot::{Series, save_chart};
use crate::report::table::Table;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One run's line of the comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Compared {
    pub name: String,
    pub run: PathBuf,
    pub points: usize,
    /// The last point (x, value).
    pub last: (f64, f64),
    /// The largest value and the x where it was first reached.
    pub best: (f64, f64),
}

#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub series: String,
    pub chart: PathBuf,
    pub runs: Vec<Compared>,
}

impl Comparison {
    pub fn table(&self) -> Table {
        let mut t = Table::new(["run", "points", "last at", "last", "best at", "best"]);
        for r in &self.runs {
            t.row([
                r.name.clone(),
                r.points.to_string(),
                format!("{}", r.last.0),
                format!("{:.3}", r.last.1),
                format!("{}", r.best.0),
                format!("{:.3}", r.best.1),
            ]);
        }
        t
    }
}

/// `NAME=DIR`, or a bare `DIR` named by its folder.
pub fn parse_run(arg: &str) -> (String, PathBuf) {
    match arg.split_once('=') {
        Some((name, dir)) if !name.is_empty() && !dir.is_empty() => {
            (name.to_string(), PathBuf::from(dir))
        }
        _ => {
            let dir = PathBuf::from(arg);
            let name = dir
                .file_name()
                .map_or_else(|| arg.to_string(), |n| n.to_string_lossy().into_owned());
            (name, dir)
        }
    }
}

/// Draws `series` of every run into `out` (PNG) and summarises each.
pub fn compare(runs: &[(String, PathBuf)], series: &str, out: &Path) -> Result<Comparison> {
    if runs.is_empty() {
        return Err(run_err(
            out,
            "no runs to compare",
            "pass --run NAME=DIR once per run",
        ));
    }
    let mut curves = Vec::with_capacity(runs.len());
    for (name, dir) in runs {
        if !dir.join("metrics.jsonl").exists() {
            return Err(run_err(
                dir,
                "no metrics.jsonl here",
                "pass run folders written by `subgoal train`",
            ));
        }
        let mut all = run_series(dir)?;
        let Some(points) = all.remove(series).filter(|p| !p.is_empty()) else {
            let names: Vec<&str> = all.keys().map(String::as_str).collect();
            return Err(run_err(
                dir,
                format!("run `{name}` has no series `{series}`"),
                format!("choose --series from: {}", names.join(", ")),
            ));
        };
        curves.push(points);
    }
    let named: Vec<Series<'_>> = runs
        .iter()
        .zip(&curves)
        .map(|((name, _), points)| Series { name, points })
        .collect();
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let title = format!("{series} vs {}", x_axis(series));
    if save_chart(&title, &named, out)?.is_none() {
        return Err(Error::Run {
            path: out.to_path_buf(),
            message: format!("no finite values of `{series}` in any run"),
            fix: "choose another --series".into(),
        });
    }
    let runs = runs
        .iter()
        .zip(&curves)
        .map(|((name, run), points)| {
            let last = *points.last().expect("non-empty");
            // The first point that reaches the largest value.
            let best = points
                .iter()
                .copied()
                .fold(points[0], |b, p| if p.1 > b.1 { p } else { b });
            Compared {
                name: name.clone(),
                run: run.clone(),
                points: points.len(),
                last,
                best,
            }
        })
        .collect();
    Ok(Comparison {
        series: series.to_string(),
        chart: out.to_path_buf(),
        runs,
    })
}
