//! Online `--seeds` members in lockstep: E TD3 (or HIRO) runs, each on its own thread with its
//! own env copies, replay buffer, log and checkpoints (the loop of `train::online`,
//! unchanged), whose TD3 agents are one batched model (`Td3::stack`; HIRO: one per level), so
//! that every exploring act and every update of the E runs is one call for all of them.
//!
//! Why: an online run makes one small actor forward and `updates_per_step` small updates per
//! env step. On a GPU each costs its kernel launches and readbacks whatever E, so E runs side
//! by side pay E times the launches for the same arithmetic; in lockstep the members pay them
//! once. On the CPU the members' env copies still step on their own threads.
//!
//! How: each member builds its agent as it would alone (fresh from its seed, or loaded from
//! its checkpoint) and [`Lockstep::join`]s. Once every member has joined or left, the agents
//! are stacked, and each member gets a [`LockstepMember`] that stands in for its agent. An
//! exploring act or an update deposits the member's request and waits; the last of the
//! members still training to deposit runs the one batched call and hands each its part
//! (members may act on different numbers of rows: HIRO's high level sets goals only for the
//! copies due for one).
//! Deterministic acting (evaluation), checkpoints and parameter norms use the member's
//! standalone agent ([`BatchedAgent::member`]), which carries its weights, optimizer moments
//! and acting stream, so a checkpoint is the one the member would write alone and a resume
//! continues exactly.
//!
//! HIRO members meet at two points, one per level (low, then high, when they join). Their
//! calls stay in step because HIRO asks its high level for goals at every exploring step,
//! for no rows where no copy of the member is due for one, and updates on a schedule that is
//! the same for all (`train::members` trains them as separate runs where a member's
//! high-level buffer could still be empty at its first update). The goal correction is one
//! batched deterministic act of all members ([`Agent::act_in_step`]); evaluation acts on the
//! member's standalone copy.
//!
//! A Ctrl-C stops every member at the same iteration: the members read the interrupt flag
//! at a turn of their own at the end of each iteration ([`Lockstep::interrupted`]), so they
//! checkpoint one step and resume as one model again.
//!
//! A member that stops (its steps done, `stop_at_return`, Ctrl-C, an error) leaves, and the
//! others go on: the model runs another member's request in its place and drops the result
//! (member rows never mix, so nothing the others compute depends on it). The members' calls
//! come in the same order (the same config but the seed, from the same step), so requests of
//! different kinds at one turn are a bug, reported to every member. Members that cannot be
//! stacked (at different steps on a resume) get their own agents back and train as separate
//! runs side by side; so does a member left alone.

use crate::agents::batched::BatchedAgent;
use crate::agents::td3::Td3;
use crate::agents::{Agent, AgentDims, Batch, Metrics};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

/// What a member asks of the batched model at its turn.
enum Request {
    /// Actions for the member's rows (`[n, obs_dim]`, n maybe 0) and their goals: exploring,
    /// or the policy's (HIRO's goal correction).
    Act {
        obs: Vec<f32>,
        goals: Option<Vec<f32>>,
        deterministic: bool,
    },
    /// One update on the member's batch.
    Update(Batch),
    /// The end of an iteration: whether to stop for a Ctrl-C there.
    Tick,
}

impl Request {
    fn kind(&self) -> &'static str {
        match self {
            Request::Act { .. } => "act",
            Request::Update(_) => "update",
            Request::Tick => "tick",
        }
    }
}

enum Reply {
    Act(Vec<f32>),
    Update(Metrics),
    Tick(bool),
}

enum Stage {
    /// Waiting for every member to join or leave.
    Joining,
    /// The joined members as one model, member `slots[k]` at index k.
    Batched {
        model: Box<dyn BatchedAgent>,
        slots: Vec<usize>,
    },
    /// The joined members train on their own agents (put back in `Table::joining`).
    Separate,
    /// Stacking failed (the message): the joined members' agents are gone with it.
    Failed(String),
}

