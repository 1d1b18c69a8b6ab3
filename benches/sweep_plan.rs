//! A 64-setting × 3-seed planner sweep on one trained maze2d-medium HiGOC checkpoint (issue 8
//! §6): wall time of `subgoal sweep run` (local backend: the checkpoint, CVAE and dataset
//! loaded once per worker, workers in parallel) vs the same 192 evaluations as 192 sequential
//! `subgoal plan` processes, measured in the same run. Bar: ≥ 5× faster on CPU.
//!
//! The checkpoint is trained here first (small: 100k rows, 64-wide networks, 2k steps) so the
//! bench needs nothing on disk; each evaluation is one HiGOC episode, the settings a grid over
//! K, H, the replanning radius and the final-approach radius.

use std::process::Command;
use std::time::Instant;

fn subgoal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_subgoal"))
}

fn run(cmd: &mut Command) {
    let out = cmd.output().expect("run subgoal");
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let root = std::env::temp_dir().join(format!("subgoal-bench-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let config = root.join("higoc.toml");
    std::fs::write(
        &config,
        r#"[env]
name = "maze2d-medium"
[dataset]
collect = { steps = 100000, seed = 0 }
[agent]
kind = "iql"
[agent.config]
expectile = 0.9
actor = { hidden = [64, 64] }
critic = { hidden = [64, 64] }
value = { hidden = [64, 64] }
[sampler]
kind = "goal"
[sampler.goal]
reward = { kind = "sparse", epsilon = 0.5 }
[cvae]
epochs = 5
[train]
steps = 2000
eval_every = 0
eval_episodes = 1
[planner]
episodes = 1
methods = ["higoc"]
"#,
    )
    .unwrap();
    let ckpt = root.join("run");
    run(subgoal()
        .args(["train", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&ckpt));

    let samples = [64, 128, 256, 512];
    let horizons = [3, 5];
    let radii = [0.5, 1.0];
    let approach = [1.0, 2.0, 3.0, 4.0];
    let seeds = [0u64, 1, 2];
    let spec = root.join("spec.toml");
    std::fs::write(
        &spec,
        format!(
            "kind = \"plan\"\nrun = {:?}\nmetric = \"higoc.success_rate\"\nseeds = {seeds:?}\n[axes]\n\"planner.cem.samples\" = {samples:?}\n\"planner.cem.horizon\" = {horizons:?}\n\"planner.replan_radius\" = {radii:?}\n\"planner.final_approach_radius\" = {approach:?}\n",
            ckpt.display().to_string()
        ),
    )
    .unwrap();
    let settings = samples.len() * horizons.len() * radii.len() * approach.len();
    assert_eq!(settings, 64);

    let t = Instant::now();
    run(subgoal()
        .args(["sweep", "run", "--spec"])
        .arg(&spec)
        .arg("--out")
        .arg(root.join("sweep")));
    let sweep_s = t.elapsed().as_secs_f64();

    // The same 192 evaluations, one `subgoal plan` process each, on a copy of the run whose
    // [planner] section is rewritten per setting.
    let cfg_path = ckpt.join("config.toml");
    let original = std::fs::read_to_string(&cfg_path).unwrap();
    let t = Instant::now();
    for &k in &samples {
        for &h in &horizons {
            for &r in &radii {
                for &a in &approach {
                    let mut table: toml::Table = original.parse().unwrap();
                    let planner = table["planner"].as_table_mut().unwrap();
                    planner.insert("replan_radius".into(), toml::Value::Float(r));
                    planner.insert("final_approach_radius".into(), toml::Value::Float(a));
                    let cem = planner
                        .entry("cem")
                        .or_insert(toml::Value::Table(Default::default()))
                        .as_table_mut()
                        .unwrap();
                    cem.insert("samples".into(), toml::Value::Integer(k));
                    cem.insert("horizon".into(), toml::Value::Integer(h));
                    std::fs::write(&cfg_path, toml::to_string(&table).unwrap()).unwrap();
                    for &seed in &seeds {
                        run(subgoal()
                            .args(["plan", "--plots", "0", "--seed", &seed.to_string(), "--run"])
                            .arg(&ckpt)
                            .arg("--out")
                            .arg(root.join("sequential")));
                    }
                }
            }
        }
    }
    let sequential_s = t.elapsed().as_secs_f64();
    std::fs::write(&cfg_path, original).unwrap();
    let ratio = sequential_s / sweep_s;
    let verdict = if ratio >= 5.0 { "PASS" } else { "FAIL" };
    println!(
        "[ratio] sweep_plan: 192 trials (64 settings × 3 seeds) — sweep run {sweep_s:.1} s vs 192 sequential `subgoal plan` {sequential_s:.1} s = {ratio:.2}× faster; bar >= 5×: {verdict}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
