//! `subgoal export`: a trained run's acting policy for use outside the framework.
//!
//! Writes into the output folder
//! - `policy.safetensors`: per layer `layers.{i}.weight` `[in, out]` and `layers.{i}.bias`
//!   `[out]`, float32 (the safetensors format: a little-endian u64 header length, a JSON
//!   header of dtype / shape / byte offsets, the raw bytes);
//! - `policy.json`: the layer list, the activations, obs / goal / action dims, the env and its
//!   action box, and where the numbers came from (run, agent, step);
//! - `reference.json`: a few of the env's reset observations (and goals) with the actions
//!   the framework's own `act` gave them, so any rebuild can check itself;
//! - `subgoal_policy.py`: a NumPy module that rebuilds the policy (`load(dir).act(obs)`,
//!   `.torch()` for a PyTorch module) and checks itself against `reference.json`.
//!
//! The policy is [`Agent::export_policy`]: the deterministic action the framework evaluates
//! with, the observation (and goal) normaliser folded into the first layer, so the module
//! takes raw observations. ONNX is not written: no maintained Rust crate writes ONNX graphs
//! without a protobuf toolchain; `policy.torch()` then `torch.onnx.export` gives one.

use super::checkpoint;
use crate::agents::registry;
use crate::error::{Error, Result};
use crate::planner::mlp::{Activation, FlatMlp, Scratch};
use serde_json::json;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "subgoal-policy/1";
/// The Python module written beside the weights.
pub const PYTHON_MODULE: &str = include_str!("subgoal_policy.py");
/// Reset observations in `reference.json`.
const REFERENCE_ROWS: usize = 8;

/// What [`export_run`] wrote.
#[derive(Clone, Debug)]
pub struct ExportSummary {
    pub files: Vec<PathBuf>,
    pub agent: String,
    pub env: String,
    pub step: u64,
    /// Largest |exported MLP − the agent's own act| over the reference rows.
    pub max_diff: f32,
}

fn run_err(run: &Path, message: impl Into<String>, fix: impl Into<String>) -> Error {
    Error::Run {
        path: run.to_path_buf(),
        message: message.into(),
        fix: fix.into(),
    }
}

fn activation_name(a: Activation) -> &'static str {
    match a {
        Activation::Identity => "identity",
        Activation::Relu => "relu",
        Activation::Tanh => "tanh",
    }
}

