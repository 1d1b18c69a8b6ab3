//! `subgoal sweep report DIR`: one row per setting (mean ± std over its finished seeds, how
//! many seeds), the best setting by the spec's metric marked, what is missing and why, as a
//! table (`report.md`), `report.csv` and `report.json`, plus one plot per numeric swept
//! parameter (`plots/<key>.png`: the metric's mean over the settings with each value).

use super::{Sweep, TrialState};
use crate::error::Result;
use crate::eval::mean_std;
use crate::files::write_atomic;
use crate::report::table::Table;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Debug, Clone, Serialize)]
pub struct SettingRow {
    pub setting_id: String,
    pub setting: String,
    pub settings: BTreeMap<String, serde_json::Value>,
    pub seeds_done: usize,
    pub seeds_total: usize,
    /// metric → (mean, std) over finished seeds.
    pub metrics: BTreeMap<String, (f64, f64)>,
    pub best: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Missing {
    pub id: String,
    pub setting: String,
    pub seed: u64,
    /// "failed after N attempts: …", "interrupted or failed (N attempts so far): …", "not run".
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct SweepReport {
    pub metric: String,
    pub rows: Vec<SettingRow>,
    pub missing: Vec<Missing>,
}

pub fn build(sweep: &Sweep) -> SweepReport {
    let metric = sweep.spec.spec.metric.clone();
    let mut rows: BTreeMap<String, SettingRow> = BTreeMap::new();
    let mut values: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    let mut order = Vec::new();
    let mut missing = Vec::new();
    for t in &sweep.trials {
        let sid = t.setting_id();
        let row = rows.entry(sid.clone()).or_insert_with(|| {
            order.push(sid.clone());
            SettingRow {
                setting_id: sid.clone(),
                setting: t.label(),
                settings: t
                    .settings
                    .iter()
                    .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default()))
                    .collect(),
                seeds_done: 0,
                seeds_total: 0,
                metrics: BTreeMap::new(),
                best: false,
            }
        });
        row.seeds_total += 1;
        match sweep.state(t) {
            TrialState::Done(r) => {
                row.seeds_done += 1;
                for (k, v) in r.metrics {
                    values
                        .entry(sid.clone())
                        .or_default()
                        .entry(k)
                        .or_default()
                        .push(v);
                }
            }
            TrialState::Failed(a) => missing.push(Missing {
                id: t.id.clone(),
                setting: t.label(),
                seed: t.seed,
                reason: format!(
                    "failed after {} attempts: {}",
                    a.attempts,
                    a.last_error.unwrap_or_default()
                ),
            }),
            TrialState::Pending(a) => missing.push(Missing {
                id: t.id.clone(),
                setting: t.label(),
                seed: t.seed,
                reason: if a.attempts == 0 {
                    "not run".into()
                } else {
                    format!(
                        "interrupted or failed ({} attempts so far): {}",
                        a.attempts,
                        a.last_error
                            .unwrap_or_else(|| "no error recorded (killed?)".into())
                    )
                },
            }),
        }
    }
    for (sid, metrics) in values {
        let row = rows.get_mut(&sid).expect("row exists");
        row.metrics = metrics
            .into_iter()
            .map(|(k, v)| (k, mean_std(&v)))
            .collect();
    }
    let mut rows: Vec<SettingRow> = order
        .into_iter()
        .map(|sid| rows.remove(&sid).expect("row exists"))
        .collect();
    if let Some(best) = rows
        .iter_mut()
        .filter(|r| r.metrics.contains_key(&metric))
        .max_by(|a, b| a.metrics[&metric].0.total_cmp(&b.metrics[&metric].0))
    {
        best.best = true;
    }
    SweepReport {
        metric,
        rows,
        missing,
    }
}