struct Table {
    stage: Stage,
    /// The agents of members that joined, until stacked (or handed back).
    joining: Vec<Option<Td3>>,
    left: Vec<bool>,
    requests: Vec<Option<Request>>,
    replies: Vec<Option<std::result::Result<Reply, String>>>,
}

/// The meeting point of E online members' agents (HIRO's: of one level).
pub struct Lockstep {
    /// Each member's run folder, for its errors.
    runs: Vec<PathBuf>,
    /// What the members are ("TD3") for the lines on stderr that say whether they train as
    /// one model; None: no such lines.
    say: Option<&'static str>,
    /// The members' progress bars, which those lines go above.
    bars: Option<indicatif::MultiProgress>,
    table: Mutex<Table>,
    turn: Condvar,
}

impl std::fmt::Debug for Lockstep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lockstep")
            .field("runs", &self.runs)
            .finish()
    }
}

/// What [`Lockstep::join`] gives a member.
pub enum Joined {
    /// Its place in the batched model.
    Batched(LockstepMember),
    /// Its own agent back: it trains as a separate run.
    Alone(Box<Td3>),
}

impl Lockstep {
    /// A meeting point for the members training into `runs` (member e into `runs[e]`); `say`
    /// names them in the lines on stderr (None: quiet), printed above `bars` where given.
    pub fn new(
        runs: Vec<PathBuf>,
        say: Option<&'static str>,
        bars: Option<indicatif::MultiProgress>,
    ) -> Arc<Self> {
        let n = runs.len();
        Arc::new(Self {
            runs,
            say,
            bars,
            table: Mutex::new(Table {
                stage: Stage::Joining,
                joining: (0..n).map(|_| None).collect(),
                left: vec![false; n],
                requests: (0..n).map(|_| None).collect(),
                replies: (0..n).map(|_| None).collect(),
            }),
            turn: Condvar::new(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, Table> {
        self.table.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn wait<'a>(&self, table: MutexGuard<'a, Table>) -> MutexGuard<'a, Table> {
        self.turn.wait(table).unwrap_or_else(|p| p.into_inner())
    }

    /// A line on stderr, above the progress bars (`suspend`: also where they are hidden, as
    /// in a log file, where `println` would drop it).
    fn note(&self, line: String) {
        match &self.bars {
            Some(bars) => bars.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }

    fn failure(&self, e: usize, message: String) -> Error {
        Error::Run {
            path: self.runs[e].clone(),
            message: format!("the members' batched model: {message}"),
            fix: "train the seeds as separate runs (`subgoal train --seeds … --jobs N`)".into(),
        }
    }

    /// Member `e` brings its `agent` and waits for the others to join or leave; then it
    /// trains in the batched model, or alone where the agents cannot be stacked.
    pub fn join(self: &Arc<Self>, e: usize, agent: Td3) -> Result<Joined> {
        let dims = agent.dims();
        let mut table = self.lock();
        table.joining[e] = Some(agent);
        self.settle(&mut table);
        self.turn.notify_all();
        while matches!(table.stage, Stage::Joining) {
            table = self.wait(table);
        }
        match &table.stage {
            Stage::Batched { .. } => Ok(Joined::Batched(LockstepMember {
                lockstep: Arc::clone(self),
                e,
                dims,
                snapshot: Mutex::new(None),
            })),
            Stage::Failed(message) => Err(self.failure(e, message.clone())),
            _ => Ok(Joined::Alone(Box::new(
                table.joining[e].take().expect("handed back to its member"),
            ))),
        }
    }

    /// Member `e` is done (or never joined): the others no longer wait for it. Idempotent.
    pub fn leave(&self, e: usize) {
        let mut table = self.lock();
        if table.left[e] {
            return;
        }
        table.left[e] = true;
        match table.stage {
            Stage::Joining => self.settle(&mut table),
            Stage::Batched { .. } => self.run_turn(&mut table),
            Stage::Separate | Stage::Failed(_) => {}
        }
        self.turn.notify_all();
    }

    /// Once every member has joined or left: the joined agents as one model (two or more at
    /// one step), else each back to its member.
    fn settle(&self, table: &mut Table) {
        let n = self.runs.len();
        if !matches!(table.stage, Stage::Joining)
            || (0..n).any(|e| table.joining[e].is_none() && !table.left[e])
        {
            return;
        }
        let slots: Vec<usize> = (0..n).filter(|&e| table.joining[e].is_some()).collect();
        let steps: Vec<u64> = slots
            .iter()
            .map(|&e| table.joining[e].as_ref().expect("joined").steps())
            .collect();
        if slots.len() < 2 || steps.iter().any(|&s| s != steps[0]) {
            if let Some(what) = self.say
                && slots.len() >= 2
            {
                let at: Vec<String> = slots
                    .iter()
                    .zip(&steps)
                    .map(|(&e, s)| format!("{} after {s} updates", self.runs[e].display()))
                    .collect();
                self.note(format!(
                    "[train] the {what} members go on from different steps ({}): they train \
                     as separate runs side by side",
                    at.join(", ")
                ));
            }
            table.stage = Stage::Separate;
            return;
        }
        let members: Vec<Td3> = slots
            .iter()
            .map(|&e| table.joining[e].take().expect("joined"))
            .collect();
        table.stage = match Td3::stack(members) {
            Ok(model) => {
                if let Some(what) = self.say {
                    self.note(format!(
                        "[train] {} {what} members train side by side as one batched model, in \
                         lockstep (--jobs N trains them as separate runs)",
                        slots.len()
                    ));
                }
                Stage::Batched { model, slots }
            }
            Err(err) => Stage::Failed(err.to_string()),
        };
    }

    /// Runs the turn once every member still in the model has deposited its request.
    fn run_turn(&self, table: &mut Table) {
        let Table {
            stage,
            left,
            requests,
            replies,
            ..
        } = table;
        let Stage::Batched { model, slots } = stage else {
            return;
        };
        let active: Vec<usize> = slots.iter().copied().filter(|&e| !left[e]).collect();
        if active.is_empty() || active.iter().any(|&e| requests[e].is_none()) {
            return;
        }
        let taken: Vec<(usize, Request)> = active
            .iter()
            .map(|&e| (e, requests[e].take().expect("checked")))
            .collect();
        // A panic inside the model must not leave the other members waiting on replies that
        // never come: it is every member's error.
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            turn(model.as_mut(), slots, &taken)
        }))
        .unwrap_or_else(|panic| {
            let text = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(format!("the batched call panicked: {text}"))
        });
        match outcome {
            Ok(parts) => {
                for ((e, _), part) in taken.iter().zip(parts) {
                    replies[*e] = Some(Ok(part));
                }
            }
            Err(message) => {
                for (e, _) in &taken {
                    replies[*e] = Some(Err(message.clone()));
                }
            }
        }
    }

    /// Member `e`'s request, answered once all members still training asked theirs.
    fn call(&self, e: usize, request: Request) -> Result<Reply> {
        let mut table = self.lock();
        table.requests[e] = Some(request);
        self.run_turn(&mut table);
        self.turn.notify_all();
        loop {
            if let Some(reply) = table.replies[e].take() {
                return reply.map_err(|m| self.failure(e, m));
            }
            table = self.wait(table);
        }
    }

    /// Whether member `e` stops for a Ctrl-C at the end of this iteration. Members in the
    /// model see the interrupt flag as it was when the last of them reached this point, so
    /// all stop at the same step (and resume together, exactly); others read the flag.
    pub fn interrupted(&self, e: usize) -> Result<bool> {
        let in_model = {
            let table = self.lock();
            matches!(&table.stage, Stage::Batched { slots, .. } if slots.contains(&e))
                && !table.left[e]
        };
        if !in_model {
            return Ok(crate::interrupt::requested());
        }
        match self.call(e, Request::Tick)? {
            Reply::Tick(stop) => Ok(stop),
            _ => unreachable!("a tick's reply"),
        }
    }

    /// Member `e`'s standalone agent as it stands now, and the model's step count.
    fn member(&self, e: usize) -> Result<(u64, Box<dyn Agent>)> {
        let table = self.lock();
        match &table.stage {
            Stage::Batched { model, slots } => {
                let k = slots
                    .iter()
                    .position(|&s| s == e)
                    .expect("a member of the model");
                Ok((model.steps(), model.member(k)?))
            }
            _ => Err(self.failure(e, "the member is not in a batched model".into())),
        }
    }
}

/// One batched call over the model's members for the `taken` requests (member, request) of
/// those still training; a member that left gets the first request in its place. The replies
/// in `taken`'s order.
fn turn(
    model: &mut dyn BatchedAgent,
    slots: &[usize],
    taken: &[(usize, Request)],
) -> std::result::Result<Vec<Reply>, String> {
    let kind = taken[0].1.kind();
    if let Some((e, r)) = taken.iter().find(|(_, r)| r.kind() != kind) {
        return Err(format!(
            "the members are out of step: member {} asked to {kind}, member {e} to {}",
            taken[0].0,
            r.kind()
        ));
    }
    let request = |e: usize| {
        taken
            .iter()
            .find(|(m, _)| *m == e)
            .map_or(&taken[0].1, |(_, r)| r)
    };
    let text = |e: Error| e.to_string();
    match &taken[0].1 {
        Request::Tick => {
            let stop = crate::interrupt::requested();
            Ok(taken.iter().map(|_| Reply::Tick(stop)).collect())
        }
        Request::Act { deterministic, .. } => {
            let d = model.dims().obs_dim.max(1);
            let (mut rows, mut obs, mut goals) = (Vec::new(), Vec::new(), Vec::new());
            for &e in slots {
                let Request::Act {
                    obs: o,
                    goals: g,
                    deterministic: same,
                } = request(e)
                else {
                    unreachable!("one kind per turn (checked)")
                };
                if same != deterministic {
                    return Err(format!(
                        "the members are out of step: member {} asked for deterministic = \
                         {deterministic} actions, member {e} for {same}",
                        taken[0].0
                    ));
                }
                rows.push(o.len() / d);
                obs.extend_from_slice(o);
                goals.extend_from_slice(g.as_deref().unwrap_or_default());
            }
            let with_goals = model.dims().goal_dim > 0;
            let actions = model
                .act_rows(
                    &rows,
                    &obs,
                    with_goals.then_some(&goals[..]),
                    *deterministic,
                )
                .map_err(text)?;
            let a = model.dims().act_dim;
            let start = |k: usize| rows[..k].iter().sum::<usize>() * a;
            Ok(taken
                .iter()
                .map(|(e, _)| {
                    let k = slots.iter().position(|s| s == e).expect("in the model");
                    Reply::Act(actions[start(k)..start(k) + rows[k] * a].to_vec())
                })
                .collect())
        }
        Request::Update(_) => {
            let batches: Vec<Batch> = slots
                .iter()
                .map(|&e| match request(e) {
                    Request::Update(b) => b.clone(),
                    _ => unreachable!("one kind per turn (checked)"),
                })
                .collect();
            let mut metrics = model.update(&batches).map_err(text)?;
            Ok(taken
                .iter()
                .map(|(e, _)| {
                    let k = slots.iter().position(|s| s == e).expect("in the model");
                    Reply::Update(std::mem::take(&mut metrics[k]))
                })
                .collect())
        }
    }
}

/// Member `member`'s place among lockstep members (what `train::online` is handed through
/// [`super::TrainOptions::lockstep`]): one meeting point per level of its agent (TD3: one;
/// HIRO: low, high).
#[derive(Clone, Debug)]
pub struct LockstepSeat {
    pub levels: Vec<Arc<Lockstep>>,
    pub member: usize,
}

impl LockstepSeat {
    /// The member's `agent` of `level` joins the others ([`Lockstep::join`]): its place in
    /// their batched model, or the agent itself where they train as separate runs.
    pub fn seat(&self, level: usize, agent: Td3) -> Result<Box<dyn Agent>> {
        let Some(lockstep) = self.levels.get(level) else {
            return Ok(Box::new(agent));
        };
        Ok(match lockstep.join(self.member, agent)? {
            Joined::Batched(member) => Box::new(member),
            Joined::Alone(agent) => agent,
        })
    }

