//! Dataset statistics and the return-filtered "refined dataset" (seed 003 §3.1, Tables 1–2).
//!
//! Seed 003 slices the data into tracks at the episode ends and reports, over per-track
//! returns R_e = Σ_{i in e} r_i: the number of tracks, max, min, mean ("Average") and
//! "Variance". Their Table 1 row (380 tracks, returns 7.25–1306.22, mean 619.39, "variance"
//! 305.72) can only be a standard deviation (a variance of returns spread over 1300 would be
//! ~10⁵), so both are reported here: variance = (1/n)·Σ(R_e − mean)² (population, numpy's
//! default) and std = √variance. Tracks here are D4RL episodes (ends at
//! `terminals | timeouts`, plus the final unterminated tail).
//!
//! Refined dataset: "dropping bad tracks", i.e. keeping whole episodes with return >= the
//! q-quantile of episode returns. The quantile is numpy's default (linear interpolation
//! between order statistics: position q·(n−1)).

use super::dataset::Dataset;
use super::{d4rl, minari};
use crate::error::{Error, Result};
use crate::report::table::Table;
use std::fmt;
use std::path::{Path, PathBuf};

/// Seed 003 Table 1 over episode returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReturnStats {
    pub episodes: usize,
    pub max: f64,
    pub min: f64,
    pub mean: f64,
    /// Population variance (ddof = 0).
    pub variance: f64,
    pub std: f64,
}

/// Everything `subgoal dataset info` prints.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStats {
    pub rows: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Rows in the D4RL transition view.
    pub transitions: usize,
    pub terminals: usize,
    pub timeouts: usize,
    /// Whether the data ends in an unterminated episode.
    pub has_tail: bool,
    pub returns: ReturnStats,
    pub min_length: usize,
    pub max_length: usize,
    pub mean_length: f64,
    pub reward_sum: f64,
}

/// Return (f64 sum of rewards) of every episode, in order.
pub fn episode_returns(ds: &Dataset) -> Vec<f64> {
    let r = ds.rewards();
    ds.episodes()
        .iter()
        .map(|e| r[e.start..e.end].iter().map(|&x| x as f64).sum())
        .collect()
}

/// Table 1 statistics of `returns` (non-empty).
pub fn return_stats(returns: &[f64]) -> ReturnStats {
    let n = returns.len();
    let mean = returns.iter().sum::<f64>() / n as f64;
    let variance = returns.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n as f64;
    ReturnStats {
        episodes: n,
        max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        min: returns.iter().copied().fold(f64::INFINITY, f64::min),
        mean,
        variance,
        std: variance.sqrt(),
    }
}

pub fn dataset_stats(ds: &Dataset) -> DatasetStats {
    let returns = episode_returns(ds);
    let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.len()).collect();
    DatasetStats {
        rows: ds.len(),
        obs_dim: ds.obs_dim(),
        act_dim: ds.act_dim(),
        transitions: ds.transitions().len(),
        terminals: ds.terminals().iter().filter(|&&t| t).count(),
        timeouts: ds.timeouts().iter().filter(|&&t| t).count(),
        has_tail: ds.episodes().last().is_some_and(|e| e.is_tail()),
        returns: return_stats(&returns),
        min_length: lengths.iter().copied().min().unwrap_or(0),
        max_length: lengths.iter().copied().max().unwrap_or(0),
        mean_length: ds.len() as f64 / lengths.len() as f64,
        reward_sum: returns.iter().sum(),
    }
}

/// The q-quantile of `values` with numpy's default linear interpolation.
pub fn quantile(values: &[f64], q: f64) -> Result<f64> {
    check_quantile(q)?;
    if values.is_empty() {
        return Err(Error::DataConfig {
            key: "quantile".into(),
            message: "no values to take a quantile of".into(),
            fix: "use a dataset with at least one episode".into(),
        });
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Ok(v[lo] + (v[hi] - v[lo]) * (pos - lo as f64))
}

fn check_quantile(q: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&q) {
        return Err(Error::DataConfig {
            key: "quantile".into(),
            message: format!("is {q}, outside [0, 1]"),
            fix: "pass a quantile between 0 (keep all episodes) and 1 (keep the best)".into(),
        });
    }
    Ok(())
}

/// Seed 003's refined dataset: the whole episodes whose return is >= the q-quantile of
/// episode returns, in their original order. `Err` for q outside [0, 1].
pub fn filter_by_return_quantile(ds: &Dataset, q: f64) -> Result<Dataset> {
    Ok(filter_with_threshold(ds, q)?.0)
}

fn filter_with_threshold(ds: &Dataset, q: f64) -> Result<(Dataset, f64)> {
    let returns = episode_returns(ds);
    let threshold = quantile(&returns, q)?;
    let keep: Vec<usize> = returns
        .iter()
        .enumerate()
        .filter(|(_, r)| **r >= threshold)
        .map(|(i, _)| i)
        .collect();
    Ok((ds.select_episodes(&keep)?, threshold))
}

/// Reads a D4RL file, or a Minari dataset folder.
pub fn load_any(path: &Path) -> Result<Dataset> {
    if minari::is_minari(path) {
        minari::load(path)
    } else {
        d4rl::load(path)
    }
}

