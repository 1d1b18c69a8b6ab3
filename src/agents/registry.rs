//! Agents by name: build one from a config table, or load one from a checkpoint folder.
//!
//! Every agent registered here has a serde config (`deny_unknown_fields`, `default`), a
//! constructor `X::new(config, dims, InputNormalizer, &Device)` and
//! `X::from_checkpoint(dir, &Device)`. To register another agent, add one line to the
//! `registry!` invocation at the bottom of this file.

use super::{Agent, AgentDims, META_FILE};
use crate::error::{Error, Result};
use crate::nn::normalizer::InputNormalizer;
use burn::tensor::Device;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The `[agent]` section of an experiment file, typed by the agent's config struct. Other
/// sections are ignored (this is only used to locate errors inside `[agent.config]`).
#[derive(Deserialize)]
#[serde(bound(deserialize = "C: DeserializeOwned + Default"))]
#[allow(dead_code)] // only parsed, for the error spans
struct AgentOnly<C> {
    agent: AgentPart<C>,
}

#[derive(Deserialize)]
#[serde(
    deny_unknown_fields,
    bound(deserialize = "C: DeserializeOwned + Default")
)]
#[allow(dead_code)]
struct AgentPart<C> {
    kind: String,
    #[serde(default)]
    config: C,
}

fn config_err(message: String) -> Error {
    Error::Config {
        path: PathBuf::from("[agent.config]"),
        line: None,
        message,
        fix: "see the agent's config struct (src/agents/<kind>.rs) for the keys it takes".into(),
    }
}

pub(crate) fn parse<C: DeserializeOwned>(value: toml::Value) -> Result<C> {
    value
        .try_into::<C>()
        .map_err(|e| config_err(e.message().to_string()))
}

fn resolved<C: Serialize>(config: &C) -> Result<toml::Value> {
    toml::Value::try_from(config)
        .map_err(|e| config_err(format!("cannot write the resolved config: {e}")))
}

fn check_text<C: DeserializeOwned + Default>(
    text: &str,
) -> std::result::Result<(), toml::de::Error> {
    toml::from_str::<AgentOnly<C>>(text).map(|_| ())
}

fn unknown_kind(kind: &str) -> Error {
    config_err(format!(
        "unknown agent kind `{kind}`; known kinds: {}",
        KINDS.join(", ")
    ))
}

/// The agent name a checkpoint folder was written by (its `agent.json`).
pub fn checkpoint_kind(dir: &Path) -> Result<String> {
    let path = dir.join(META_FILE);
    let text = crate::files::read_text(&path, "agent.json")?;
    let head: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Checkpoint {
        path: path.clone(),
        key: "agent.json".into(),
        message: e.to_string(),
    })?;
    head.get("agent")
        .and_then(|v| v.as_str())
        .map(str::to_string)
        .ok_or_else(|| Error::Checkpoint {
            path,
            key: "agent".into(),
            message: "no agent name in agent.json".into(),
        })
}

/// Config keys of `kind` that a run fills with its own length (`train.steps`) unless the file
/// sets them: schedules meant to anneal over the whole of training (CORL anneals IQL's actor
/// rate over `max_timesteps`), which a fixed default would leave unfinished in a shorter run.
pub fn run_length_keys(kind: &str) -> &'static [&'static str] {
    match kind {
        "iql" => &["actor_lr_cosine_steps"],
        _ => &[],
    }
}

macro_rules! registry {
    ($($kind:literal => $agent:ty, $config:ty;)*) => {
        /// Every agent kind the registry knows.
        pub const KINDS: &[&str] = &[$($kind),*];

        /// Builds a fresh agent of `kind` from its config table (missing keys take defaults).
        pub fn build(
            kind: &str,
            agent_config: toml::Value,
            dims: AgentDims,
            norm: InputNormalizer,
            device: &Device,
        ) -> Result<Box<dyn Agent>> {
            match kind {
                $($kind => Ok(Box::new(<$agent>::new(parse::<$config>(agent_config)?, dims, norm, device)?)),)*
                _ => Err(unknown_kind(kind)),
            }
        }

        /// Loads the checkpoint in `dir`, whichever registered agent wrote it.
        pub fn load_checkpoint(dir: &Path, device: &Device) -> Result<Box<dyn Agent>> {
            let kind = checkpoint_kind(dir)?;
            match kind.as_str() {
                $($kind => Ok(Box::new(<$agent>::from_checkpoint(dir, device)?)),)*
                _ => Err(Error::Checkpoint {
                    path: dir.join(META_FILE),
                    key: "agent".into(),
                    message: format!("no registered agent `{kind}`; known kinds: {}", KINDS.join(", ")),
                }),
            }
        }

        /// The config table with every default filled in (what a run records).
        pub fn resolve_config(kind: &str, agent_config: toml::Value) -> Result<toml::Value> {
            match kind {
                $($kind => resolved(&parse::<$config>(agent_config)?),)*
                _ => Err(unknown_kind(kind)),
            }
        }

        /// Checks `kind`'s config table as building the agent would: keys, types and the
        /// agent's own value checks (its config's `check`), without building anything.
        pub fn check_config(kind: &str, agent_config: toml::Value) -> Result<()> {
            match kind {
                $($kind => parse::<$config>(agent_config)?.check(),)*
                _ => Err(unknown_kind(kind)),
            }
        }

        /// Parses the `[agent]` section of a whole experiment file with `kind`'s config
        /// struct, so an error carries its span in `text`. `None` for an unknown kind.
        pub fn check_in_file(kind: &str, text: &str) -> Option<std::result::Result<(), toml::de::Error>> {
            match kind {
                $($kind => Some(check_text::<$config>(text)),)*
                _ => None,
            }
        }
    };
}

registry! {
    "bc" => super::bc::Bc, super::bc::BcConfig;
    "iql" => super::iql::Iql, super::iql::IqlConfig;
    "td3_bc" => super::td3_bc::Td3Bc, super::td3_bc::Td3BcConfig;
    "cql" => super::cql::Cql, super::cql::CqlConfig;
    "bcq" => super::bcq::Bcq, super::bcq::BcqConfig;
    "awr" => super::awr::Awr, super::awr::AwrConfig;
    "td3" => super::td3::Td3, super::td3::Td3Config;
}
