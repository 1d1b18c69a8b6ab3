//! The agents on a wgpu device (a real GPU, or lavapipe where there is none): a checkpoint
//! trained on the CPU acts the same on wgpu and continues there with its Adam moments, updates
//! there (the tensor-op Adam, the non-flex path) stay finite and track the CPU's fused Adam,
//! and a checkpoint written on wgpu carries its moments back to the CPU, for single agents and
//! for the batched E-member model. Kept tiny. On lavapipe, with the minimal autotuning the crate picks
//! for software adapters, both tests take about 80 s on two cores (over 7 min with cubecl's
//! default tuning). Machines with no wgpu adapter at all skip, saying so.

#[path = "common/wgpu.rs"]
mod wgpu_device;
use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use subgoal::agents::iql::{Iql, IqlConfig};
use subgoal::agents::td3_bc::Td3Bc;
use subgoal::agents::{Agent, AgentDims, Batch};
use subgoal::nn::mlp::MlpConfig;
use subgoal::nn::normalizer::InputNormalizer;
use wgpu_device::wgpu_or_skip;

const DIMS: AgentDims = AgentDims {
    obs_dim: 4,
    act_dim: 2,
    goal_dim: 2,
};

fn batch(rng: &mut SmallRng, b: usize) -> Batch {
    let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    Batch {
        obs: u(b * 4),
        actions: u(b * 2),
        rewards: u(b),
        next_obs: u(b * 4),
        masks: vec![1.0; b],
        goals: Some(u(b * 2)),
        next_goals: None,
        batch_size: b,
        obs_dim: 4,
        act_dim: 2,
        goal_dim: 2,
        returns: None,
    }
}

/// Two Adam moments files (`nn::adam`'s format: magic, parameter count, then per parameter a
/// flag and, when set, step count, length, m and v) hold the same steps and lengths, and m
/// and v within float tolerance (relative, with a floor at a ten-thousandth of each vector's
/// largest magnitude, so elements near zero do not demand digits the devices cannot share).
fn assert_same_moments(a: &std::path::Path, b: &std::path::Path) {
    struct Moments {
        t: i32,
        m: Vec<f32>,
        v: Vec<f32>,
    }
    fn parse(path: &std::path::Path) -> Vec<Option<Moments>> {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut at = 16;
        let mut take = |n: usize| {
            at += n;
            &bytes[at - n..at]
        };
        let floats = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let count = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        (0..count)
            .map(|_| {
                (take(1)[0] == 1).then(|| {
                    let t = i32::from_le_bytes(take(4).try_into().unwrap());
                    let len = u64::from_le_bytes(take(8).try_into().unwrap()) as usize;
                    let m = floats(take(4 * len));
                    let v = floats(take(4 * len));
                    Moments { t, m, v }
                })
            })
            .collect()
    }
    let (x, y) = (parse(a), parse(b));
    assert_eq!(x.len(), y.len(), "{}: parameter count", b.display());
    let close = |p: &[f32], q: &[f32], what: &str| {
        assert_eq!(p.len(), q.len(), "{}: {what} length", b.display());
        let floor = 1e-4 * p.iter().fold(0.0f32, |s, v| s.max(v.abs()));
        for (i, (u, w)) in p.iter().zip(q).enumerate() {
            assert!(
                (u - w).abs() <= 1e-3 * (u.abs() + w.abs()) + floor,
                "{}: {what}[{i}] = {w}, the CPU's {u}",
                b.display()
            );
        }
    };
    for (i, (p, q)) in x.iter().zip(&y).enumerate() {
        let (p, q) = match (p, q) {
            (Some(p), Some(q)) => (p, q),
            (None, None) => continue, // no gradient reaches it (on either device)
            _ => panic!("{}: parameter {i} stepped on one device only", b.display()),
        };
        assert_eq!(p.t, q.t, "{}: parameter {i}'s step count", b.display());
        close(&p.m, &q.m, "m");
        close(&p.v, &q.v, "v");
    }
}

/// Every `*.adam` file of the CPU checkpoint `cpu` is in the wgpu checkpoint `wgpu` too, with
/// the same moments ([`assert_same_moments`]); there is at least one.
fn assert_same_moments_files(cpu: &std::path::Path, wgpu: &std::path::Path) {
    let mut files: Vec<_> = std::fs::read_dir(cpu)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "adam"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no moments saved", cpu.display());
    for file in files {
        assert_same_moments(&file, &wgpu.join(file.file_name().unwrap()));
    }
}

