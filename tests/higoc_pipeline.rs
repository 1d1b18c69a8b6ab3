//! HiGOC end to end on CPU, CI-sized: a `[cvae]` run trains the CVAE and a goal-conditioned
//! IQL low level; `plan_run` compares flat / HiGOC / distance-HiGOC and writes the report;
//! the replanning rule and the exported value network are checked on their own.

#[path = "common/follow.rs"]
mod follow;
#[path = "common/scratch.rs"]
mod scratch;
#[path = "common/wgpu.rs"]
mod wgpu_device;

use scratch::Scratch;
use subgoal::agents::Agent;
use subgoal::agents::AgentDims;
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::td3_bc::{Td3Bc, Td3BcConfig};
use subgoal::data::GoalSpace;
use subgoal::higoc::control::{ControlConfig, Method, Planning, run_episode};
use subgoal::higoc::{PlanOptions, plan_run};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::{InputNormalizer, Normalizer};
use subgoal::planner::cpu::CpuPlanner;
use subgoal::planner::mlp::{Activation, FlatMlp, Scratch as MlpScratch};
use subgoal::planner::{PlannerConfig, PlannerModel, ValueModel, ValueScratch};
use subgoal::train::{TrainOptions, train};

fn tiny_iql(goal_dim: usize) -> Iql {
    let config = IqlConfig {
        actor: MlpConfig::new(&[16, 16]),
        critic: MlpConfig::new(&[16, 16]),
        value: MlpConfig::new(&[16, 16]),
        ..IqlConfig::default()
    };
    Iql::new(
        config,
        AgentDims {
            obs_dim: 4,
            act_dim: 2,
            goal_dim,
        },
        test_norm(),
        &burn::tensor::Device::flex(),
    )
    .unwrap()
}

fn test_norm() -> InputNormalizer {
    InputNormalizer {
        obs: Normalizer {
            mean: vec![1.0, 2.0, 0.1, -0.1],
            std: vec![2.0, 0.5, 1.5, 0.7],
        },
        goal: Normalizer {
            mean: vec![1.5, 2.5],
            std: vec![1.2, 0.8],
        },
    }
}

/// Raw inputs: `rows` observations, goals, and the `[obs | goal]` rows the planner feeds.
fn test_inputs(rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let obs: Vec<f32> = (0..rows * 4)
        .map(|i| (i as f32 * 0.37).sin() * 3.0)
        .collect();
    let goals: Vec<f32> = (0..rows * 2)
        .map(|i| (i as f32 * 0.91).cos() * 4.0)
        .collect();
    let mut input = Vec::new();
    for r in 0..rows {
        input.extend_from_slice(&obs[r * 4..(r + 1) * 4]);
        input.extend_from_slice(&goals[r * 2..(r + 1) * 2]);
    }
    (obs, goals, input)
}

fn read(t: burn::tensor::Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec().unwrap()
}

