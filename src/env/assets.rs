//! Where the reference model files live. `tools/setup` extracts them from the pinned wheels
//! (Gymnasium 1.4.0, D4RL 1.1) into `.deps/assets`; `SUBGOAL_ASSETS` overrides the folder.

use crate::error::{Error, Result};
use std::path::PathBuf;

const FIX: &str = "run `tools/setup` (extracts the reference MJCF files from the pinned \
                   gymnasium==1.4.0 and d4rl==1.1 wheels into .deps/assets), or point \
                   SUBGOAL_ASSETS at a folder that holds them";

/// The folder holding the reference MJCF files.
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("SUBGOAL_ASSETS") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join(".deps")
            .join("assets"),
    }
}

/// Path of one model file, checked to exist.
pub fn model_path(file: &str) -> Result<PathBuf> {
    let path = assets_dir().join(file);
    if path.is_file() {
        Ok(path)
    } else {
        Err(Error::AssetMissing { path, fix: FIX })
    }
}

/// Contents of one model file.
pub fn read_model(file: &str) -> Result<String> {
    let path = model_path(file)?;
    std::fs::read_to_string(&path).map_err(|source| Error::Io { path, source })
}