#[test]
fn a_cpu_checkpoint_acts_and_trains_the_same_on_wgpu() {
    let Some(wgpu) = wgpu_or_skip("a_cpu_checkpoint_acts_and_trains_the_same_on_wgpu") else {
        return;
    };
    let net = MlpConfig::new(&[8, 8]);
    let config = IqlConfig {
        actor: net.clone(),
        critic: net.clone(),
        value: net,
        ..IqlConfig::default()
    };
    let mut rng = SmallRng::seed_from_u64(0);
    let mut cpu = Iql::new(
        config,
        DIMS,
        InputNormalizer::identity(4, 2),
        &Device::flex(),
    )
    .unwrap();
    let data: Vec<Batch> = (0..3).map(|_| batch(&mut rng, 8)).collect();
    cpu.update(&data[0]).unwrap();
    let dir = std::env::temp_dir().join(format!("subgoal-wgpu-{}", std::process::id()));
    cpu.save(&dir).unwrap();

    let mut gpu = Iql::from_checkpoint(&dir, &wgpu.device).unwrap();
    let obs: Vec<f32> = (0..3 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
    let goals: Vec<f32> = (0..3 * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (a, b) = (
        cpu.act(&obs, Some(&goals), true).unwrap(),
        gpu.act(&obs, Some(&goals), true).unwrap(),
    );
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-4),
        "cpu {a:?} vs wgpu {b:?}"
    );

    // Both continue from the checkpoint's Adam moments (step 1's), so the next two updates
    // agree too.
    cpu.load(&dir).unwrap();
    for batch in &data[1..] {
        let (mc, mg) = (
            cpu.update(batch).unwrap().read().unwrap(),
            gpu.update(batch).unwrap().read().unwrap(),
        );
        assert_eq!(mc.0.len(), mg.0.len(), "{mc:?} vs {mg:?}");
        for ((name, x), (other, y)) in mc.0.iter().zip(&mg.0) {
            assert_eq!(name, other);
            assert!(
                y.is_finite() && (x - y).abs() < 1e-3 * (1.0 + x.abs()),
                "{name}: cpu {x} vs wgpu {y}"
            );
        }
    }
    let (a, b) = (
        cpu.act(&obs, Some(&goals), true).unwrap(),
        gpu.act(&obs, Some(&goals), true).unwrap(),
    );
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-3),
        "after training: cpu {a:?} vs wgpu {b:?}"
    );
    // A wgpu checkpoint holds its moments (the same file as the CPU's), and they are the
    // CPU's within float tolerance; the CPU loads it.
    let (here, back) = (dir.with_extension("cpu"), dir.with_extension("wgpu"));
    cpu.save(&here).unwrap();
    gpu.save(&back).unwrap();
    assert_same_moments_files(&here, &back);
    Iql::from_checkpoint(&back, &Device::flex()).unwrap();
    // On wgpu itself a loaded agent continues where it stopped: two more updates (the
    // second's metrics see the first's step, which reads the moments) and the actions match
    // the agent that never stopped, to float rounding. Not bit for bit: cubecl's autotune
    // times candidate kernels for each new tensor layout, so the loaded agent's tensors may
    // get another kernel (another summation order) than the running agent's: one CI run saw
    // an actor loss one ulp apart (6.3151765 vs 6.315176), every other metric equal.
    let mut resumed = Iql::from_checkpoint(&back, &wgpu.device).unwrap();
    for _ in 0..2 {
        let next = batch(&mut rng, 8);
        let (x, y) = (
            gpu.update(&next).unwrap().read().unwrap(),
            resumed.update(&next).unwrap().read().unwrap(),
        );
        assert_eq!(x.0.len(), y.0.len(), "{x:?} vs {y:?}");
        for ((name, a), (other, b)) in x.0.iter().zip(&y.0) {
            assert_eq!(name, other);
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + a.abs()),
                "resumed on wgpu: {name} {a} vs {b}"
            );
        }
    }
    let (a, b) = (
        gpu.act(&obs, Some(&goals), true).unwrap(),
        resumed.act(&obs, Some(&goals), true).unwrap(),
    );
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5),
        "resumed on wgpu: {a:?} vs {b:?}"
    );
    for d in [&dir, &here, &back] {
        std::fs::remove_dir_all(d).unwrap();
    }

    // TD3+BC's two-pass update (frozen Q1) also runs there.
    let c = subgoal::agents::td3_bc::Td3BcConfig {
        actor: MlpConfig::new(&[8]),
        critic: MlpConfig::new(&[8]),
        ..Default::default()
    };
    let mut td3 = Td3Bc::new(c, DIMS, InputNormalizer::identity(4, 2), &wgpu.device).unwrap();
    for batch in &data {
        let m = td3.update(batch).unwrap().read().unwrap();
        assert!(m.0.iter().all(|(_, v)| v.is_finite()), "{m:?}");
    }
}

