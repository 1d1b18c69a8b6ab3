//! `--set KEY=VALUE` overrides of a config's text (train, plan, demo, sweep) and the dotted
//! key setter that sweeps share: one place that turns a flag into a TOML value, so every
//! command checks it as the config file is checked.

use super::config::toml_err;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The `--set KEY=VALUE` overrides applied to a config's text: each dotted key (`train.steps`,
/// `agent.config.beta`) set to the TOML value after `=` (`1000`, `0.5`, `true`, `[64, 64]`,
/// `"text"`; a bare word that is no TOML value is taken as a string: `env.name=hopper`),
/// missing tables created. The result is checked as the file would be, so an unknown key or
/// a wrong type is refused the same way. Errors name `path` and the flag.
pub fn apply_sets(text: &str, sets: &[String], path: &Path) -> Result<String> {
    let err = |message: String, fix: &str| Error::Config {
        path: path.to_path_buf(),
        line: None,
        message,
        fix: fix.into(),
    };
    let mut table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| toml_err(path, text, &e, ""))?;
    for set in sets {
        let Some((key, value)) = set.split_once('=') else {
            return Err(err(
                format!("--set {set}: no `=`"),
                "write --set section.key=value, e.g. --set train.steps=1000",
            ));
        };
        let (key, value) = (key.trim(), value.trim());
        let parts: Vec<&str> = key.split('.').map(str::trim).collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(err(
                format!("--set {set}: `{key}` is not a dotted key"),
                "write --set section.key=value, e.g. --set train.steps=1000",
            ));
        }
        let parsed = format!("v = {value}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        set_dotted(&mut table, &parts.join("."), parsed).map_err(|e| match e {
            Error::Config { message, .. } => err(
                format!("--set {set}: {message}"),
                "set the value itself, or a key of an existing section",
            ),
            other => other,
        })?;
    }
    Ok(toml::to_string(&table).expect("a TOML table serialises"))
}

/// Sets `root[a][b]…[key] = value` for a dotted key, creating tables on the way; errors when
/// a prefix names a value that is not a table.
pub fn set_dotted(root: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = dotted.split('.').collect();
    let (last, prefix) = parts.split_last().expect("split gives one part");
    let mut t = root;
    for (i, part) in prefix.iter().enumerate() {
        t = t
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| Error::Config {
                path: PathBuf::from(dotted),
                line: None,
                message: format!("`{}` is a value, not a section", parts[..=i].join(".")),
                fix: "use a key inside it instead".into(),
            })?;
    }
    t.insert(last.to_string(), value);
    Ok(())
}

/// The path messages name for a config with `--set` overrides: `FILE (with --set k=v ...)`.
pub fn path_with_sets(path: &Path, sets: &[String]) -> PathBuf {
    if sets.is_empty() {
        return path.to_path_buf();
    }
    let flags: Vec<String> = sets.iter().map(|s| format!("--set {s}")).collect();
    PathBuf::from(format!("{} (with {})", path.display(), flags.join(" ")))
}