/// The safetensors bytes of `tensors` ((name, shape, values), float32), with `metadata`.
pub fn safetensors_bytes(
    tensors: &[(String, Vec<usize>, &[f32])],
    metadata: &serde_json::Map<String, serde_json::Value>,
) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::Value::Object(metadata.clone()),
    );
    let mut offset = 0usize;
    for (name, shape, values) in tensors {
        let bytes = values.len() * 4;
        header.insert(
            name.clone(),
            json!({"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + bytes]}),
        );
        offset += bytes;
    }
    let mut text = serde_json::Value::Object(header).to_string();
    // The format pads the header with spaces to an 8-byte boundary.
    while (8 + text.len()) % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + offset);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    for (_, _, values) in tensors {
        for v in *values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Exports `run`'s policy (its last checkpoint) into `out`; see the module docs.
pub fn export_run(run: &Path, out: &Path) -> Result<ExportSummary> {
    let cfg = super::config::load_run_config(
        run,
        "pass the --out folder of `subgoal train` (one member of a --seeds run: RUN/seed-N)",
    )?;
    if let Some(online) = &cfg.online {
        use super::online::OnlineAlgorithm;
        match online.algorithm {
            OnlineAlgorithm::Td3 => {}
            OnlineAlgorithm::Hiro => {
                return Err(run_err(
                    run,
                    "a HIRO run acts through two policies (goals every c steps, then actions)",
                    "export a single-level run (td3, or an offline bc/td3_bc/iql/cql/awr run)",
                ));
            }
            OnlineAlgorithm::GoalTd3 => {
                return Err(run_err(
                    run,
                    "the goal-reaching ant acts on its heading-frame input (ant_reacher::policy_input), \
                     not on the env's observation",
                    "use it inside the framework (subgoal collect --policy RUN, subgoal reacher)",
                ));
            }
        }
    }
    let dir = checkpoint::usable_dir(run)?.ok_or_else(|| {
        run_err(
            run,
            "no checkpoint in this run folder",
            "train it first (subgoal train --out RUN)",
        )
    })?;
    let step = checkpoint::load_state(&dir)?.step;
    let device = crate::nn::device::ChosenDevice::cpu("export reads the weights on the CPU").device;
    let agent = registry::load_checkpoint(&dir, &device)?;
    let mlp: FlatMlp = agent.export_policy()?;
    let dims = agent.dims();

    // Reference rows: reset observations of the run's env, with its goals.
    let mut env = crate::env::make(&cfg.env.name)?;
    let spec = env.spec().clone();
    let (mut obs, mut goals) = (Vec::new(), Vec::new());
    for i in 0..REFERENCE_ROWS {
        obs.extend(env.reset(1_000 + i as u64));
        if dims.goal_dim > 0 {
            let g = env
                .desired_goal()
                .ok_or(Error::NotGoalConditioned { env: spec.name })?;
            goals.extend_from_slice(g);
        }
    }
    let goal_arg = (dims.goal_dim > 0).then_some(goals.as_slice());
    let actions = agent.act(&obs, goal_arg, true)?;
    let input: Vec<f32> = (0..REFERENCE_ROWS)
        .flat_map(|i| {
            let o = &obs[i * dims.obs_dim..(i + 1) * dims.obs_dim];
            let g = &goals
                [(i * dims.goal_dim).min(goals.len())..((i + 1) * dims.goal_dim).min(goals.len())];
            o.iter().chain(g).copied().collect::<Vec<_>>()
        })
        .collect();
    let mut exported = vec![0.0f32; REFERENCE_ROWS * dims.act_dim];
    mlp.forward(
        &input,
        REFERENCE_ROWS,
        &mut Scratch::default(),
        &mut exported,
    );
    let max_diff = exported
        .iter()
        .zip(&actions)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    if !(max_diff <= 1e-4) {
        return Err(run_err(
            run,
            format!("the exported network's actions differ from the agent's by {max_diff}"),
            "report this as a bug (the normaliser fold or the head cut is wrong for this agent)",
        ));
    }

    let names: Vec<(String, String)> = (0..mlp.layers.len())
        .map(|i| (format!("layers.{i}.weight"), format!("layers.{i}.bias")))
        .collect();
    let mut tensors: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
    for (layer, (w, b)) in mlp.layers.iter().zip(&names) {
        tensors.push((w.clone(), vec![layer.inputs, layer.outputs], &layer.weight));
        tensors.push((b.clone(), vec![layer.outputs], &layer.bias));
    }
    let mut metadata = serde_json::Map::new();
    metadata.insert("format".into(), FORMAT.into());
    metadata.insert("agent".into(), agent.name().into());
    metadata.insert("env".into(), spec.name.into());
    let meta = json!({
        "format": FORMAT,
        "agent": agent.name(),
        "env": spec.name,
        "run": run.display().to_string(),
        "step": step,
        "git_commit": super::run_record::GIT_COMMIT,
        "obs_dim": dims.obs_dim,
        "goal_dim": dims.goal_dim,
        "act_dim": dims.act_dim,
        "input": "the raw observation, then the raw goal (the training normaliser is folded into layer 0)",
        "output": "the deterministic action in [-1, 1]; env_action maps it onto the env's box",
        "hidden_activation": activation_name(mlp.hidden),
        "output_activation": activation_name(mlp.output),
        "layers": names.iter().map(|(w, b)| json!({"weight": w, "bias": b})).collect::<Vec<_>>(),
        "action_low": spec.action_low,
        "action_high": spec.action_high,
    });
    let reference = json!({
        "obs": obs.chunks(dims.obs_dim).collect::<Vec<_>>(),
        "goal": if dims.goal_dim > 0 { json!(goals.chunks(dims.goal_dim).collect::<Vec<_>>()) } else { serde_json::Value::Null },
        "actions": actions.chunks(dims.act_dim).collect::<Vec<_>>(),
    });
    let files = [
        ("policy.safetensors", safetensors_bytes(&tensors, &metadata)),
        (
            "policy.json",
            serde_json::to_string_pretty(&meta)
                .expect("plain data")
                .into_bytes(),
        ),
        (
            "reference.json",
            serde_json::to_string(&reference)
                .expect("plain data")
                .into_bytes(),
        ),
        ("subgoal_policy.py", PYTHON_MODULE.as_bytes().to_vec()),
    ];
    let mut written = Vec::new();
    for (name, bytes) in files {
        let path = out.join(name);
        crate::files::write_atomic(&path, &bytes)?;
        written.push(path);
    }
    Ok(ExportSummary {
        files: written,
        agent: agent.name().to_string(),
        env: spec.name.to_string(),
        step,
        max_diff,
    })
}
