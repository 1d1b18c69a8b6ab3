//! A 64-setting × 3-seed planner sweep on one trained maze2d-medium HiGOC checkpoint (issue 8
//! §6): wall time of `subgoal sweep run` (local backend: the checkpoint, CVAE and dataset
//! loaded once per worker, workers in parallel) vs the same 192 evaluations as 192 sequential
//! `subgoal plan` processes, measured in the same run. Bar: ≥ 5× faster on CPU.
//!
//! The checkpoint is trained here first (small: 100k rows, 64-wide networks, 2k steps) so the
//! bench needs nothing on disk; each evaluation is one HiGOC episode, the settings a grid over
//! K, H, the replanning radius and the final-approach radius.
//!
//! With `SUBGOAL_BENCH_PLANNER_DEVICE=wgpu` (the GPU pack, `tools/gpu-check`) it measures the
//! planner device instead: one sweep of 8 settings × 3 seeds at larger K (1024, 4096) with the
//! spec's `planner_device = "cpu"` and the same sweep with the device, ratio = CPU / device
//! wall time. `SUBGOAL_BIN` names the `subgoal` binary where it is not where it was built.

use std::process::Command;
use std::time::Instant;

fn subgoal() -> Command {
    match std::env::var_os("SUBGOAL_BIN") {
        Some(bin) => Command::new(bin),
        None => Command::new(env!("CARGO_BIN_EXE_subgoal")),
    }
}

/// A plan-sweep spec over `ckpt` with these axes.
fn plan_spec(ckpt: &std::path::Path, device: &str, axes: &[(&str, String)]) -> String {
    let mut text = format!(
        "kind = \"plan\"\nrun = {:?}\nmetric = \"higoc.success_rate\"\nseeds = [0, 1, 2]\nplanner_device = {device:?}\n[axes]\n",
        ckpt.display().to_string()
    );
    for (key, values) in axes {
        text.push_str(&format!("\"{key}\" = {values}\n"));
    }
    text
}

/// The wall time of `subgoal sweep run` on `spec` into `out`.
fn timed_sweep(spec: &std::path::Path, out: &std::path::Path) -> f64 {
    let t = Instant::now();
    run(subgoal()
        .args(["sweep", "run", "--spec"])
        .arg(spec)
        .arg("--out")
        .arg(out));
    t.elapsed().as_secs_f64()
}

/// The planner-device comparison (module docs).
fn device_sweeps(root: &std::path::Path, ckpt: &std::path::Path, device: &str) {
    // SUBGOAL_BENCH_QUICK (a dry run of the pack on a software adapter): one setting.
    let quick = std::env::var_os("SUBGOAL_BENCH_QUICK").is_some();
    let axes = if quick {
        [
            ("planner.cem.samples", "[256]".to_string()),
            ("planner.cem.horizon", "[5]".to_string()),
            ("planner.final_approach_radius", "[1.0]".to_string()),
        ]
    } else {
        [
            ("planner.cem.samples", "[1024, 4096]".to_string()),
            ("planner.cem.horizon", "[5, 10]".to_string()),
            ("planner.final_approach_radius", "[1.0, 2.0]".to_string()),
        ]
    };
    let trials = if quick {
        "3 trials (1 setting × 3 seeds, K 256, H 5)"
    } else {
        "24 trials (8 settings × 3 seeds, K 1024/4096, H 5/10)"
    };
    let mut wall = Vec::new();
    for d in ["cpu", device] {
        let spec = root.join(format!("spec-{d}.toml"));
        std::fs::write(&spec, plan_spec(ckpt, d, &axes)).unwrap();
        wall.push(timed_sweep(&spec, &root.join(format!("sweep-{d}"))));
    }
    println!(
        "[ratio] sweep_plan on {device}: {trials} — CPU planner {:.1} s vs {device} planner \
         {:.1} s = {:.2}× faster",
        wall[0],
        wall[1],
        wall[0] / wall[1]
    );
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
    if let Ok(device) = std::env::var("SUBGOAL_BENCH_PLANNER_DEVICE") {
        device_sweeps(&root, &ckpt, &device);
        let _ = std::fs::remove_dir_all(&root);
        return;
    }

    let samples = [64, 128, 256, 512];
    let horizons = [3, 5];
    let radii = [0.5, 1.0];
    let approach = [1.0, 2.0, 3.0, 4.0];
    let seeds = [0u64, 1, 2];
    let spec = root.join("spec.toml");
    std::fs::write(
        &spec,
        plan_spec(
            &ckpt,
            "cpu",
            &[
                ("planner.cem.samples", format!("{samples:?}")),
                ("planner.cem.horizon", format!("{horizons:?}")),
                ("planner.replan_radius", format!("{radii:?}")),
                ("planner.final_approach_radius", format!("{approach:?}")),
            ],
        ),
    )
    .unwrap();
    let settings = samples.len() * horizons.len() * radii.len() * approach.len();
    assert_eq!(settings, 64);
    assert_eq!(seeds.len(), 3, "plan_spec's seed axis");

    let sweep_s = timed_sweep(&spec, &root.join("sweep"));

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
