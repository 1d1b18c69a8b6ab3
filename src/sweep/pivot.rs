//! `subgoal sweep table DIR... --rows KEY --cols KEY`: one metric of one or more sweeps as a
//! paper-style table, one axis down and one across (agents × datasets, say), each cell the
//! mean ± std over that setting's finished seeds.
//!
//! Axis values are shown short: a path by its file stem, an agent table by its `kind` and the
//! keys it sets (`awr, config.bootstrap_w=0.05`). A cell with fewer finished seeds than the
//! sweep has says how many (`(1/3)`); one with none is `—`. Two settings that land in one
//! cell (another axis varies too) are an error: the table would have to hide one of them.

use super::report::{SettingRow, SweepReport};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// One cell: the metric over a setting's finished seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub mean: f64,
    pub std: f64,
    pub seeds_done: usize,
    pub seeds_total: usize,
}

#[derive(Clone, Debug)]
pub struct PivotTable {
    pub metric: String,
    pub row_key: String,
    pub col_key: String,
    pub rows: Vec<String>,
    pub cols: Vec<String>,
    /// `cells[r][c]`.
    pub cells: Vec<Vec<Option<Cell>>>,
}

/// A short label for an axis value (see the module docs).
pub fn value_label(v: &serde_json::Value) -> String {
    fn leaves(prefix: &str, v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    leaves(&key, x, out);
                }
            }
            other => out.push(format!("{prefix}={}", value_label(other))),
        }
    }
    match v {
        serde_json::Value::String(s) if s.contains('/') => Path::new(s)
            .file_stem()
            .map_or_else(|| s.clone(), |f| f.to_string_lossy().into_owned()),
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Object(m) => {
            let mut parts = Vec::new();
            if let Some(serde_json::Value::String(kind)) = m.get("kind") {
                parts.push(kind.clone());
            }
            for (k, x) in m.iter().filter(|(k, _)| *k != "kind") {
                leaves(k, x, &mut parts);
            }
            parts.join(", ")
        }
        other => other.to_string(),
    }
}

fn table_err(dir: &Path, message: String, fix: &str) -> Error {
    Error::Sweep {
        message: format!("{}: {message}", dir.display()),
        fix: fix.into(),
    }
}

/// Pivots `metric` of the reports' settings by the `row_key` and `col_key` axes.
pub fn pivot(
    reports: &[(PathBuf, SweepReport)],
    row_key: &str,
    col_key: &str,
    metric: &str,
) -> Result<PivotTable> {
    let first_dir = reports
        .first()
        .map_or_else(PathBuf::new, |(d, _)| d.clone());
    let all: Vec<(&PathBuf, &SettingRow)> = reports
        .iter()
        .flat_map(|(d, r)| r.rows.iter().map(move |row| (d, row)))
        .collect();
    for key in [row_key, col_key] {
        if !all.iter().any(|(_, r)| r.settings.contains_key(key)) {
            let mut axes: Vec<&str> = all
                .iter()
                .flat_map(|(_, r)| r.settings.keys().map(String::as_str))
                .collect();
            axes.sort_unstable();
            axes.dedup();
            return Err(table_err(
                &first_dir,
                format!("no setting has the axis `{key}`"),
                &format!("choose --rows and --cols from: {}", axes.join(", ")),
            ));
        }
    }
    if !all.iter().any(|(_, r)| r.metrics.contains_key(metric)) {
        let mut metrics: Vec<&str> = all
            .iter()
            .flat_map(|(_, r)| r.metrics.keys().map(String::as_str))
            .collect();
        metrics.sort_unstable();
        metrics.dedup();
        let fix = if metrics.is_empty() {
            "no trial has finished yet: run the sweep first (`subgoal sweep run`)".to_string()
        } else {
            format!("pass --metric one of: {}", metrics.join(", "))
        };
        return Err(table_err(
            &first_dir,
            format!("no finished trial has the metric `{metric}`"),
            &fix,
        ));
    }
    let mut rows: Vec<String> = Vec::new();
    let mut cols: Vec<String> = Vec::new();
    let mut placed: Vec<((usize, usize), &PathBuf, &SettingRow)> = Vec::new();
    for (dir, r) in &all {
        let (Some(rv), Some(cv)) = (r.settings.get(row_key), r.settings.get(col_key)) else {
            continue;
        };
        let index =
            |labels: &mut Vec<String>, label: String| match labels.iter().position(|l| *l == label)
            {
                Some(i) => i,
                None => {
                    labels.push(label);
                    labels.len() - 1
                }
            };
        let at = (
            index(&mut rows, value_label(rv)),
            index(&mut cols, value_label(cv)),
        );
        if let Some((_, other_dir, other)) = placed.iter().find(|(p, _, _)| *p == at) {
            return Err(table_err(
                dir,
                format!(
                    "settings `{}` ({}) and `{}` ({}) share the cell ({}, {})",
                    other.setting,
                    other_dir.display(),
                    r.setting,
                    dir.display(),
                    rows[at.0],
                    cols[at.1]
                ),
                "pivot sweeps in which only the two axes vary (or one axis has one value)",
            ));
        }
        placed.push((at, dir, r));
    }
    let mut cells = vec![vec![None; cols.len()]; rows.len()];
    for ((ri, ci), _, r) in placed {
        cells[ri][ci] = Some(match r.metrics.get(metric) {
            Some(&(mean, std)) => Cell {
                mean,
                std,
                seeds_done: r.seeds_done,
                seeds_total: r.seeds_total,
            },
            None => Cell {
                mean: f64::NAN,
                std: f64::NAN,
                seeds_done: 0,
                seeds_total: r.seeds_total,
            },
        });
    }
    Ok(PivotTable {
        metric: metric.to_string(),
        row_key: row_key.to_string(),
        col_key: col_key.to_string(),
        rows,
        cols,
        cells,
    })
}

impl PivotTable {
    /// A cell as text with `decimals` decimals.
    pub fn cell_text(&self, r: usize, c: usize, decimals: usize) -> String {
        match &self.cells[r][c] {
            None => "—".into(),
            Some(cell) if cell.seeds_done == 0 => "—".into(),
            Some(cell) => {
                let mut text = if cell.seeds_done > 1 {
                    format!("{:.decimals$} ± {:.decimals$}", cell.mean, cell.std)
                } else {
                    format!("{:.decimals$}", cell.mean)
                };
                if cell.seeds_done < cell.seeds_total {
                    text.push_str(&format!(" ({}/{})", cell.seeds_done, cell.seeds_total));
                }
                text
            }
        }
    }

    /// A Markdown table: the row axis down, the column axis across.
    pub fn markdown(&self, decimals: usize) -> String {
        let mut out = format!(
            "| {} \\ {} | {} |\n|---|{}\n",
            self.row_key,
            self.col_key,
            self.cols.join(" | "),
            "---|".repeat(self.cols.len())
        );
        for (r, label) in self.rows.iter().enumerate() {
            let cells: Vec<String> = (0..self.cols.len())
                .map(|c| self.cell_text(r, c, decimals))
                .collect();
            out.push_str(&format!("| {label} | {} |\n", cells.join(" | ")));
        }
        out
    }
}
