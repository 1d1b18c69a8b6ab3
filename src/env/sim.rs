//! Thin MuJoCo wrapper shared by every env: load, set state, step with a frame skip, read
//! bodies. It mirrors Gymnasium's `MujocoEnv` so the dynamics match the reference exactly:
//! `set_state` ends with `mj_forward`, a step writes `ctrl` then calls `mj_step` frame-skip
//! times and nothing else (so `xpos` read after a step is, as in Gymnasium, the kinematics of
//! the last sub-step's starting state).

use crate::error::{Error, Result};
use mujoco_rs::prelude::*;
use std::sync::Arc;

/// Routes MuJoCo's warnings to stderr, each distinct message once per process, instead of
/// its default handler, which prints every occurrence and appends it to `MUJOCO_LOG.TXT` in
/// whatever folder the command runs in (Gymnasium's half_cheetah.xml alone warns about a
/// deprecated attribute on every load: once per env copy and evaluation).
fn install_warning_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // SAFETY: MuJoCo reads this pointer when it warns; it is written once, before any
        // model of this process is loaded, and `warn_once` is safe to call from any thread.
        unsafe {
            mujoco_rs::mujoco_c::mju_user_warning = Some(warn_once);
        }
    });
}

unsafe extern "C" fn warn_once(message: *const std::os::raw::c_char) {
    static SEEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    if message.is_null() {
        return;
    }
    // SAFETY: MuJoCo passes a NUL-terminated string that lives for the call.
    let text = unsafe { std::ffi::CStr::from_ptr(message) }
        .to_string_lossy()
        .into_owned();
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    if !seen.contains(&text) {
        eprintln!("MuJoCo warning: {text} (shown once)");
        seen.push(text);
    }
}

pub struct Sim {
    env: &'static str,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    frame_skip: usize,
}

impl Sim {
    pub fn from_xml_string(
        env: &'static str,
        source_desc: &str,
        xml: &str,
        frame_skip: usize,
    ) -> Result<Self> {
        install_warning_handler();
        let model = MjModel::from_xml_string(xml).map_err(|e| Error::ModelLoad {
            env,
            source_desc: source_desc.to_string(),
            message: format!("{e:?}"),
        })?;
        Ok(Self::from_model(env, Arc::new(model), frame_skip))
    }

    pub fn from_model(env: &'static str, model: Arc<MjModel>, frame_skip: usize) -> Self {
        let data = MjData::new(model.clone());
        Self {
            env,
            model,
            data,
            frame_skip,
        }
    }

    /// A second simulation of the same model, in its initial state (a renderer's copy that
    /// mirrors an env's state without touching its data).
    pub fn twin(&self) -> Self {
        Self::from_model(self.env, self.model.clone(), self.frame_skip)
    }

