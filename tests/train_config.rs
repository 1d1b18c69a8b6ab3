//! Experiment configs: errors name file and line; every file under configs/ parses.

use std::path::{Path, PathBuf};
use subgoal::Error;
use subgoal::agents::registry;
use subgoal::train::ExperimentConfig;

const BASE: &str = r#"[env]
name = "maze2d-umaze"

[dataset]
collect = { steps = 1000 }

[agent]
kind = "bc"
"#;

fn parse_err(text: &str) -> (Option<usize>, String) {
    match ExperimentConfig::parse(text, Path::new("exp.toml")) {
        Err(e @ Error::Config { .. }) => {
            let Error::Config {
                ref line, ref path, ..
            } = e
            else {
                unreachable!()
            };
            assert_eq!(path, Path::new("exp.toml"));
            (*line, e.to_string())
        }
        Err(e) => panic!("expected a config error, got {e}"),
        Ok(_) => panic!("expected an error for:\n{text}"),
    }
}

#[test]
fn unknown_top_level_key_names_file_and_line() {
    let text = format!("{BASE}\n[train]\nsteps = 10\nstepz = 20\n");
    let line = text.lines().position(|l| l.starts_with("stepz")).unwrap() + 1;
    let (got, msg) = parse_err(&text);
    assert_eq!(got, Some(line), "{msg}");
    assert!(msg.contains(&format!("exp.toml:{line}")), "{msg}");
    assert!(msg.contains("stepz"), "{msg}");
}

#[test]
fn unknown_agent_key_names_file_and_line() {
    let text = format!("{BASE}\n[agent.config]\nlr = 1e-3\nlearning_rate = 1e-3\n");
    let line = text
        .lines()
        .position(|l| l.starts_with("learning_rate"))
        .unwrap()
        + 1;
    let (got, msg) = parse_err(&text);
    assert_eq!(got, Some(line), "{msg}");
    assert!(msg.contains("learning_rate"), "{msg}");
    // Nested tables too (the agent's MlpConfig).
    let text = format!("{BASE}\n[agent.config.actor]\nhidden = [8]\nwidth = 3\n");
    let line = text.lines().position(|l| l.starts_with("width")).unwrap() + 1;
    assert_eq!(parse_err(&text).0, Some(line));
}

#[test]
fn unknown_kind_and_bad_values_are_errors() {
    let text = BASE.replace("kind = \"bc\"", "kind = \"bcc\"");
    let (line, msg) = parse_err(&text);
    assert_eq!(line, Some(8), "{msg}");
    assert!(msg.contains("bcc") && msg.contains("iql"), "{msg}");
    let (_, msg) = parse_err(&BASE.replace("maze2d-umaze", "maze3d"));
    assert!(msg.contains("maze3d"), "{msg}");
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\nbatch_size = 0\n"));
    assert!(msg.contains("batch_size"), "{msg}");
    let (_, msg) = parse_err(&format!("{BASE}\n[sampler]\nkind = \"goal\"\n"));
    assert!(msg.contains("eta"), "noisy goals without a CVAE: {msg}");
    let (_, msg) = parse_err(&BASE.replace("maze2d-umaze", "hopper"));
    assert!(msg.contains("collect"), "{msg}");
}

#[test]
fn resolved_config_round_trips() {
    let cfg = ExperimentConfig::parse(BASE, Path::new("exp.toml")).unwrap();
    let text = cfg.resolved_toml().unwrap();
    assert!(text.contains("hidden"), "defaults written out:\n{text}");
    let again = ExperimentConfig::parse(&text, Path::new("config.toml")).unwrap();
    assert_eq!(again.resolved_toml().unwrap(), text);
    assert_eq!(again.train, cfg.train);
}

#[test]
fn out_of_range_agent_values_name_file_and_line() {
    let text = BASE.replace(
        "kind = \"bc\"",
        "kind = \"iql\"\n\n[agent.config]\nexpectile = 1.5",
    );
    let (line, msg) = parse_err(&text);
    assert_eq!(line, Some(11), "{msg}");
    assert!(
        msg.contains("exp.toml") && msg.contains("`expectile` = 1.5"),
        "{msg}"
    );
    assert!(msg.contains("fix: change `expectile`"), "{msg}");
}

/// IQL's actor schedule anneals over the run it is trained in, unless the file sets its length.
#[test]
fn schedules_follow_the_run_length_unless_set() {
    let text = BASE.replace("kind = \"bc\"", "kind = \"iql\"") + "\n[train]\nsteps = 30000\n";
    let key = "actor_lr_cosine_steps";
    let resolved = |text: &str| -> toml::Table {
        let cfg = ExperimentConfig::parse(text, Path::new("exp.toml")).unwrap();
        let mut t: toml::Table = cfg.resolved_toml().unwrap().parse().unwrap();
        t.remove("agent").unwrap().as_table().unwrap()["config"]
            .as_table()
            .unwrap()
            .clone()
    };
    assert_eq!(resolved(&text)[key].as_integer(), Some(30_000));
    let set = text.replace(
        "kind = \"iql\"",
        "kind = \"iql\"\n[agent.config]\nactor_lr_cosine_steps = 500",
    );
    assert_eq!(resolved(&set)[key].as_integer(), Some(500));
    // Agents without such a schedule get no such key (it would be an unknown field).
    assert!(!resolved(BASE).contains_key(key));
}

fn toml_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            toml_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "toml") {
            out.push(p);
        }
    }
}

#[test]
fn every_config_file_parses() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut files = Vec::new();
    toml_files(&root, &mut files);
    files.sort();
    let mut checked = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        let table = text
            .parse::<toml::Table>()
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        // Sweep specs (tests/sweep.rs) and online TD3/HIRO configs (tests/hiro.rs) are
        // checked where their formats are; every other file must name a registered agent.
        if f.starts_with(root.join("sweeps")) || table.contains_key("online") {
            continue;
        }
        let kind = table
            .get("agent")
            .and_then(|a| a.get("kind"))
            .and_then(|k| k.as_str())
            .unwrap_or_else(|| panic!("{}: no [agent] kind", f.display()));
        assert!(
            registry::KINDS.contains(&kind),
            "{}: agent kind `{kind}` is not registered ({:?})",
            f.display(),
            registry::KINDS
        );
        let cfg = ExperimentConfig::load(f).unwrap_or_else(|e| panic!("{e}"));
        cfg.resolved_toml()
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        checked += 1;
    }
    for sub in ["hopper", "maze2d"] {
        for kind in ["bc", "iql", "td3_bc", "cql", "bcq", "awr", "awr_bootstrap"] {
            assert!(
                files.contains(&root.join(sub).join(format!("{kind}.toml"))),
                "configs/{sub}/{kind}.toml missing"
            );
        }
    }
    assert!(checked >= 14, "checked {checked} files");
}