/// The batched E-member model (`agents::batched`) of every offline agent runs on wgpu and
/// follows the CPU's: two members (of two settings where the kind allows) built from the same
/// seeds, updated on the same batches, act alike and carry the same Adam moments out of the
/// batched model.
#[test]
fn batched_members_train_the_same_on_wgpu_as_on_the_cpu() {
    use subgoal::agents::batched;
    let Some(wgpu) = wgpu_or_skip("batched_members_train_the_same_on_wgpu_as_on_the_cpu") else {
        return;
    };
    let net = toml::Value::try_from(MlpConfig::new(&[8, 8])).unwrap();
    for kind in batched::KINDS {
        // Every network of the agent 8×8 (each agent reads only its own keys).
        let nets: &[&str] = match *kind {
            "iql" => &["actor", "critic", "value"],
            "td3_bc" | "cql" => &["actor", "critic"],
            "bc" => &["actor"],
            "awr" => &["actor", "value"],
            "bcq" => &["actor", "critic", "vae"],
            other => panic!("a batched kind this test does not know: {other}"),
        };
        let table = |seed: u64| {
            let mut t = toml::Table::new();
            t.insert("seed".into(), toml::Value::Integer(seed as i64));
            for n in nets {
                t.insert((*n).into(), net.clone());
            }
            toml::Value::Table(t)
        };
        // Member 1 of another setting: every key the kind lets members differ in is set to
        // a value unlike its default, so wgpu's per-member columns, Adam rates and Polyak
        // rates are exercised.
        let other_setting = || {
            let mut t = table(4);
            let keys = batched::per_member_keys(kind).expect("a batched kind");
            for key in keys {
                let value = match *key {
                    "discount" => toml::Value::Float(0.95),
                    "tau" => toml::Value::Float(0.02),
                    "expectile" => toml::Value::Float(0.85),
                    "beta" => toml::Value::Float(2.0),
                    "alpha" => toml::Value::Float(1.0),
                    "policy_noise" => toml::Value::Float(0.1),
                    "noise_clip" => toml::Value::Float(0.3),
                    "actor_lr_cosine_steps" => toml::Value::Integer(10),
                    "alpha_multiplier" => toml::Value::Float(0.5),
                    "temperature" => toml::Value::Float(2.0),
                    "cql_alpha" => toml::Value::Float(5.0),
                    "target_action_gap" => toml::Value::Float(0.5),
                    // Member 0 leaves both unbounded: an infinite bound beside a finite one.
                    "clip_diff_min" => toml::Value::Float(-0.5),
                    "clip_diff_max" => toml::Value::Float(1.0),
                    "reward_scale" => toml::Value::Float(2.0),
                    "reward_bias" => toml::Value::Float(-0.5),
                    "lambda" => toml::Value::Float(0.5),
                    "phi" => toml::Value::Float(0.2),
                    "kl_weight" => toml::Value::Float(1.0),
                    lr if lr == "lr" || lr.ends_with("_lr") => toml::Value::Float(1e-3),
                    other => panic!("{kind}: a per-member key this test does not set: {other}"),
                };
                t.as_table_mut().unwrap().insert((*key).into(), value);
            }
            t
        };
        let stack = |device: &Device| {
            let tables = [table(3), other_setting()];
            batched::build(kind, &tables, DIMS, InputNormalizer::identity(4, 2), device).unwrap()
        };
        let (mut cpu, mut gpu) = (stack(&Device::flex()), stack(&wgpu.device));
        let mut rng = SmallRng::seed_from_u64(5);
        for _ in 0..3 {
            let batches: Vec<Batch> = (0..2).map(|_| batch(&mut rng, 8)).collect();
            let (mc, mg) = (cpu.update(&batches).unwrap(), gpu.update(&batches).unwrap());
            for (e, (c, g)) in mc.into_iter().zip(mg).enumerate() {
                let (c, g) = (c.read().unwrap(), g.read().unwrap());
                assert_eq!(c.0.len(), g.0.len(), "{kind}: {c:?} vs {g:?}");
                for ((name, x), (other, y)) in c.0.iter().zip(&g.0) {
                    assert_eq!(name, other, "{kind}");
                    assert!(
                        y.is_finite() && (x - y).abs() < 1e-3 * (1.0 + x.abs()),
                        "{kind} member {e} {name}: cpu {x} vs wgpu {y}"
                    );
                }
            }
        }
        let obs: Vec<f32> = (0..3 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let goals: Vec<f32> = (0..3 * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
        for e in 0..2 {
            let a = cpu
                .member(e)
                .unwrap()
                .act(&obs, Some(&goals), true)
                .unwrap();
            let b = gpu
                .member(e)
                .unwrap()
                .act(&obs, Some(&goals), true)
                .unwrap();
            assert!(
                a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-3),
                "{kind} member {e}: cpu {a:?} vs wgpu {b:?}"
            );
            // The member's own optimizer moments, split off the batched model's on wgpu.
            let dir = std::env::temp_dir()
                .join(format!("subgoal-wgpu-{kind}-{e}-{}", std::process::id()));
            let (here, there) = (dir.join("cpu"), dir.join("wgpu"));
            cpu.member(e).unwrap().save(&here).unwrap();
            gpu.member(e).unwrap().save(&there).unwrap();
            assert_same_moments_files(&here, &there);
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}

/// Goal-conditioned TD3 members as one model (HIRO's levels in lockstep) on wgpu as on the
/// CPU: updates whose batches carry goals of s', and acts on a different number of rows per
/// member (none for one), deterministic and exploring (the same noise streams).
#[test]
fn td3_members_with_next_goals_and_rows_of_their_own_on_wgpu() {
    use subgoal::agents::td3::{Td3, Td3Config};
    let Some(wgpu) = wgpu_or_skip("td3_members_with_next_goals_and_rows_of_their_own_on_wgpu")
    else {
        return;
    };
    // Lockstep members call a batched model from several threads: one cubecl stream for all
    // (set when the device opened; per-thread streams gave NaN there).
    {
        use burn_cubecl::cubecl::config::{
            CubeClRuntimeConfig, RuntimeConfig, streaming::StreamPolicy,
        };
        let policy = CubeClRuntimeConfig::get().streaming.policy;
        assert_eq!(policy, StreamPolicy::Single, "cubecl's stream policy");
    }
    let stack = |device: &Device| {
        let member = |seed| {
            let config = Td3Config {
                actor: MlpConfig::new(&[8, 8]),
                critic: MlpConfig::new(&[8, 8]),
                seed,
                ..Td3Config::default()
            };
            Td3::new(config, DIMS, InputNormalizer::identity(4, 2), device).unwrap()
        };
        Td3::stack(vec![member(3), member(4)]).unwrap()
    };
    let (mut cpu, mut gpu) = (stack(&Device::flex()), stack(&wgpu.device));
    let mut rng = SmallRng::seed_from_u64(8);
    for _ in 0..4 {
        let batches: Vec<Batch> = (0..2)
            .map(|_| {
                let mut b = batch(&mut rng, 8);
                b.next_goals = Some((0..8 * 2).map(|_| rng.random_range(-1.0..1.0)).collect());
                b
            })
            .collect();
        let (mc, mg) = (cpu.update(&batches).unwrap(), gpu.update(&batches).unwrap());
        for (c, g) in mc.into_iter().zip(mg) {
            for ((name, x), (_, y)) in c.read().unwrap().0.iter().zip(&g.read().unwrap().0) {
                assert!(
                    y.is_finite() && (x - y).abs() < 1e-3 * (1.0 + x.abs()),
                    "{name}: cpu {x} vs wgpu {y}"
                );
            }
        }
    }
    for rows in [[3usize, 0], [0, 2], [2, 5]] {
        let n: usize = rows.iter().sum();
        let obs: Vec<f32> = (0..n * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let goals: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
        for deterministic in [true, false] {
            let a = cpu
                .act_rows(&rows, &obs, Some(&goals), deterministic)
                .unwrap();
            let b = gpu
                .act_rows(&rows, &obs, Some(&goals), deterministic)
                .unwrap();
            assert_eq!((a.len(), b.len()), (n * 2, n * 2));
            assert!(
                a.iter()
                    .zip(&b)
                    .all(|(x, y)| y.is_finite() && (x - y).abs() < 1e-3),
                "rows {rows:?} deterministic {deterministic}: cpu {a:?} vs wgpu {b:?}"
            );
        }
    }
}