#[test]
fn exported_values_match_the_agents_own_networks() {
    let device = burn::tensor::Device::flex();
    let rows = 7;
    let (obs, goals, input) = test_inputs(rows);
    let norm = test_norm();
    let o = subgoal::nn::tensor2(&norm.obs.normalized(&obs), rows, 4, &device);
    let g = subgoal::nn::tensor2(&norm.goal.normalized(&goals), rows, 2, &device);
    let forward = |v: &ValueModel| {
        let mut out = vec![0.0; rows];
        v.forward(&input, rows, &mut ValueScratch::default(), &mut out);
        out
    };
    let close = |a: &[f32], b: &[f32], what: &str| {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4, "{what}: export {x} vs agent {y}");
        }
    };

    // IQL: its V, which sees normalised inputs; the export folds that in.
    let agent = tiny_iql(2);
    let value = agent.export_value().unwrap();
    assert!(matches!(value, ValueModel::State(_)));
    let v = read(agent.value().forward(o.clone(), Some(g.clone())));
    close(&forward(&value), &v, "iql V");

    // TD3+BC: Q1(s, g, π(s, g)), π the deterministic actor.
    let dims = agent.dims();
    let td3 = Td3Bc::new(
        Td3BcConfig {
            actor: MlpConfig::new(&[16, 16]),
            critic: MlpConfig::new(&[16, 16]),
            ..Td3BcConfig::default()
        },
        dims,
        test_norm(),
        &device,
    )
    .unwrap();
    let value = td3.export_value().unwrap();
    let ValueModel::Policy { actor, .. } = &value else {
        panic!("td3_bc plans with Q(s, g, π(s, g))")
    };
    let mut actions = vec![0.0; rows * 2];
    actor.forward(&input, rows, &mut MlpScratch::default(), &mut actions);
    close(
        &actions,
        &td3.act(&obs, Some(&goals), true).unwrap(),
        "td3_bc policy",
    );
    let a = subgoal::nn::tensor2(&actions, rows, 2, &device);
    let q1 = read(
        td3.critic()
            .forward(o, Some(g), a)
            .narrow(0, 0, 1)
            .reshape([rows]),
    );
    close(&forward(&value), &q1, "td3_bc Q1");

    // CQL: the tanh-Gaussian's mode.
    let cql = subgoal::agents::registry::build(
        "cql",
        toml::toml! {
            actor = { hidden = [16, 16] }
            critic = { hidden = [16, 16] }
        }
        .into(),
        dims,
        test_norm(),
        &device,
    )
    .unwrap();
    let ValueModel::Policy { actor, .. } = cql.export_value().unwrap() else {
        panic!("cql plans with Q(s, g, π(s, g))")
    };
    actor.forward(&input, rows, &mut MlpScratch::default(), &mut actions);
    close(
        &actions,
        &cql.act(&obs, Some(&goals), true).unwrap(),
        "cql policy",
    );

    // Agents without a value network say so instead of planning with something else.
    let bc = subgoal::agents::registry::build(
        "bc",
        toml::Value::Table(Default::default()),
        dims,
        InputNormalizer::identity(4, 2),
        &device,
    )
    .unwrap();
    let err = bc.export_value().unwrap_err().to_string();
    assert!(err.contains("iql"), "{err}");
}

/// A planner model over maze2d's goal space with a linear decoder g' = g + z and a value
/// that prefers subgoals far along +x, so plans move.
fn toy_model(agent: &Iql) -> PlannerModel {
    use subgoal::planner::mlp::Dense;
    let decoder = FlatMlp::new(
        vec![Dense {
            inputs: 4,
            outputs: 2,
            weight: vec![1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0],
            bias: vec![0.0, 0.0],
        }],
        Activation::Identity,
        Activation::Identity,
    )
    .unwrap();
    PlannerModel::new(decoder, agent.export_value().unwrap(), 4, 2, 2, vec![0, 1]).unwrap()
}

#[test]
fn replanning_follows_patience_and_distance_higoc_shrinks_its_horizon() {
    let agent = tiny_iql(2);
    let model = toy_model(&agent);
    let mut env = subgoal::env::make("maze2d-umaze").unwrap();
    let space = GoalSpace::for_env(env.spec()).unwrap();
    let control = ControlConfig {
        cem: PlannerConfig {
            samples: 16,
            horizon: 4,
            iterations: 2,
            ..PlannerConfig::default()
        },
        // A radius of 0 is never reached and no final approach: only patience replans.
        replan_radius: 0.0,
        final_approach_radius: 0.0,
        patience: 7,
        ..ControlConfig::default()
    };
    let mut backend = CpuPlanner::new();
    for method in [Method::Higoc, Method::DistanceHigoc] {
        let trace = run_episode(
            env.as_mut(),
            &agent,
            &space,
            method,
            Some(Planning {
                model: &model,
                backend: &mut backend,
                config: control.planner_for(method).unwrap(),
            }),
            &control,
            3,
            0,
        )
        .unwrap();
        assert_eq!(trace.length, 300, "maze2d-umaze runs its 300 steps");
        assert_eq!(trace.path.len(), 301 * 2);
        let steps: Vec<usize> = trace.plans.iter().map(|p| p.step).collect();
        let expected: Vec<usize> = (0..300).step_by(7).collect();
        assert_eq!(steps, expected, "{method:?}: a plan every `patience` steps");
        for (j, p) in trace.plans.iter().enumerate() {
            let h = match method {
                Method::DistanceHigoc => 4usize.saturating_sub(j).max(1),
                _ => 4,
            };
            assert_eq!(p.subgoals.len(), h * 2, "{method:?} plan {j}");
        }
        assert!(trace.plan_s > 0.0 && trace.plan_s <= trace.wall_s);
    }
    // Flat needs no planner and makes no plans; a planned method without one is an error.
    let flat = run_episode(
        env.as_mut(),
        &agent,
        &space,
        Method::Flat,
        None,
        &control,
        3,
        0,
    )
    .unwrap();
    assert!(flat.plans.is_empty());
    let err = run_episode(
        env.as_mut(),
        &agent,
        &space,
        Method::Higoc,
        None,
        &control,
        3,
        0,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("planner"), "{err}");
}

