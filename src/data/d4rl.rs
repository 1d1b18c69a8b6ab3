//! D4RL HDF5 files: read and write the exact layout D4RL 1.1 ships.
//!
//! Flat top-level datasets, one row per step (`../shared/reference/d4rl-and-envs.md`):
//! `observations` (N, obs_dim), `actions` (N, act_dim), `rewards` (N,), `terminals` (N,),
//! `timeouts` (N,); optional `next_observations` (N, obs_dim), `infos/goal`, `infos/qpos`,
//! `infos/qvel`; `metadata/*`.
//!
//! Read: float columns may be float32 or float64 (stored as f32 here); flags may be h5py
//! bools (enum int8 FALSE/TRUE) or integers 0/1; optional keys may be missing; other keys
//! (`infos/action_log_probs`, the behaviour policy under `metadata/policy/...`) are ignored,
//! except `metadata/source`, which is kept as [`Dataset::source`]. `timeouts` is required:
//! without it D4RL falls back to counting `max_episode_steps`, which this layer does not
//! guess.
//!
//! Write: float32 columns, h5py-style bool flags (Python reads them as `dtype=bool`),
//! `metadata/source` as a scalar UTF-8 string, contiguous layout (fast to read back). The
//! file is written as `FILE.tmp<pid>` and renamed, so a crash never leaves a half-written
//! file under the final name.

use super::dataset::{Dataset, DatasetParts, Infos, Rows, dataset_err};
use super::h5;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

const FIX_REQUIRED: &str =
    "a D4RL file needs observations, actions, rewards, terminals and timeouts at the top level";

/// One dataset in a file, for `subgoal dataset info`.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyInfo {
    pub key: String,
    pub shape: Vec<usize>,
    /// HDF5 datatype as hdf5-metno names it (`float32`, `bool`, ...).
    pub dtype: String,
}

/// Reads a D4RL file into a validated [`Dataset`].
pub fn load(path: &Path) -> Result<Dataset> {
    let file = h5::open(path)?;
    let rows_of = |key: &str, col: h5::FloatColumn| -> Result<Rows> {
        if col.shape.len() > 2 {
            return Err(dataset_err(
                path,
                key,
                None,
                format!("has shape {:?}, expected [N] or [N, dim]", col.shape),
                "flatten each row to a vector, as D4RL does",
            ));
        }
        let dim = col.dim();
        Ok(Rows::new(col.data, dim))
    };
    let float = |key: &str| -> Result<Rows> {
        let ds = h5::required_dataset(&file, path, key, FIX_REQUIRED)?;
        rows_of(key, h5::read_floats(&ds, path, key)?)
    };
    let optional_float = |key: &str| -> Result<Option<Rows>> {
        match h5::optional_dataset(&file, path, key)? {
            Some(ds) => Ok(Some(rows_of(key, h5::read_floats(&ds, path, key)?)?)),
            None => Ok(None),
        }
    };
    let scalar_per_row = |key: &str, shape: &[usize]| -> Result<()> {
        if shape.len() == 1 || (shape.len() == 2 && shape[1] == 1) {
            Ok(())
        } else {
            Err(dataset_err(
                path,
                key,
                None,
                format!("has shape {shape:?}, expected [N]"),
                "store one value per step",
            ))
        }
    };
    let flags = |key: &str| -> Result<Vec<bool>> {
        let ds = h5::required_dataset(&file, path, key, FIX_REQUIRED)?;
        let (v, shape) = h5::read_flags(&ds, path, key)?;
        scalar_per_row(key, &shape)?;
        Ok(v)
    };

    let observations = float("observations")?;
    let actions = float("actions")?;
    let rewards = float("rewards")?;
    if rewards.dim() != 1 {
        return Err(dataset_err(
            path,
            "rewards",
            None,
            format!("has {} values per row, expected 1", rewards.dim()),
            "store rewards as [N]",
        ));
    }
    let terminals = flags("terminals")?;
    let timeouts = flags("timeouts")?;
    let next_observations = optional_float("next_observations")?;
    let infos = Infos {
        goal: optional_float("infos/goal")?,
        qpos: optional_float("infos/qpos")?,
        qvel: optional_float("infos/qvel")?,
    };
    let source = h5::optional_dataset(&file, path, "metadata/source")
        .ok()
        .flatten()
        .and_then(|ds| h5::read_string(&ds));
    Dataset::new(DatasetParts {
        origin: path.to_path_buf(),
        observations,
        actions,
        rewards: rewards.into_vec(),
        terminals,
        timeouts,
        next_observations,
        infos,
        source,
    })
}