    /// The member trains without the others ([`Lockstep::leave`], every level).
    pub fn leave(&self) {
        for lockstep in &self.levels {
            lockstep.leave(self.member);
        }
    }

    /// How many members the batched model of the first level holds, where this member
    /// trains in it (None: it trains alone).
    pub fn members_in_model(&self) -> Option<usize> {
        let table = self.levels.first()?.lock();
        match &table.stage {
            Stage::Batched { slots, .. } if slots.contains(&self.member) => Some(slots.len()),
            _ => None,
        }
    }

    /// Whether to stop for a Ctrl-C at the end of this iteration ([`Lockstep::interrupted`]
    /// of the first level: the members of one stop together).
    pub fn interrupted(&self) -> Result<bool> {
        match self.levels.first() {
            Some(lockstep) => lockstep.interrupted(self.member),
            None => Ok(crate::interrupt::requested()),
        }
    }
}

/// Member e's agent inside the batched model: exploring acts and updates go through the
/// model in lockstep with the other members; the rest reads the member's standalone agent.
pub struct LockstepMember {
    lockstep: Arc<Lockstep>,
    e: usize,
    dims: AgentDims,
    /// The standalone agent at the model step it was taken, for evaluation episodes.
    snapshot: Mutex<Option<(u64, Box<dyn Agent>)>>,
}

impl LockstepMember {
    fn standalone(&self) -> Result<Box<dyn Agent>> {
        Ok(self.lockstep.member(self.e)?.1)
    }
}

impl Drop for LockstepMember {
    fn drop(&mut self) {
        self.lockstep.leave(self.e);
    }
}

impl Agent for LockstepMember {
    fn name(&self) -> &'static str {
        crate::agents::td3::NAME
    }

