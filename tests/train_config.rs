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

/// A TD3 config on inverted-pendulum with `online` in its [online] section and `train` in
/// its [train] one.
fn online_config(algorithm: &str, online: &str, train: &str) -> String {
    let hiro = if algorithm == "hiro" {
        "[online.hiro]\ngoal_dims = [0, 1]\ngoal_bounds = [1.0, 0.2]\n"
    } else {
        ""
    };
    format!(
        "[env]\nname = \"inverted-pendulum\"\n\n[online]\nalgorithm = \"{algorithm}\"\n{online}\n{hiro}\n[train]\n{train}\n"
    )
}

#[test]
fn online_steps_not_above_the_warmup_are_an_error() {
    // configs/td3/walker2d.toml at steps = 3000: the default warm-up (10000) takes it all.
    let text = online_config("td3", "", "steps = 3000");
    let line = text.lines().position(|l| l == "steps = 3000").unwrap() + 1;
    let (got, msg) = parse_err(&text);
    assert_eq!(got, Some(line), "{msg}");
    for want in [
        "exp.toml:",
        "`train.steps` = 3000",
        "`online.warmup` = 10000 (its default)",
        "train nothing",
        "fix: raise `train.steps` above 10000, or lower `warmup`",
    ] {
        assert!(msg.contains(want), "{want}: {msg}");
    }
    // Equal is no better (at most one update); HIRO shares the key.
    let (_, msg) = parse_err(&online_config("hiro", "warmup = 500", "steps = 500"));
    assert!(
        msg.contains("`online.warmup` = 500:") && msg.contains("`train.steps` = 500"),
        "{msg}"
    );
    for ok in [
        online_config("td3", "warmup = 500", "steps = 501"),
        online_config("hiro", "warmup = 500", "steps = 501"),
        // Starting from another run's agent, the warm-up is that agent acting.
        online_config("td3", "warmup = 500\ninit_from = \"runs/a\"", "steps = 100"),
    ] {
        ExperimentConfig::parse(&ok, Path::new("exp.toml")).unwrap_or_else(|e| panic!("{e}"));
    }
}