fn fmt_num(x: f64) -> String {
    format!("{x:.2}")
}

/// The printable report behind `subgoal dataset info FILE`: format, keys, sizes, flag counts,
/// episode lengths and seed 003's Table 1 over episode returns.
pub fn info_report(path: &Path) -> Result<String> {
    let is_minari = minari::is_minari(path);
    let ds = load_any(path)?;
    let s = dataset_stats(&ds);
    let mut out = String::new();
    out.push_str(&format!("dataset: {}\n", path.display()));
    out.push_str(&format!(
        "format: {}\n",
        if is_minari {
            "Minari (flattened to D4RL rows)"
        } else {
            "D4RL HDF5"
        }
    ));
    if let Some(src) = ds.source() {
        out.push_str(&format!("source: {src}\n"));
    }
    if !is_minari {
        let mut keys = Table::new(["key", "shape", "dtype"]);
        for k in d4rl::list_keys(path)? {
            let shape = k
                .shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(" x ");
            keys.row([k.key, format!("({shape})"), k.dtype]);
        }
        out.push_str(&keys.render());
        out.push('\n');
    }
    out.push_str(&format!(
        "rows: {}  obs_dim: {}  act_dim: {}  transitions (D4RL view): {}\n",
        s.rows, s.obs_dim, s.act_dim, s.transitions
    ));
    out.push_str(&format!(
        "terminals: {}  timeouts: {}  final unterminated episode: {}\n",
        s.terminals,
        s.timeouts,
        if s.has_tail { "yes" } else { "no" }
    ));
    out.push_str(&format!(
        "episode length: min {}  max {}  mean {:.1}\n",
        s.min_length, s.max_length, s.mean_length
    ));
    let r = s.returns;
    let mut t = Table::new([
        "Indicators",
        "Number",
        "Max return",
        "Min return",
        "Average",
        "Variance",
        "Std",
    ]);
    t.row([
        "Statistics".to_string(),
        r.episodes.to_string(),
        fmt_num(r.max),
        fmt_num(r.min),
        fmt_num(r.mean),
        fmt_num(r.variance),
        fmt_num(r.std),
    ]);
    out.push_str("episode returns (seed 003 Table 1; its \"Variance\" matches the Std column):\n");
    out.push_str(&t.render());
    out.push('\n');
    Ok(out)
}

/// What `subgoal dataset filter` did.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub quantile: f64,
    /// Episodes with return >= this were kept.
    pub threshold: f64,
    pub episodes_before: usize,
    pub episodes_after: usize,
    /// Episodes whose return equals the threshold exactly (all kept: many ties there make a
    /// filter keep more than the quantile suggests).
    pub at_threshold: usize,
    pub rows_before: usize,
    pub rows_after: usize,
    pub returns_before: ReturnStats,
    pub returns_after: ReturnStats,
}

impl fmt::Display for FilterSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "kept {} of {} episodes ({} of {} rows) with return >= {:.2} (quantile {})",
            self.episodes_after,
            self.episodes_before,
            self.rows_after,
            self.rows_before,
            self.threshold,
            self.quantile
        )?;
        let mut t = Table::new(["returns", "Number", "Max", "Min", "Average", "Std"]);
        for (name, r) in [
            ("before", self.returns_before),
            ("after", self.returns_after),
        ] {
            t.row([
                name.to_string(),
                r.episodes.to_string(),
                fmt_num(r.max),
                fmt_num(r.min),
                fmt_num(r.mean),
                fmt_num(r.std),
            ]);
        }
        writeln!(f, "{}", t.render())?;
        write!(f, "wrote {}", self.output.display())
    }
}

/// Reads `input` (D4RL file or Minari folder), keeps the episodes with return >= the
/// `quantile`-quantile, and writes them to `output` as a D4RL file (atomically).
pub fn filter_file(input: &Path, output: &Path, quantile: f64) -> Result<FilterSummary> {
    check_quantile(quantile)?;
    // The same file under another spelling (`./a.hdf5`, an absolute path, a link) too.
    let same = |a: &Path, b: &Path| match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    if same(input, output) {
        return Err(Error::DataConfig {
            key: "output".into(),
            message: format!("is the input file {}", input.display()),
            fix: "write the refined dataset to a new file".into(),
        });
    }
    let ds = load_any(input)?;
    let (kept, threshold) = filter_with_threshold(&ds, quantile)?;
    let returns_before = episode_returns(&ds);
    let at_threshold = returns_before.iter().filter(|&&r| r == threshold).count();
    let mut source = format!(
        "subgoal dataset filter --quantile {quantile} {}",
        input.display()
    );
    if let Some(orig) = ds.source() {
        source.push_str(&format!(" (from: {orig})"));
    }
    d4rl::save(output, &kept, &source)?;
    Ok(FilterSummary {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        quantile,
        threshold,
        episodes_before: ds.episodes().len(),
        episodes_after: kept.episodes().len(),
        at_threshold,
        rows_before: ds.len(),
        rows_after: kept.len(),
        returns_before: return_stats(&returns_before),
        returns_after: return_stats(&episode_returns(&kept)),
    })
}