    /// The world box spanned by the model's box geoms (a maze's walls) at the current state,
    /// as (min, max) xy; None without box geoms.
    pub fn box_geoms_xy_bounds(&self) -> Option<([f64; 2], [f64; 2])> {
        let (types, sizes) = (self.model.geom_type(), self.model.geom_size());
        let pos = self.data.geom_xpos();
        let mut bounds: Option<([f64; 2], [f64; 2])> = None;
        for g in 0..types.len() {
            if types[g] as i32 != mujoco_rs::mujoco_c::mjtGeom::mjGEOM_BOX as i32 {
                continue;
            }
            let (p, h) = (pos[g], sizes[g]);
            let (lo, hi) = bounds.get_or_insert(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]));
            for k in 0..2 {
                lo[k] = lo[k].min(p[k] - h[k]);
                hi[k] = hi[k].max(p[k] + h[k]);
            }
        }
        bounds
    }

    /// MuJoCo's data, for the renderer's scene update.
    pub(crate) fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    pub fn env_name(&self) -> &'static str {
        self.env
    }

    pub fn model(&self) -> &MjModel {
        &self.model
    }

    pub fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }

    pub fn nv(&self) -> usize {
        self.model.ffi().nv as usize
    }

    pub fn nu(&self) -> usize {
        self.model.ffi().nu as usize
    }

    pub fn timestep(&self) -> f64 {
        self.model.ffi().opt.timestep
    }

    pub fn frame_skip(&self) -> usize {
        self.frame_skip
    }

    /// Control period.
    pub fn dt(&self) -> f64 {
        self.timestep() * self.frame_skip as f64
    }

    /// The model's default pose (Gymnasium's `init_qpos`).
    pub fn init_qpos(&self) -> Vec<f64> {
        self.model.qpos0().to_vec()
    }

    /// Actuator control ranges as (low, high) pairs.
    pub fn ctrl_range(&self) -> Vec<[f64; 2]> {
        self.model.actuator_ctrlrange().to_vec()
    }

    pub fn body_id(&self, name: &str) -> Result<usize> {
        self.model
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| Error::Model {
                env: self.env,
                message: format!("model has no body named `{name}`"),
            })
    }

    pub fn body_xpos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub fn qvel_mut(&mut self) -> &mut [f64] {
        self.data.qvel_mut()
    }

    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        let (nq, nv) = (self.nq(), self.nv());
        if qpos.len() != nq {
            return Err(Error::StateDim {
                env: self.env,
                what: "qpos",
                expected: nq,
                got: qpos.len(),
            });
        }
        if qvel.len() != nv {
            return Err(Error::StateDim {
                env: self.env,
                what: "qvel",
                expected: nv,
                got: qvel.len(),
            });
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        Ok(())
    }

    /// MuJoCo's integration state (time, qpos, qvel, activations, solver warm start, ctrl,
    /// applied forces, …: `mjSTATE_INTEGRATION`) followed by every body's `xpos`. The
    /// positions are in because the envs read them before a step (forward progress, reacher's
    /// distance) and after a step they hold the last sub-step's kinematics, which a forward
    /// pass at the restored state would not reproduce.
    pub fn physics_state(&self) -> Vec<f64> {
        let spec = MjtState::mjSTATE_INTEGRATION as u32;
        let mut state = vec![0.0; self.model.state_size(spec)];
        self.data.read_state_into(spec, &mut state);
        state.extend(self.data.xpos().iter().flatten());
        state
    }

    /// Restores what [`Sim::physics_state`] returned (for the same model).
    pub fn set_physics_state(&mut self, state: &[f64]) -> Result<()> {
        let spec = MjtState::mjSTATE_INTEGRATION as u32;
        let integration = self.model.state_size(spec);
        let bodies = self.model.ffi().nbody as usize * 3;
        if state.len() != integration + bodies {
            return Err(Error::StateDim {
                env: self.env,
                what: "physics state",
                expected: integration + bodies,
                got: state.len(),
            });
        }
        self.data
            .set_state(&state[..integration], spec)
            .map_err(|e| Error::Model {
                env: self.env,
                message: format!("cannot restore the physics state: {e:?}"),
            })?;
        // The derived quantities of the restored state, then the saved body positions over
        // the forward pass's (see `physics_state`); the next `mj_step` recomputes them all.
        self.data.forward();
        // SAFETY: MuJoCo allocates `xpos` as nbody × 3 doubles for this data's model, and
        // nothing else borrows the data here.
        let xpos = unsafe { std::slice::from_raw_parts_mut(self.data.ffi_mut().xpos, bodies) };
        xpos.copy_from_slice(&state[integration..]);
        Ok(())
    }

    /// Resets MuJoCo's data to the model defaults (time, warm starts, activations), then sets
    /// the given state.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        self.data.reset();
        self.set_state(qpos, qvel)
    }

    pub fn set_ctrl(&mut self, ctrl: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
    }

    /// Writes `ctrl` and advances `frame_skip` physics steps.
    pub fn step(&mut self, ctrl: &[f64]) {
        self.set_ctrl(ctrl);
        for _ in 0..self.frame_skip {
            self.data.step();
        }
    }

    /// Raw `mj_step` once, for the bench's baseline.
    pub fn raw_mj_step(&mut self) {
        self.data.step();
    }
}
