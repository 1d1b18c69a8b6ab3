//! `subgoal compare`: one series of several runs on one chart (TD3 against HIRO on an env,
//! agents against each other), with a table of where each run ended and its best value.
//!
//! Series are those of [`run_series`] — the names of the PNGs in `RUN/plots/`:
//! `eval_return_mean`, `reward_per_episode`, `episode_return`, `train_<metric>`, …
//!
//! A `--seeds` run folder (`seed-<s>/` members) is one line: the mean over its members across
//! the x range they all cover, over a band of ± one standard deviation across them
//! ([`mean_over_seeds`]).

use super::runner::{io, member_runs, run_err, run_series, x_axis};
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
    /// The best value and the x where it was first reached: the largest, or for a series
    /// where lower is better ([`lower_is_better`]: losses, errors, distances) the smallest.
    pub best: (f64, f64),
    /// Members averaged (1 for a single run).
    pub seeds: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub series: String,
    pub chart: PathBuf,
    pub runs: Vec<Compared>,
}

/// Series where lower is better, whose best value is their minimum.
pub fn lower_is_better(series: &str) -> bool {
    let s = series.to_ascii_lowercase();
    ["loss", "mse", "error", "kl", "distance", "steps_to_goal"]
        .iter()
        .any(|w| s.contains(w))
}

