//! `RUN/run.json`: what made a run folder, for the reader who finds it months later.
//!
//! The project's version and the git commit the binary was built from, then one session
//! per process that trained into the folder (a fresh start, each `--resume`): the command
//! line, the host, the device, wall-clock start and end (UTC, RFC 3339), the seconds it took,
//! and the steps it covered. A session whose `ended` is null was killed before it could say
//! so (SIGKILL, a power cut); its metrics up to the last checkpoint are still the run's.
//! Each `metrics.jsonl` line carries `elapsed_s`, the run's training wall-clock at that
//! line, summed over sessions.

use crate::error::Result;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FILE: &str = "run.json";

/// The git commit `build.rs` found (empty outside a git checkout).
pub const GIT_COMMIT: &str = env!("SUBGOAL_GIT_COMMIT");

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunRecord {
    pub subgoal_version: String,
    pub sessions: Vec<Session>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Session {
    /// The commit of the binary this session ran (`SUBGOAL_GIT_COMMIT` at build time).
    pub git_commit: String,
    pub subgoal_version: String,
    pub command: Vec<String>,
    pub host: String,
    pub device: String,
    pub started: String,
    pub ended: Option<String>,
    pub elapsed_s: Option<f64>,
    pub start_step: u64,
    pub end_step: Option<u64>,
}

/// RFC 3339 UTC time of `secs` since the Unix epoch, to the second.
pub fn rfc3339(secs: f64) -> String {
    let s = secs.max(0.0) as i64;
    let (days, rem) = (s.div_euclid(86_400), s.rem_euclid(86_400));
    // Howard Hinnant's days → civil date, proleptic Gregorian.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// The open session of a training process: written when it starts, completed when dropped.
pub struct SessionLog {
    path: PathBuf,
    record: RunRecord,
    started: std::time::Instant,
    last_step: u64,
}

impl SessionLog {
    /// Starts a session in `run` (its `run.json` kept on a resume, replaced on a fresh start).
    pub fn start(run: &Path, device: &str, start_step: u64, resumed: bool) -> Result<Self> {
        let path = run.join(FILE);
        let version = env!("CARGO_PKG_VERSION").to_string();
        let mut record = resumed
            .then(|| std::fs::read_to_string(&path).ok())
            .flatten()
            .and_then(|t| serde_json::from_str::<RunRecord>(&t).ok())
            .unwrap_or(RunRecord {
                subgoal_version: version.clone(),
                sessions: Vec::new(),
            });
        record.sessions.push(Session {
            git_commit: GIT_COMMIT.to_string(),
            subgoal_version: version,
            command: std::env::args().collect(),
            host: crate::report::host_name(),
            device: device.to_string(),
            started: rfc3339(crate::report::tensorboard::unix_now()),
            ended: None,
            elapsed_s: None,
            start_step,
            end_step: None,
        });
        let log = Self {
            path,
            record,
            started: std::time::Instant::now(),
            last_step: start_step,
        };
        log.save()?;
        Ok(log)
    }

    fn save(&self) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.record).expect("plain data");
        crate::files::write_atomic(&self.path, text.as_bytes())
    }

    /// The latest step this session logged.
    pub fn logged(&mut self, step: u64) {
        self.last_step = self.last_step.max(step);
    }
}

impl Drop for SessionLog {
    fn drop(&mut self) {
        if let Some(s) = self.record.sessions.last_mut() {
            s.ended = Some(rfc3339(crate::report::tensorboard::unix_now()));
            s.elapsed_s = Some(self.started.elapsed().as_secs_f64());
            s.end_step = Some(self.last_step);
        }
        // Nothing to return an error to while dropping; the start was written already.
        let _ = self.save();
    }
}