/// Every dataset in the file with its shape and datatype, sorted by key.
pub fn list_keys(path: &Path) -> Result<Vec<KeyInfo>> {
    let file = h5::open(path)?;
    let mut out = Vec::new();
    let mut stack: Vec<(hdf5::Group, String)> = vec![((*file).clone(), String::new())];
    while let Some((group, prefix)) = stack.pop() {
        let names = group.member_names().map_err(|e| {
            dataset_err(
                path,
                &prefix,
                None,
                format!("cannot list: {e}"),
                "re-write the file",
            )
        })?;
        for name in names {
            let key = if prefix.is_empty() {
                name.clone()
            } else {
                format!("{prefix}/{name}")
            };
            if let Ok(g) = group.group(&name) {
                stack.push((g, key));
            } else if let Ok(ds) = group.dataset(&name) {
                let dtype = ds
                    .dtype()
                    .and_then(|t| t.to_descriptor())
                    .map(|d| d.to_string())
                    .unwrap_or_else(|_| "?".into());
                out.push(KeyInfo {
                    key,
                    shape: ds.shape(),
                    dtype,
                });
            }
        }
    }
    out.sort_by(|a, b| a.key.cmp(&b.key));
    Ok(out)
}

/// The temporary name a write goes through: `FILE.tmp<pid>` in the same folder.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(format!(".tmp{}", std::process::id()));
    path.with_file_name(name)
}

/// Refuses a dataset path that already holds a file unless `replace` (the CLI's `--force`):
/// a collection or a filter run must not silently replace data the user has.
pub fn check_output(path: &Path, replace: bool) -> Result<()> {
    // A folder is never replaced, --force or not: say so before asking for --force.
    if path.is_dir() {
        return Err(Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::IsADirectory,
                "is a folder; a dataset is written as one .hdf5 file",
            ),
        });
    }
    if path.exists() && !replace {
        return Err(Error::OutputExists {
            path: path.to_path_buf(),
            flag: "--force",
        });
    }
    Ok(())
}

/// Writes `ds` in the D4RL layout, atomically, with `metadata/source` = `source`.
pub fn save(path: &Path, ds: &Dataset, source: &str) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    let tmp = temp_path(path);
    // A killed writer's (e.g. `collect`'s) full-size temporary file would stay forever:
    // remove those of dead processes first.
    if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
        crate::files::remove_stale_temps(
            path.parent().unwrap_or(Path::new("")),
            &format!("{name}.tmp"),
        );
    }
    let result = write_file(&tmp, ds, source)
        .map_err(|e| {
            dataset_err(
                path,
                "/",
                None,
                format!("HDF5 write failed: {e}"),
                "check free disk space and permissions",
            )
        })
        .and_then(|()| {
            // HDF5 flushed on close; make the bytes durable before the rename publishes them.
            let io = |source| Error::Io {
                path: tmp.clone(),
                source,
            };
            std::fs::File::open(&tmp)
                .and_then(|f| f.sync_all())
                .map_err(io)?;
            std::fs::rename(&tmp, path).map_err(|source| Error::Io {
                path: path.to_path_buf(),
                source,
            })
        });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn write_file(tmp: &Path, ds: &Dataset, source: &str) -> hdf5::Result<()> {
    let file = hdf5::File::create(tmp)?;
    let n = ds.len();
    let obs = ds.observations();
    h5::write_floats(&file, "observations", obs.as_slice(), n, obs.dim(), false)?;
    let act = ds.actions();
    h5::write_floats(&file, "actions", act.as_slice(), n, act.dim(), false)?;
    h5::write_floats(&file, "rewards", ds.rewards(), n, 1, true)?;
    h5::write_flags(&file, "terminals", ds.terminals())?;
    h5::write_flags(&file, "timeouts", ds.timeouts())?;
    if let Some(next) = ds.next_observations() {
        h5::write_floats(
            &file,
            "next_observations",
            next.as_slice(),
            n,
            next.dim(),
            false,
        )?;
    }
    let present = ds.infos().present();
    if !present.is_empty() {
        let infos = file.create_group("infos")?;
        for (key, rows) in present {
            let name = key.trim_start_matches("infos/");
            h5::write_floats(&infos, name, rows.as_slice(), n, rows.dim(), false)?;
        }
    }
    {
        let metadata = file.create_group("metadata")?;
        h5::write_string(&metadata, "source", source)?;
    }
    // Every group handle is dropped by now, so this really closes (and flushes) the file.
    file.close()
}