impl Comparison {
    /// Each run's last value and its best, in columns named for what "best" is here (the
    /// maximum, or the minimum of a lower-is-better series).
    pub fn table(&self) -> Table {
        let (at, best) = if lower_is_better(&self.series) {
            ("min at", "min")
        } else {
            ("best at", "best")
        };
        let mut t = Table::new(["run", "seeds", "points", "last at", "last", at, best]);
        for r in &self.runs {
            t.row([
                r.name.clone(),
                r.seeds.to_string(),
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

/// The mean of `curves` over the x range they all cover, at every x any of them has there,
/// and the band of ± one population standard deviation around it: a `--seeds` run's line. A
/// member without a point at some x is read off the straight line between its neighbours:
/// evaluations and train lines share their steps across seeds and are exact, but episodes end
/// at different env steps in each member (`episode_return`), which would otherwise share
/// almost no x. A repeated x within a curve counts at its first point.
pub fn mean_over_seeds(curves: &[Vec<(f64, f64)>]) -> (Vec<(f64, f64)>, Vec<(f64, f64, f64)>) {
    let ends = |c: &[(f64, f64)]| Some((c.first()?.0, c.last()?.0));
    let Some(ranges) = curves.iter().map(|c| ends(c)).collect::<Option<Vec<_>>>() else {
        return (Vec::new(), Vec::new());
    };
    let lo = ranges.iter().map(|r| r.0).fold(f64::NEG_INFINITY, f64::max);
    let hi = ranges.iter().map(|r| r.1).fold(f64::INFINITY, f64::min);
    let mut xs: Vec<f64> = curves
        .iter()
        .flatten()
        .map(|p| p.0)
        .filter(|&x| lo <= x && x <= hi)
        .collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    // `curve`'s value at x in its range: its first point at x, else on the segment around x.
    let at = |curve: &[(f64, f64)], x: f64| {
        let i = curve.iter().position(|p| p.0 >= x)?;
        let (x1, y1) = curve[i];
        if x1 == x {
            return Some(y1);
        }
        let (x0, y0) = curve[i.checked_sub(1)?];
        Some(y0 + (y1 - y0) * (x - x0) / (x1 - x0))
    };
    let (mut mean, mut band) = (Vec::new(), Vec::new());
    for x in xs {
        let ys: Option<Vec<f64>> = curves.iter().map(|c| at(c, x)).collect();
        if let Some(ys) = ys {
            let (m, sd) = crate::eval::mean_std(&ys);
            mean.push((x, m));
            band.push((x, m - sd, m + sd));
        }
    }
    (mean, band)
}

/// `OUT/plots/<series>.png` of a `--seeds` folder: every series all its members record, as
/// the mean over them over a ± std band ([`mean_over_seeds`]). `train --seeds` draws them
/// once its members are done (each member's own plots are in its folder).
pub fn write_seeds_plots(out: &Path) -> Result<Vec<PathBuf>> {
    let members = member_runs(out);
    let all = members
        .iter()
        .map(|(_, m)| run_series(m))
        .collect::<Result<Vec<_>>>()?;
    let Some(first) = all.first() else {
        return Ok(Vec::new());
    };
    let dir = out.join("plots");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let label = format!("mean of {} seeds", members.len());
    let mut files = Vec::new();
    for name in first.keys() {
        let Some(curves) = all
            .iter()
            .map(|s| s.get(name).cloned())
            .collect::<Option<Vec<_>>>()
        else {
            continue;
        };
        let (mean, band) = mean_over_seeds(&curves);
        let file = dir.join(format!("{name}.png"));
        let title = format!("{name} vs {}", x_axis(name));
        let line = [Series {
            name: &label,
            points: &mean,
            band: &band,
        }];
        if !mean.is_empty() && save_chart(&title, &line, &file)?.is_some() {
            files.push(file);
        }
    }
    Ok(files)
}

/// `series` of one run folder.
fn series_of(name: &str, dir: &Path, series: &str) -> Result<Vec<(f64, f64)>> {
    let mut all = run_series(dir)?;
    all.remove(series).filter(|p| !p.is_empty()).ok_or_else(|| {
        let names: Vec<&str> = all.keys().map(String::as_str).collect();
        run_err(
            dir,
            format!("run `{name}` has no series `{series}`"),
            format!("choose --series from: {}", names.join(", ")),
        )
    })
}

/// One `--run`'s line: its series, or the mean over a `--seeds` folder's members with the
/// ± std band; and how many members went in.
type Curve = (Vec<(f64, f64)>, Vec<(f64, f64, f64)>, usize);

fn run_curve(name: &str, dir: &Path, series: &str) -> Result<Curve> {
    if dir.join("metrics.jsonl").exists() {
        return Ok((series_of(name, dir, series)?, Vec::new(), 1));
    }
    let members = member_runs(dir);
    if members.is_empty() {
        return Err(run_err(
            dir,
            "no metrics.jsonl here (nor seed-<s>/ member runs)",
            "pass run folders written by `subgoal train` (or its --seeds)",
        ));
    }
    let curves = members
        .iter()
        .map(|(_, m)| series_of(name, m, series))
        .collect::<Result<Vec<_>>>()?;
    let (mean, band) = mean_over_seeds(&curves);
    if mean.is_empty() {
        return Err(run_err(
            dir,
            format!("the members of `{name}` share no x value of `{series}`"),
            "compare the members one by one (--run NAME=DIR/seed-<s>)",
        ));
    }
    Ok((mean, band, members.len()))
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
    let lines = runs
        .iter()
        .map(|(name, dir)| run_curve(name, dir, series))
        .collect::<Result<Vec<Curve>>>()?;
    let labels: Vec<String> = runs
        .iter()
        .zip(&lines)
        .map(|((name, _), (_, _, seeds))| match seeds {
            1 => name.clone(),
            n => format!("{name} ({n} seeds)"),
        })
        .collect();
    let named: Vec<Series<'_>> = labels
        .iter()
        .zip(&lines)
        .map(|(name, (points, band, _))| Series { name, points, band })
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
        .zip(&lines)
        .map(|((name, run), (points, _, seeds))| {
            let last = *points.last().expect("non-empty");
            // The first point that reaches the best value.
            let lower = lower_is_better(series);
            let best = points.iter().copied().fold(points[0], |b, p| {
                let better = if lower { p.1 < b.1 } else { p.1 > b.1 };
                if better { p } else { b }
            });
            Compared {
                name: name.clone(),
                run: run.clone(),
                points: points.len(),
                last,
                best,
                seeds: *seeds,
            }
        })
        .collect();
    Ok(Comparison {
        series: series.to_string(),
        chart: out.to_path_buf(),
        runs,
    })
}