#[test]
fn a_reached_subgoal_triggers_the_next_plan_and_the_final_approach_stops_planning() {
    let agent = tiny_iql(2);
    let model = toy_model(&agent);
    let mut env = subgoal::env::make("maze2d-umaze").unwrap();
    let space = GoalSpace::for_env(env.spec()).unwrap();
    // Radius larger than the maze: every subgoal counts as reached, so the plan's subgoals
    // are all skipped (the low level heads for g) and a plan is made every step — unless the
    // final approach (also larger than the maze) takes over, in which case none is.
    let base = ControlConfig {
        cem: PlannerConfig {
            samples: 8,
            horizon: 2,
            iterations: 1,
            ..PlannerConfig::default()
        },
        replan_radius: 100.0,
        final_approach_radius: 0.0,
        patience: 1000,
        ..ControlConfig::default()
    };
    let mut backend = CpuPlanner::new();
    let mut run = |control: &ControlConfig| {
        run_episode(
            env.as_mut(),
            &agent,
            &space,
            Method::Higoc,
            Some(Planning {
                model: &model,
                backend: &mut backend,
                config: control.planner_for(Method::Higoc).unwrap(),
            }),
            control,
            5,
            1,
        )
        .unwrap()
    };
    assert_eq!(run(&base).plans.len(), 300);
    let approach = ControlConfig {
        final_approach_radius: 100.0,
        ..base.clone()
    };
    assert_eq!(run(&approach).plans.len(), 0);
}

/// A CI-sized HiGOC experiment: maze2d-umaze, goal-conditioned IQL, a small CVAE.
const TINY_HIGOC: &str = r#"[env]
name = "maze2d-umaze"
[dataset]
collect = { steps = 6000, seed = 1 }
[agent]
kind = "iql"
[agent.config]
actor = { hidden = [32, 32] }
critic = { hidden = [32, 32] }
value = { hidden = [32, 32] }
[sampler]
kind = "goal"
[sampler.goal]
reward = { kind = "sparse", epsilon = 0.5 }
[cvae]
hidden = [16]
epochs = 3
spacing = 20
max_steps_per_epoch = 5
batch_size = 256
[train]
steps = 40
batch_size = 64
seed = 11
log_every = 20
eval_every = 0
eval_episodes = 1
checkpoint_every = 40
[planner]
episodes = 2
patience = 25
cem = { samples = 32, horizon = 3, iterations = 2 }
"#;