    fn dims(&self) -> AgentDims {
        self.dims
    }

    fn steps(&self) -> u64 {
        let table = self.lockstep.lock();
        match &table.stage {
            Stage::Batched { model, .. } => model.steps(),
            _ => 0,
        }
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics> {
        match self.lockstep.call(self.e, Request::Update(batch.clone()))? {
            Reply::Update(m) => Ok(m),
            _ => unreachable!("an update's reply"),
        }
    }

    fn act(&self, obs: &[f32], goals: Option<&[f32]>, deterministic: bool) -> Result<Vec<f32>> {
        if !deterministic {
            return self.act_in_step(obs, goals, deterministic);
        }
        // Evaluation: episodes of members end at different steps, so they act on their own
        // copy of the policy, taken again once the model has updated.
        let mut snapshot = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
        let steps = self.steps();
        if snapshot.as_ref().is_none_or(|(at, _)| *at != steps) {
            *snapshot = Some(self.lockstep.member(self.e)?);
        }
        let (_, agent) = snapshot.as_ref().expect("just taken");
        agent.act(obs, goals, deterministic)
    }

    fn act_in_step(
        &self,
        obs: &[f32],
        goals: Option<&[f32]>,
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        let request = Request::Act {
            obs: obs.to_vec(),
            goals: goals.map(<[f32]>::to_vec),
            deterministic,
        };
        match self.lockstep.call(self.e, request)? {
            Reply::Act(a) => Ok(a),
            _ => unreachable!("an act's reply"),
        }
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.standalone()?.save(dir)
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        Err(self.lockstep.failure(
            self.e,
            format!(
                "a member in lockstep cannot load {} (its agent is loaded before it joins)",
                dir.display()
            ),
        ))
    }

    fn param_norms(&self) -> Vec<(&'static str, f32)> {
        self.standalone()
            .map_or_else(|_| vec![("agent", f32::NAN)], |agent| agent.param_norms())
    }

    fn export_value(&self) -> Result<crate::planner::ValueModel> {
        self.standalone()?.export_value()
    }
}