#[test]
fn steps_flag_goes_through_the_warmup_check() {
    let dir = std::env::temp_dir().join(format!("subgoal-train-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("td3.toml");
    let text = online_config("td3", "warmup = 500", "steps = 1000");
    std::fs::write(&file, &text).unwrap();
    let mut cfg = ExperimentConfig::load(&file).unwrap();
    cfg.train.steps = 400;
    let e = cfg.check_steps_flag(&file).unwrap_err();
    let line = text.lines().position(|l| l == "warmup = 500").unwrap() + 1;
    assert!(
        matches!(e, Error::Config { line: Some(l), .. } if l == line),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("--steps 400") && msg.contains("`online.warmup` = 500"),
        "{msg}"
    );
    assert!(msg.contains("fix: pass --steps above 500"), "{msg}");
    cfg.train.steps = 501;
    cfg.check_steps_flag(&file).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_sections_hint_lists_what_the_parser_accepts() {
    let sections = subgoal::train::config::SECTIONS;
    // serde's own list (from the struct's fields) for a misspelt section ...
    let e = toml::from_str::<ExperimentConfig>("[trian]\n").unwrap_err();
    let listed: Vec<&str> = e
        .message()
        .split_once("expected one of ")
        .unwrap_or_else(|| panic!("{}", e.message()))
        .1
        .split(", ")
        .map(|s| s.trim().trim_matches('`'))
        .collect();
    let mut a = listed.clone();
    let mut b = sections.to_vec();
    a.sort();
    b.sort();
    assert_eq!(a, b, "SECTIONS and ExperimentConfig's fields");
    // ... and the hint of the config error.
    let (_, msg) = parse_err(&format!("{BASE}\n[trian]\nsteps = 5\n"));
    let hint = msg
        .split("sections: ")
        .nth(1)
        .unwrap_or_else(|| panic!("{msg}"));
    assert_eq!(hint, sections.join(", "), "{msg}");
    for s in ["cvae", "planner", "online"] {
        assert!(hint.contains(s), "{msg}");
    }
    // A key inside a section gets no list of sections.
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\nstepz = 5\n"));
    assert!(
        msg.contains("unknown field `stepz`") && !msg.contains("sections:"),
        "{msg}"
    );
}

#[test]
fn value_type_errors_name_the_dotted_key_and_what_is_expected() {
    let line =
        |text: &str, start: &str| text.lines().position(|l| l.starts_with(start)).unwrap() + 1;
    let text = format!("{BASE}\n[train]\nsteps = -5\n");
    let (got, msg) = parse_err(&text);
    assert_eq!(got, Some(line(&text, "steps")), "{msg}");
    assert!(
        msg.contains("`train.steps`: expected a positive integer, got integer `-5`"),
        "{msg}"
    );
    assert!(
        msg.contains("fix: set `steps` in [train] to a positive integer"),
        "{msg}"
    );
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\nsteps = \"400\"\n"));
    assert!(
        msg.contains("`train.steps`: expected a positive integer, got string \"400\"")
            && msg.contains("without quotes (`steps = 400`)"),
        "{msg}"
    );
    // Zero is fine here, so not "positive"; other types in words.
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\neval_every = -1\n"));
    assert!(
        msg.contains("`train.eval_every`: expected a non-negative integer"),
        "{msg}"
    );
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\nnormalize_obs = 1\n"));
    assert!(
        msg.contains("`train.normalize_obs`: expected `true` or `false`"),
        "{msg}"
    );
    // Inline tables, agent configs and array elements.
    let (_, msg) = parse_err(&BASE.replace("steps = 1000", "steps = 1.5"));
    assert!(msg.contains("`dataset.collect.steps`"), "{msg}");
    let text = format!("{BASE}\n[agent.config]\nactor = {{ hidden = [16, \"a\"] }}\n");
    let (got, msg) = parse_err(&text);
    assert_eq!(got, Some(line(&text, "actor")), "{msg}");
    assert!(
        msg.contains("`agent.config.actor.hidden` (an element): expected a non-negative integer"),
        "{msg}"
    );
    let (_, msg) = parse_err(&online_config(
        "td3",
        "[online.td3]\nactor_lr = \"x\"",
        "steps = 10",
    ));
    assert!(
        msg.contains("`online.td3.actor_lr`: expected a number"),
        "{msg}"
    );
    // An unknown value of an enum.
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\ndevice = \"gpu\"\n"));
    assert!(
        msg.contains("`train.device`: unknown variant `gpu`")
            && msg.contains("fix: set `train.device` to one of the values listed"),
        "{msg}"
    );
    // A syntax error is not a key's.
    let (_, msg) = parse_err(&format!("{BASE}\n[train]\nsteps = \n"));
    assert!(msg.contains("fix: correct the TOML syntax"), "{msg}");
}