impl SweepReport {
    /// Metric names present in any row, the ranking metric first.
    fn metric_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .rows
            .iter()
            .flat_map(|r| r.metrics.keys().cloned())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .filter(|n| *n != self.metric)
            .collect();
        names.insert(0, self.metric.clone());
        names
    }

    /// What a reader must know to compare the rows: for HiGOC trials (`flat.*` metrics), which
    /// flat agent `flat` is and which baseline a margin is taken against.
    pub fn note(&self) -> Option<&'static str> {
        self.metric_names()
            .iter()
            .any(|n| n.starts_with("flat."))
            .then_some(crate::higoc::report::FLAT_BASELINE_NOTE)
    }

    pub fn table(&self) -> Table {
        let names = self.metric_names();
        let mut header = vec!["".to_string(), "setting".into(), "seeds".into()];
        header.extend(names.iter().cloned());
        let mut t = Table::new(header);
        for r in &self.rows {
            let mut cells = vec![
                if r.best { "★".into() } else { String::new() },
                r.setting.clone(),
                format!("{}/{}", r.seeds_done, r.seeds_total),
            ];
            for n in &names {
                cells.push(
                    r.metrics
                        .get(n)
                        .map_or("-".into(), |(m, s)| format!("{m:.3} ± {s:.3}")),
                );
            }
            t.row(cells);
        }
        t
    }

    fn csv(&self) -> String {
        let names = self.metric_names();
        let keys: Vec<String> = self
            .rows
            .first()
            .map(|r| r.settings.keys().cloned().collect())
            .unwrap_or_default();
        let mut out = String::from("setting_id,best,seeds_done,seeds_total");
        for k in &keys {
            out.push_str(&format!(",{k}"));
        }
        for n in &names {
            out.push_str(&format!(",{n}_mean,{n}_std"));
        }
        out.push('\n');
        for r in &self.rows {
            out.push_str(&format!(
                "{},{},{},{}",
                r.setting_id, r.best, r.seeds_done, r.seeds_total
            ));
            for k in &keys {
                out.push_str(&format!(
                    ",{}",
                    r.settings.get(k).map_or(String::new(), |v| v.to_string())
                ));
            }
            for n in &names {
                match r.metrics.get(n) {
                    Some((m, s)) => out.push_str(&format!(",{m},{s}")),
                    None => out.push_str(",,"),
                }
            }
            out.push('\n');
        }
        out
    }

    /// Writes report.md, report.csv, report.json and plots/ into the sweep folder.
    pub fn write(&self, sweep: &Sweep) -> Result<Vec<PathBuf>> {
        let dir = &sweep.dir;
        let mut files = Vec::new();
        let json = dir.join("report.json");
        write_atomic(
            &json,
            serde_json::to_string_pretty(self)
                .expect("plain")
                .as_bytes(),
        )?;
        files.push(json);
        let csv = dir.join("report.csv");
        write_atomic(&csv, self.csv().as_bytes())?;
        files.push(csv);
        let plots = self.write_plots(sweep)?;
        let mut md = format!(
            "# Sweep {}\n\nRanked by `{}` (★ = best mean).\n\n{}\n",
            dir.display(),
            self.metric,
            self.table().render()
        );
        if let Some(note) = self.note() {
            md.push_str(&format!("\n{note}\n"));
        }
        if self.missing.is_empty() {
            md.push_str("\nEvery trial finished.\n");
        } else {
            md.push_str(&format!("\n{} trials missing:\n\n", self.missing.len()));
            for m in &self.missing {
                md.push_str(&format!(
                    "- {} ({}, seed {}): {}\n",
                    m.id, m.setting, m.seed, m.reason
                ));
            }
        }
        for p in &plots {
            let rel = p.strip_prefix(dir).unwrap_or(p);
            md.push_str(&format!("\n![{}]({})\n", rel.display(), rel.display()));
        }
        let md_path = dir.join("report.md");
        write_atomic(&md_path, md.as_bytes())?;
        files.push(md_path);
        files.extend(plots);
        Ok(files)
    }

    /// For each swept key with numeric values: metric mean over the settings at each value.
    fn write_plots(&self, sweep: &Sweep) -> Result<Vec<PathBuf>> {
        let keys: Vec<String> = self
            .rows
            .first()
            .map(|r| r.settings.keys().cloned().collect())
            .unwrap_or_default();
        let mut files = Vec::new();
        for key in keys {
            let mut by_value: BTreeMap<i64, (f64, Vec<f64>)> = BTreeMap::new();
            for r in &self.rows {
                let (Some(x), Some((m, _))) = (
                    r.settings.get(&key).and_then(|v| v.as_f64()),
                    r.metrics.get(&self.metric),
                ) else {
                    continue;
                };
                // Keyed by the value in fixed point so equal floats group together.
                by_value
                    .entry((x * 1e6).round() as i64)
                    .or_insert((x, Vec::new()))
                    .1
                    .push(*m);
            }
            if by_value.len() < 2 {
                continue;
            }
            let points: Vec<(f64, f64)> = by_value
                .values()
                .map(|(x, ms)| (*x, ms.iter().sum::<f64>() / ms.len() as f64))
                .collect();
            let path = sweep
                .dir
                .join("plots")
                .join(format!("{}.png", key.replace(['.', '/'], "_")));
            let title = format!("{} vs {key}", self.metric);
            if crate::report::plot::save_line_chart(&title, &points, &path)?.is_some() {
                files.push(path);
            }
        }
        Ok(files)
    }
}