#[test]
fn a_tiny_higoc_run_trains_plans_and_reports() {
    let dir = Scratch::new("higoc", "pipeline");
    let config = dir.join("higoc.toml");
    std::fs::write(&config, TINY_HIGOC).unwrap();
    let run = dir.join("run");
    train(&TrainOptions {
        config: Some(config.clone()),
        out: run.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    assert!(run.join("cvae").join("cvae.json").exists());
    let losses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("cvae_train.json")).unwrap())
            .unwrap();
    assert_eq!(losses["epochs"].as_array().unwrap().len(), 3);

    let out = dir.join("report");
    let report = plan_run(&PlanOptions {
        run: run.clone(),
        out: Some(out.clone()),
        plots: 1,
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let rows = json["rows"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(names, ["flat", "higoc", "distance-higoc"]);
    for r in rows {
        for key in [
            "success_rate",
            "normalized_score",
            "episode_wall_s",
            "plans_per_episode",
        ] {
            assert!(r[key].as_f64().unwrap().is_finite(), "{key} in {r}");
        }
    }
    assert_eq!(rows[0]["plans_per_episode"].as_f64(), Some(0.0));
    // Patience 25 over 300 steps: at least 12 plans per planned episode.
    assert!(rows[1]["plans_per_episode"].as_f64().unwrap() >= 12.0);
    for m in ["flat", "higoc", "distance-higoc"] {
        assert!(
            out.join("paths").join(format!("{m}_episode0.png")).exists(),
            "{m} plot"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("distance-higoc") && md.contains("paths/higoc_episode0.png"));
    // The table holds what the JSON holds.
    assert!(report.table().render().contains("plans/episode"));

    // The same run planned on the WGSL backend (lavapipe in CI): `--planner-device wgpu`.
    let gpu = plan_run(&PlanOptions {
        run: run.clone(),
        out: Some(dir.join("report-gpu")),
        episodes: Some(1),
        methods: Some(vec![Method::Higoc]),
        planner_device: subgoal::nn::device::DeviceChoice::Wgpu,
        quiet: true,
        ..PlanOptions::default()
    });
    match gpu {
        Ok(r) => {
            assert_eq!(r.planner_backend, "wgpu");
            assert!(r.rows[0].plans_per_episode >= 12.0);
        }
        // Only a machine without any adapter may skip this part.
        Err(e) => assert!(
            wgpu_device::no_adapter("the wgpu planner run of a tiny HiGOC run"),
            "the wgpu planner run failed with an adapter present: {e}"
        ),
    }

    // `--baseline`: a flat BC run trained on the task's reward becomes the `task-trained`
    // row, and the margins are taken against it; a goal-conditioned run is refused.
    let flat_cfg = dir.join("flat.toml");
    std::fs::write(
        &flat_cfg,
        "[env]\nname = \"maze2d-umaze\"\n[dataset]\ncollect = { steps = 2000, seed = 1 }\n\
         [agent]\nkind = \"bc\"\n[train]\nsteps = 20\nbatch_size = 32\neval_every = 0\n",
    )
    .unwrap();
    let flat = dir.join("flat");
    train(&TrainOptions {
        config: Some(flat_cfg),
        out: flat.clone(),
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap();
    let with_base = plan_run(&PlanOptions {
        run: run.clone(),
        out: Some(dir.join("report-baseline")),
        episodes: Some(2),
        methods: Some(vec![Method::Flat, Method::Higoc]),
        baseline: Some(flat.clone()),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap();
    let names: Vec<&str> = with_base.rows.iter().map(|r| r.method).collect();
    assert_eq!(names, ["flat", "higoc", "task-trained"]);
    let base = with_base.rows[2].normalized_score.unwrap();
    for (m, d) in with_base.margins() {
        let row = with_base.rows.iter().find(|r| r.method == m).unwrap();
        assert!(
            (row.normalized_score.unwrap() - base - d).abs() < 1e-9,
            "{m}"
        );
    }
    assert_eq!(with_base.baseline.as_ref().unwrap().agent, "bc");
    let md = std::fs::read_to_string(dir.join("report-baseline/report.md")).unwrap();
    assert!(md.contains("task-trained flat `bc`"), "{md}");
    let err = plan_run(&PlanOptions {
        run: run.clone(),
        out: Some(dir.join("report-refused")),
        episodes: Some(1),
        methods: Some(vec![Method::Flat]),
        baseline: Some(run.clone()),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap_err();
    assert!(matches!(err, subgoal::Error::Config { .. }), "{err}");
    assert!(err.to_string().contains("goal-conditioned"), "{err}");

    // A resumed run reuses its CVAE; a changed [cvae] section is an error naming the fix.
    let changed = std::fs::read_to_string(&config)
        .unwrap()
        .replace("epochs = 3", "epochs = 4")
        .replace("steps = 40\n", "steps = 41\n");
    std::fs::write(run.join("config.toml"), &changed).unwrap();
    let err = train(&TrainOptions {
        out: run.clone(),
        resume: true,
        quiet: true,
        ..TrainOptions::default()
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("cvae") && err.contains("delete"), "{err}");

    // A plain run folder is not a HiGOC run.
    let err = plan_run(&PlanOptions {
        run: dir.join("nothing"),
        ..PlanOptions::default()
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("config.toml"), "{err}");
    // Another env must have the run's dims; hopper has no goal at all.
    let err = plan_run(&PlanOptions {
        run: run.clone(),
        env: Some("hopper".into()),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("--env hopper (obs 11, no goal) does not fit") && err.contains("fix:"),
        "{err}"
    );
    // A maze with the same dims plans, and its report goes beside the run's own.
    let other = plan_run(&PlanOptions {
        run: run.clone(),
        env: Some("maze2d-medium".into()),
        episodes: Some(1),
        methods: Some(vec![Method::Flat]),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap();
    assert_eq!(other.rows.len(), 1);
    assert!(run.join("plan-maze2d-medium/report.json").exists());
    assert!(
        !run.join("report.json").exists(),
        "the run's own report is untouched"
    );
}

#[test]
fn episodes_run_side_by_side_match_episodes_run_alone() {
    use subgoal::higoc::control::{EpisodeJob, run_episodes_lockstep};
    let agent = tiny_iql(2);
    let model = toy_model(&agent);
    let mut env = subgoal::env::make("maze2d-umaze").unwrap();
    let space = GoalSpace::for_env(env.spec()).unwrap();
    let planner = |samples, horizon| PlannerConfig {
        samples,
        horizon,
        iterations: 2,
        ..PlannerConfig::default()
    };
    let controls = [
        ControlConfig {
            cem: planner(16, 3),
            patience: 20,
            replan_radius: 0.3,
            ..ControlConfig::default()
        },
        ControlConfig {
            cem: planner(8, 2),
            patience: 35,
            replan_radius: 0.6,
            ..ControlConfig::default()
        },
        // The first one with another final-approach radius: the same path and plans
        // until the agent gets near the goal (its plans are made once, for both).
        ControlConfig {
            cem: planner(16, 3),
            patience: 20,
            replan_radius: 0.3,
            final_approach_radius: 0.4,
            ..ControlConfig::default()
        },
    ];
    let mut jobs = Vec::new();
    for control in &controls {
        for method in Method::ALL {
            for episode in 0..2 {
                jobs.push(EpisodeJob {
                    method,
                    control,
                    seed: 5,
                    episode,
                });
            }
        }
    }
    let mut backend = CpuPlanner::new();
    let together =
        run_episodes_lockstep("maze2d-umaze", &agent, Some(&model), &mut backend, &jobs).unwrap();
    assert_eq!(together.len(), jobs.len());
    let mut planned = 0;
    for (job, t) in jobs.iter().zip(&together) {
        let planning = job.control.planner_for(job.method).map(|config| Planning {
            model: &model,
            backend: &mut backend,
            config,
        });
        let alone = run_episode(
            env.as_mut(),
            &agent,
            &space,
            job.method,
            planning,
            job.control,
            job.seed,
            job.episode,
        )
        .unwrap();
        assert_eq!(t.method, job.method);
        assert_eq!(t.episode, job.episode);
        assert_eq!(t.goal, alone.goal, "same reset");
        assert_eq!(t.length, alone.length);
        assert_eq!(t.success, alone.success);
        let steps = |tr: &subgoal::higoc::control::EpisodeTrace| {
            tr.plans.iter().map(|p| p.step).collect::<Vec<_>>()
        };
        assert_eq!(
            steps(t),
            steps(&alone),
            "{:?}: plans at the same steps",
            job.method
        );
        let gap = t
            .path
            .iter()
            .zip(&alone.path)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(gap < 1e-3, "{:?}: paths differ by {gap}", job.method);
        planned += t.plans.len();
    }
    assert!(planned > 0, "the planned methods planned");
    // A planned method without a planner model is an error.
    assert!(run_episodes_lockstep("maze2d-umaze", &agent, None, &mut backend, &jobs).is_err());
}

#[test]
fn a_higoc_experiments_seeds_train_as_one_batched_model_and_follow_separate_runs() {
    // `train --seeds 11,12` on a [cvae] config: every member trains its own CVAE (the one its
    // run alone trains: same losses), its low level follows that run's within float
    // tolerance, and its folder is a complete HiGOC run that `plan` reads (the collected
    // dataset linked in).
    use std::os::unix::fs::MetadataExt;
    use subgoal::train::members::{member_dir, train_seeds};
    let dir = Scratch::new("higoc", "seeds");
    let text = TINY_HIGOC.replace("steps = 40\n", "steps = 20\n");
    let config = dir.join("higoc.toml");
    std::fs::write(&config, &text).unwrap();
    let out = dir.join("seeds");
    let opts = |config: &std::path::Path, out: &std::path::Path| TrainOptions {
        config: Some(config.to_path_buf()),
        out: out.to_path_buf(),
        quiet: true,
        ..TrainOptions::default()
    };
    train_seeds(&opts(&config, &out), &[11, 12]).unwrap();
    let read = |p: std::path::PathBuf| std::fs::read_to_string(p).unwrap();
    let lines = |run: &std::path::Path| -> Vec<serde_json::Value> {
        read(run.join("metrics.jsonl"))
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    for seed in [11u64, 12] {
        let member = member_dir(&out, seed);
        let alone_cfg = dir.join(format!("alone-{seed}.toml"));
        std::fs::write(
            &alone_cfg,
            text.replace("seed = 11\n", &format!("seed = {seed}\n")),
        )
        .unwrap();
        let alone = dir.join(format!("alone-{seed}"));
        train(&opts(&alone_cfg, &alone)).unwrap();
        assert_eq!(
            read(member.join("cvae_train.json")),
            read(alone.join("cvae_train.json")),
            "seed {seed}: the CVAE its run alone trains"
        );
        follow::assert_follows(&lines(&alone), &lines(&member), &format!("seed {seed}"));
        assert_eq!(
            std::fs::metadata(member.join("dataset.hdf5"))
                .unwrap()
                .ino(),
            std::fs::metadata(out.join("dataset.hdf5")).unwrap().ino(),
            "the collected dataset, linked"
        );
    }
    assert_ne!(
        read(member_dir(&out, 11).join("cvae_train.json")),
        read(member_dir(&out, 12).join("cvae_train.json")),
        "each member has its own CVAE"
    );
    let report = plan_run(&PlanOptions {
        run: member_dir(&out, 12),
        episodes: Some(1),
        methods: Some(vec![Method::Higoc]),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap();
    assert_eq!(report.rows.len(), 1);
    assert_eq!(report.seed, 12, "the member's own seed");
    // `plan` on the --seeds folder: every member as planned alone, and per method the mean
    // and std over seeds by hand.
    let seeds = subgoal::higoc::plan_seeds(&PlanOptions {
        run: out.clone(),
        episodes: Some(2),
        methods: Some(vec![Method::Flat, Method::Higoc]),
        quiet: true,
        ..PlanOptions::default()
    })
    .unwrap();
    assert_eq!(
        seeds.members.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        [11, 12]
    );
    for (seed, member) in &seeds.members {
        assert_eq!(member.seed, *seed);
        let alone = plan_run(&PlanOptions {
            run: member_dir(&out, *seed),
            out: Some(dir.join(format!("alone-plan-{seed}"))),
            episodes: Some(2),
            methods: Some(vec![Method::Flat, Method::Higoc]),
            quiet: true,
            ..PlanOptions::default()
        })
        .unwrap();
        for (a, b) in alone.rows.iter().zip(&member.rows) {
            assert_eq!((a.method, a.success_rate), (b.method, b.success_rate));
        }
    }
    for (i, m) in seeds.over_seeds.iter().enumerate() {
        let xs: Vec<f64> = seeds
            .members
            .iter()
            .map(|(_, r)| r.rows[i].success_rate)
            .collect();
        let mean = (xs[0] + xs[1]) / 2.0;
        let std = (((xs[0] - mean).powi(2) + (xs[1] - mean).powi(2)) / 2.0).sqrt();
        assert_eq!(m.seeds, 2);
        assert!((m.success_rate.0 - mean).abs() < 1e-12 && (m.success_rate.1 - std).abs() < 1e-12);
    }
    assert!(out.join("report.md").exists() && member_dir(&out, 11).join("report.json").exists());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("2 seeds") && md.contains("higoc"), "{md}");
}

/// `planner.methods` is written as the command line spells it (`distance-higoc`), and the
/// snake-case form older runs wrote still reads.
#[test]
fn planner_methods_read_both_spellings_and_write_the_documented_one() {
    for spelling in ["distance-higoc", "distance_higoc"] {
        let c: ControlConfig =
            toml::from_str(&format!("methods = [\"flat\", \"{spelling}\"]")).unwrap();
        assert_eq!(c.methods, [Method::Flat, Method::DistanceHigoc]);
        let written = toml::to_string(&c).unwrap();
        assert!(
            written.contains("\"distance-higoc\"") && !written.contains("distance_higoc"),
            "{written}"
        );
    }
}

/// `configs/antmaze/`, seed 000's antmaze runs: the resolved settings are the report's tables
/// (IQL Table 2, TD3+BC Table 3, the CVAE of §3.3, the planners of Table 4), and each file,
/// scaled down only in its budgets and widths, trains and plans on antmaze-umaze data (made here
/// by the antmaze collector with a motionless stand-in policy; D4RL's own file is what the
/// configs name).
#[test]
fn the_antmaze_higoc_configs_follow_seed_000_and_run_end_to_end() {
    use subgoal::data::collect::{AntmazeVariant, collect_antmaze};
    use subgoal::env::maze::MazeLayout;
    use subgoal::train::config::ExperimentConfig;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/antmaze");
    let dir = Scratch::new("higoc", "antmaze");
    let data = dir.join("antmaze-umaze.hdf5");
    let mut still = |_: &[f32], _: [f64; 2]| Ok(vec![0.0f32; 8]);
    let ds = collect_antmaze(
        MazeLayout::UMaze,
        AntmazeVariant::FixedGoal,
        2500,
        0,
        &mut still,
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    subgoal::data::d4rl::save(&data, &ds, "test").unwrap();

    for (file, kind, batch) in [
        ("higoc_iql.toml", "iql", 2048),
        ("higoc_td3_bc.toml", "td3_bc", 256),
    ] {
        let path = root.join(file);
        let resolved: toml::Table = ExperimentConfig::load(&path)
            .unwrap()
            .resolved_toml()
            .unwrap()
            .parse()
            .unwrap();
        let at = |keys: &str| {
            keys.split('.')
                .fold(toml::Value::Table(resolved.clone()), |v, k| {
                    v.get(k)
                        .unwrap_or_else(|| panic!("{file}: no `{keys}`"))
                        .clone()
                })
        };
        let float = |keys: &str| at(keys).as_float().unwrap();
        let int = |keys: &str| at(keys).as_integer().unwrap();
        assert_eq!(at("env.name").as_str(), Some("antmaze-umaze"), "{file}");
        assert_eq!(at("agent.kind").as_str(), Some(kind), "{file}");
        assert_eq!(
            (int("train.batch_size"), int("train.steps")),
            (batch, 40_000),
            "{file}"
        );
        // §3.3 and Table 4.
        assert_eq!(at("cvae.hidden"), toml::Value::from(vec![64]), "{file}");
        assert_eq!(
            (
                int("cvae.latent_dim"),
                int("cvae.epochs"),
                int("cvae.batch_size")
            ),
            (8, 30, 2048)
        );
        assert_eq!(float("cvae.lr"), 0.01);
        assert_eq!(
            (
                int("planner.cem.samples"),
                int("planner.cem.horizon"),
                int("planner.cem.iterations")
            ),
            (500, 10, 10),
            "{file}"
        );
        assert_eq!(float("planner.cem.elite_fraction"), 0.25);
        assert_eq!(float("planner.cem.prior_weight"), 0.1);
        assert!((float("planner.distance_alpha") - 0.1).abs() < 1e-7);
        for lr in ["agent.config.actor_lr", "agent.config.critic_lr"] {
            assert_eq!(float(lr), 3e-4, "{file}: {lr}");
        }
        if kind == "iql" {
            assert_eq!(
                (float("agent.config.expectile"), float("agent.config.beta")),
                (0.9, 3.0)
            );
            assert_eq!(float("agent.config.value_lr"), 3e-4);
        } else {
            assert_eq!(float("agent.config.alpha"), 2.5);
            assert_eq!(
                (
                    float("agent.config.policy_noise"),
                    float("agent.config.noise_clip")
                ),
                (0.2, 0.5)
            );
            assert_eq!(int("agent.config.policy_freq"), 2);
        }

        // The file itself with its dataset moved and its budgets and widths cut to test size.
        let mut table: toml::Table = std::fs::read_to_string(&path).unwrap().parse().unwrap();
        let set = |table: &mut toml::Table, section: &str, key: &str, value: toml::Value| {
            table
                .entry(section)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap()
                .insert(key.into(), value);
        };
        set(
            &mut table,
            "dataset",
            "path",
            data.display().to_string().into(),
        );
        for (key, value) in [("steps", 20), ("batch_size", 64), ("log_every", 20)] {
            set(&mut table, "train", key, toml::Value::Integer(value));
        }
        let tiny: toml::Value = toml::from_str("hidden = [32, 32]").unwrap();
        let nets: &[&str] = if kind == "iql" {
            &["actor", "critic", "value"]
        } else {
            &["actor", "critic"]
        };
        let agent = table["agent"].as_table_mut().unwrap();
        let config = agent
            .entry("config")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .unwrap();
        for net in nets {
            config.insert((*net).into(), tiny.clone());
        }
        for (key, value) in [
            ("epochs", 2),
            ("max_steps_per_epoch", 2),
            ("batch_size", 256),
        ] {
            set(&mut table, "cvae", key, toml::Value::Integer(value));
        }
        set(&mut table, "planner", "episodes", toml::Value::Integer(1));
        set(
            &mut table,
            "planner",
            "cem",
            toml::from_str::<toml::Value>("samples = 64\niterations = 2").unwrap(),
        );
        let config = dir.join(file);
        std::fs::write(&config, toml::to_string(&table).unwrap()).unwrap();

        let run = dir.join(kind);
        train(&TrainOptions {
            config: Some(config),
            out: run.clone(),
            quiet: true,
            ..TrainOptions::default()
        })
        .unwrap();
        let report = plan_run(&PlanOptions {
            run: run.clone(),
            plots: 0,
            quiet: true,
            ..PlanOptions::default()
        })
        .unwrap();
        let methods: Vec<&str> = report.rows.iter().map(|r| r.method).collect();
        assert_eq!(methods, ["flat", "higoc", "distance-higoc"], "{file}");
        assert_eq!(report.rows[0].plans_per_episode, 0.0, "{file}");
        // Subgoals in antmaze's xy goal space, a plan at least every 50 steps of the 700.
        assert!(
            report.rows[1].plans_per_episode >= 14.0,
            "{file}: {:?}",
            report.rows[1]
        );
    }
}

#[test]
fn the_demos_baseline_is_flat_iql_on_the_task_reward_with_the_demos_data_and_budget() {
    use subgoal::higoc::demo::{baseline_config, demo_config};
    use subgoal::train::config::{ExperimentConfig, SamplerKind};
    let run = std::path::Path::new("runs/demo/run");
    let demo = demo_config(true, 4).unwrap();
    let text = baseline_config(&demo, run).unwrap();
    let c = ExperimentConfig::parse(&text, std::path::Path::new("baseline.toml")).unwrap();
    let d = ExperimentConfig::parse(&demo, std::path::Path::new("experiment.toml")).unwrap();
    assert_eq!(c.env.name, d.env.name);
    assert_eq!(c.agent.kind, "iql");
    assert_eq!(
        c.sampler.kind,
        SamplerKind::Uniform,
        "trained on the task's own reward"
    );
    assert!(c.cvae.is_none() && c.planner.is_none());
    assert_eq!(
        c.dataset.path.as_deref(),
        Some(run.join("dataset.hdf5").as_path())
    );
    assert_eq!(
        (c.train.seed, c.train.steps, c.train.batch_size),
        (4, d.train.steps, d.train.batch_size)
    );
    // A demo that reads a file (`--set dataset.path=…`) gives its baseline the same file.
    let mut table: toml::Table = demo.parse().unwrap();
    let mut dataset = toml::Table::new();
    dataset.insert("path".into(), "data/m.hdf5".into());
    table.insert("dataset".into(), toml::Value::Table(dataset));
    let text = baseline_config(&toml::to_string(&table).unwrap(), run).unwrap();
    let c = ExperimentConfig::parse(&text, std::path::Path::new("b.toml")).unwrap();
    assert_eq!(
        c.dataset.path.as_deref(),
        Some(std::path::Path::new("data/m.hdf5"))
    );
}