/// `--set` overrides: values typed as TOML (bare words as strings), tables created, and the
/// result checked as the file is: an unknown key or a wrong type is refused naming the flag.
#[test]
fn set_overrides_change_one_key_and_are_checked_as_the_file() {
    use subgoal::train::config::{ExperimentConfig, apply_sets};
    let dir = std::env::temp_dir().join(format!("subgoal-sets-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("bc.toml");
    std::fs::write(
        &file,
        "[env]\nname = \"maze2d-umaze\"\n[dataset]\ncollect = { steps = 500 }\n\
         [agent]\nkind = \"bc\"\n[train]\nsteps = 100\n",
    )
    .unwrap();
    let sets = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let cfg = ExperimentConfig::load_with_sets(
        &file,
        &sets(&[
            "train.steps=7",
            "train.batch_size = 64",
            "env.name=maze2d-medium",
        ]),
    )
    .unwrap();
    assert_eq!((cfg.train.steps, cfg.train.batch_size), (7, 64));
    assert_eq!(cfg.env.name, "maze2d-medium");
    let text = apply_sets("[a]\nx = 1\n", &sets(&["b.c.d=[1, 2]", "a.y=true"]), &file).unwrap();
    let t: toml::Table = text.parse().unwrap();
    assert_eq!(
        t["b"]["c"]["d"],
        toml::Value::Array(vec![1.into(), 2.into()])
    );
    assert_eq!(
        (t["a"]["x"].as_integer(), t["a"]["y"].as_bool()),
        (Some(1), Some(true))
    );
    for (bad, what) in [
        (&["train.stpes=7"][..], "stpes"),
        (&["train.steps=many"][..], "train.steps"),
        (&["train.steps"][..], "no `=`"),
        (&["env.name.x=1"][..], "env.name"),
    ] {
        let e = ExperimentConfig::load_with_sets(&file, &sets(bad)).unwrap_err();
        let subgoal::Error::Config { path, .. } = &e else {
            panic!("{bad:?}: {e}")
        };
        assert!(path.to_string_lossy().contains("bc.toml"), "{e}");
        assert!(e.to_string().contains(what), "{bad:?}: {e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `plan --set`: planner keys change the run's planning settings, checked as the config file's
/// `[planner]` section is; other keys are refused (they would change the trained run).
#[test]
fn plan_sets_change_planner_settings_only() {
    use subgoal::higoc::control::ControlConfig;
    use subgoal::higoc::control_with_sets;
    let run = std::path::Path::new("runs/some-higoc-run");
    let base = ControlConfig::default();
    let sets = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let c = control_with_sets(
        &base,
        &sets(&["planner.cem.samples=64", "planner.episodes=3"]),
        run,
    )
    .unwrap();
    assert_eq!((c.cem.samples, c.episodes), (64, 3));
    assert_eq!(c.replan_radius, base.replan_radius, "the rest unchanged");
    for bad in [
        "train.steps=5",
        "planner.cem.candidates=4096",
        "planner.episodes=-1",
    ] {
        let e = control_with_sets(&base, &sets(&[bad]), run).unwrap_err();
        assert!(e.to_string().contains("config.toml"), "{bad}: {e}");
    }
    let e = control_with_sets(&base, &sets(&["train.steps=5"]), run).unwrap_err();
    assert!(e.to_string().contains("only [planner]"), "{e}");
}

/// `[sampler] normalize_returns` (CORL's locomotion reward normalisation): rewards × 1000 /
/// (max − min episode return), then `reward_scale`, `reward_bias` (CORL's CQL order); refused
/// with goal sampling, and on data whose returns span nothing.
#[test]
fn corl_return_normalisation_by_hand() {
    use subgoal::train::config::{SamplerSection, reward_map};
    let mut s = SamplerSection::default();
    let returns = [10.0, 30.0, 60.0];
    assert_eq!(
        reward_map(&s, &returns).unwrap(),
        (1.0, 0.0),
        "off by default"
    );
    s.normalize_returns = true;
    assert_eq!(reward_map(&s, &returns).unwrap(), (20.0, 0.0)); // 1000 / (60 − 10)
    s.reward_scale = 0.5;
    s.reward_bias = -1.0;
    let (k, b) = reward_map(&s, &returns).unwrap();
    assert_eq!((k, b), (10.0, -1.0));
    // A reward of 2 in such data becomes 0.5 · 20 · 2 − 1 = 19.
    assert_eq!(k * 2.0 + b, 19.0);
    let e = reward_map(&s, &[5.0, 5.0]).unwrap_err();
    assert!(e.contains("normalize_returns"), "{e}");
    let text = "[env]\nname = \"maze2d-umaze\"\n[dataset]\ncollect = { steps = 500 }\n\
                [agent]\nkind = \"iql\"\n[sampler]\nkind = \"goal\"\nnormalize_returns = true\n\
                [sampler.goal]\nnoisy = { eta = 0.0 }\n";
    let e = ExperimentConfig::parse(text, Path::new("goal.toml")).unwrap_err();
    assert!(e.to_string().contains("normalize_returns"), "{e}");
}
