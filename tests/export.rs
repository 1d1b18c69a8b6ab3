//! `subgoal export`: the policy written for use outside the framework acts as the agent does,
//! rebuilt by the NumPy module it ships with, on observations the export never saw.

use std::path::Path;
use subgoal::train::{TrainOptions, train};

#[path = "common/children.rs"]
mod children;
#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;

/// A Python 3 with NumPy: `SUBGOAL_PYTHON`, else the first of python3 and /usr/bin/python3
/// that imports it (tools/setup installs Debian's python3-numpy).
fn python_with_numpy() -> String {
    let candidates: Vec<String> = std::env::var("SUBGOAL_PYTHON")
        .into_iter()
        .chain(["python3".to_string(), "/usr/bin/python3".to_string()])
        .collect();
    candidates
        .iter()
        .find(|p| {
            std::process::Command::new(p)
                .args(["-c", "import numpy"])
                .output()
                .is_ok_and(|o| o.status.success())
        })
        .cloned()
        .unwrap_or_else(|| {
            panic!(
                "no Python with NumPy among {candidates:?}: run tools/setup (it installs \
                 python3-numpy) or set SUBGOAL_PYTHON"
            )
        })
}

/// Trains a tiny `agent` run on maze2d-umaze (`goal`: HiGOC-style goal conditioning).
fn tiny_run(dir: &Path, agent: &str, extra: &str) -> std::path::PathBuf {
    let cfg = dir.join(format!("{agent}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[env]\nname = \"maze2d-umaze\"\n[dataset]\ncollect = {{ steps = 1500, seed = 2 }}\n\
             [agent]\nkind = \"{agent}\"\n{extra}\n[train]\nsteps = 30\nbatch_size = 32\n\
             eval_every = 30\neval_episodes = 1\n"
        ),
    )
    .unwrap();
    let run = dir.join(agent);
    train(&TrainOptions {
        config: Some(cfg),
        out: run.clone(),
        quiet: true,
        ..Default::default()
    })
    .unwrap();
    run
}

#[test]
fn exported_policies_act_as_the_agent_in_numpy() {
    let dir = Scratch::new("export", "numpy");
    let runs = {
        let _hdf5 = children::writing_hdf5();
        [
            ("bc", tiny_run(&dir, "bc", "")),
            // The Gaussian actor's mean, through tanh.
            ("iql", tiny_run(&dir, "iql", "")),
            ("td3_bc", tiny_run(&dir, "td3_bc", "")),
        ]
    };
    // Python runs as a child process: not while another test writes HDF5 (`children`).
    let _children = children::spawning();
    let python = python_with_numpy();
    for (kind, run) in runs {
        let out = dir.join(format!("{kind}-export"));
        let s = subgoal::train::export::export_run(&run, &out).unwrap();
        assert_eq!(s.agent, kind);
        assert!(s.max_diff <= 1e-4, "{kind}: {}", s.max_diff);
        // Fresh observations, not the reference rows: the agent's own deterministic actions.
        let agent = subgoal::agents::registry::load_checkpoint(
            &run.join("checkpoint"),
            &burn::tensor::Device::flex(),
        )
        .unwrap();
        let obs: Vec<f32> = (0..12).map(|i| 0.37 * i as f32 - 1.5).collect(); // 3 rows of 4
        let want = agent.act(&obs, None, true).unwrap();
        let script = format!(
            "import sys, json, numpy as np\nsys.path.insert(0, {dir:?})\nimport subgoal_policy\n\
             p = subgoal_policy.load({dir:?})\nprint(json.dumps(p.act(np.array({obs:?}, dtype=np.float32).reshape(3, 4)).tolist()))\n\
             print(subgoal_policy.check({dir:?}))\n",
            dir = out.display().to_string(),
        );
        let o = std::process::Command::new(&python)
            .args(["-c", &script])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{kind}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let stdout = String::from_utf8_lossy(&o.stdout);
        let got: Vec<Vec<f32>> = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
        let got: Vec<f32> = got.concat();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-4, "{kind}: numpy {g} vs agent {w}");
        }
        assert!(
            want.iter().any(|a| a.abs() > 1e-3),
            "{kind}: the actions say something"
        );
    }
}

/// Runs that do not act through one network are refused, naming the run and the fix.
#[test]
fn export_refuses_what_is_not_one_policy_network() {
    let dir = Scratch::new("export", "refused");
    let e = subgoal::train::export::export_run(Path::new("models/ant-reacher"), &dir.join("x"))
        .unwrap_err();
    let subgoal::Error::Run { path, .. } = &e else {
        panic!("{e}")
    };
    assert!(path.ends_with("models/ant-reacher"));
    assert!(e.to_string().contains("heading-frame"), "{e}");
    assert!(!dir.join("x").exists(), "nothing written");
    let e = subgoal::train::export::export_run(&dir.join("nothing"), &dir.join("y")).unwrap_err();
    assert!(matches!(e, subgoal::Error::Run { .. }), "{e}");
}
