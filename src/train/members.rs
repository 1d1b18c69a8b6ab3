//! `subgoal train --seeds 0..8`: E seeds of one offline experiment trained at once as one
//! batched model (`agents::batched`), with one complete run folder per seed.
//!
//! Layout: `OUT/seed-<s>/` for every seed s, each what `subgoal train` writes for that seed
//! alone (`config.toml` with `train.seed = s`, `metrics.jsonl`, `checkpoint/`, `plots/`), so
//! `subgoal eval`, `subgoal plan` and sweep reports read a member like any run. Per step,
//! member e draws batch k from its own sampler stream (seed s_e, step k) — the batch the
//! separate run would draw — and one batched update steps every member. Metrics, NaN checks,
//! evaluations (each member on its own seed's episodes) and checkpoints are per member.
//!
//! All members train on one dataset: a collected one (`[dataset.collect]`) is collected once
//! into `OUT/dataset.hdf5` with `collect.seed` (default: the first seed) and linked into every
//! member's folder (a hard link, a copy where links fail), and every member's `config.toml`
//! records that seed, so a member rerun alone, or planned with (`subgoal plan`), has the same
//! data.
//!
//! A HiGOC experiment (`[cvae]`) first trains every member's subgoal CVAE into its folder
//! (`seed-<s>/cvae`, seeded by s, as its run alone would), and each member's noisy goals come
//! from its own CVAE; the low levels then train as one batched model. Each member folder is a
//! complete HiGOC run: `subgoal plan --run OUT/seed-<s>` plans with it.
//!
//! A sweep with `batch_settings` trains its groups through [`train_members`]: members that
//! may also differ in their agents' per-member hyperparameters, in run folders it names.
//!
//! `--resume` continues every member from its checkpoint (they are written together, so they
//! are at the same step).
//!
//! An online experiment (`[online]`: TD3, HIRO) gets the same layout, each member the run
//! `subgoal train` trains alone ([`train_online_seeds`]): each steps its own env copies into
//! its own buffer on its own thread, and their agents (HIRO: each level) are one batched
//! model in lockstep (`train::lockstep`), or, with `--jobs N`, separate runs.

use super::checkpoint;
use super::config::ExperimentConfig;
use super::lockstep::{Lockstep, LockstepSeat};
use super::online::{OnlineAlgorithm, OnlineSection};
use super::runner::OnlineMembers;
use super::runner::{
    RowReturns, RunLog, Sampling, TrainOptions, TrainSummary, already_done, empty_batch,
    goal_space, load_dataset, normalizer, resume_is_done, run_err,
};
use crate::agents::AgentDims;
use crate::agents::batched;
use crate::data::GoalSpace;
use crate::error::Result;
use crate::nn::device::resolve_device;
use crate::progress::progress_bar;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The most seeds one `--seeds` run trains (one member folder and one slice of the batched
/// model each).
pub const MAX_MEMBERS: usize = 1024;

/// "--seeds …: N seeds, more than one run trains", with the fix.
fn too_many(text: &str, count: u128) -> String {
    let text = match text.char_indices().nth(40) {
        Some((at, _)) => format!("{}…", &text[..at]),
        None => text.to_string(),
    };
    format!(
        "--seeds {text:?}: {count} seeds, but one run trains at most {MAX_MEMBERS} (one \
         member folder each); fix: split them into several runs, each with its own --out \
         and at most {MAX_MEMBERS} seeds (e.g. --seeds 0..{MAX_MEMBERS}, then --seeds \
         {MAX_MEMBERS}..{})",
        2 * MAX_MEMBERS
    )
}

/// Seeds from `A..B` (B excluded, as in Rust), `A..=B`, or a comma list `0,3,7`; at most
/// [`MAX_MEMBERS`].
pub fn parse_seeds(text: &str) -> std::result::Result<Vec<u64>, String> {
    let bad = |why: &str| format!("--seeds {text:?}: {why} (write 0..8, 0..=7 or 0,3,7)");
    let num = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|_| bad("not a seed number"))
    };
    let range = |a: u64, end: u128| {
        let count = end.saturating_sub(u128::from(a));
        if count > MAX_MEMBERS as u128 {
            return Err(too_many(text, count));
        }
        Ok((0..count as u64).map(|i| a + i).collect::<Vec<u64>>())
    };
    let seeds: Vec<u64> = if let Some((a, b)) = text.split_once("..=") {
        range(num(a)?, u128::from(num(b)?) + 1)?
    } else if let Some((a, b)) = text.split_once("..") {
        range(num(a)?, u128::from(num(b)?))?
    } else {
        let count = text.split(',').count();
        if count > MAX_MEMBERS {
            return Err(too_many(text, count as u128));
        }
        text.split(',')
            .map(num)
            .collect::<std::result::Result<_, _>>()?
    };
    if seeds.is_empty() {
        return Err(bad("no seeds"));
    }
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != seeds.len() {
        return Err(bad("a seed appears twice"));
    }
    Ok(seeds)
}

/// Member `seed`'s config in a `--seeds` run of `seeds` on `base`: its own `train.seed`, and
/// the collected dataset's `collect.seed` (unset: the first seed) that all members share.
/// What its `config.toml` records.
pub fn member_config(base: &ExperimentConfig, seeds: &[u64], seed: u64) -> ExperimentConfig {
    let mut c = base.clone();
    if let (Some(collect), Some(&first)) = (&mut c.dataset.collect, seeds.first()) {
        collect.seed.get_or_insert(first);
    }
    c.train.seed = seed;
    c
}

/// The run folder of `seed` under `out`.
pub fn member_dir(out: &Path, seed: u64) -> PathBuf {
    out.join(format!("seed-{seed}"))
}

/// Trains (or resumes) every seed's run; see the module docs. One summary per seed. Holds
/// `opts.out`'s lock ([`super::lock`]) while it trains.
pub fn train_seeds(opts: &TrainOptions, seeds: &[u64]) -> Result<Vec<TrainSummary>> {
    let _lock = super::lock::lock_folder(&opts.out, "train")?;
    super::runner::check_sets(opts)?;
    let runs: Vec<PathBuf> = seeds.iter().map(|&s| member_dir(&opts.out, s)).collect();
    let summaries = if let Some(base) = online_base(opts, &runs)? {
        train_online_seeds(opts, seeds, &runs, base)?
    } else {
        if matches!(opts.online_members, OnlineMembers::Separate(_)) && !opts.quiet {
            eprintln!(
                "note: --jobs trains online members as separate runs; these offline seeds \
                 train as one batched model"
            );
        }
        train_members(opts, seeds, &runs, None)?
    };
    // The mean over the seeds, beside the members' own plots.
    super::compare::write_seeds_plots(&opts.out)?;
    Ok(summaries)
}

/// The experiment of a `--seeds` run and the file it came from, where it is online: the
/// given config, or on `--resume` the first member's `config.toml` there is (members differ
/// only in their seed). `None` for an offline one, and where no config is found
/// ([`train_members`] says what is missing).
fn online_base(
    opts: &TrainOptions,
    runs: &[PathBuf],
) -> Result<Option<(ExperimentConfig, PathBuf)>> {
    let source = if opts.resume {
        runs.iter()
            .map(|r| r.join("config.toml"))
            .find(|p| p.exists())
    } else {
        opts.config.clone()
    };
    let Some(source) = source else {
        return Ok(None);
    };
    let cfg = if opts.resume {
        ExperimentConfig::load(&source)?
    } else {
        ExperimentConfig::load_with_sets(&source, &opts.sets)?
    };
    Ok(cfg.online.is_some().then_some((cfg, source)))
}

/// The meeting points of lockstep members training into `runs` (one per level of their
/// agent), or none where they train as separate runs: HIRO members whose updates start
/// within a copy's first c steps (where one member's high-level buffer may still be empty
/// and another's not, so their updates would not keep in step), which stderr says.
fn lockstep_levels(
    online: &OnlineSection,
    runs: &[PathBuf],
    quiet: bool,
    bars: &indicatif::MultiProgress,
) -> Vec<Arc<Lockstep>> {
    let what = match online.algorithm {
        OnlineAlgorithm::Td3 => "TD3",
        OnlineAlgorithm::Hiro => "HIRO",
        OnlineAlgorithm::GoalTd3 => "goal-conditioned TD3",
    };
    let say = (!quiet).then_some(what);
    match online.algorithm {
        OnlineAlgorithm::Td3 => vec![Lockstep::new(runs.to_vec(), say, Some(bars.clone()))],
        // Its buffers fill as episodes end, at other steps in other members: no lockstep.
        OnlineAlgorithm::GoalTd3 => {
            if !quiet {
                eprintln!("[train] {what} members train as separate runs, one after another");
            }
            Vec::new()
        }
        OnlineAlgorithm::Hiro => {
            let (c, envs) = (online.hiro.c as u64, online.envs.max(1) as u64);
            if online.warmup <= c.saturating_sub(1) * envs {
                if !quiet {
                    eprintln!(
                        "[train] the HIRO members train as separate runs, one after another: \
                         their updates start within the first c = {c} steps of an env copy \
                         (warmup {} ≤ (c − 1) × {envs} envs), before every member has a \
                         high-level transition; a longer warmup trains them as one model",
                        online.warmup
                    );
                }
                return Vec::new();
            }
            // One note for both levels: the low one's.
            vec![
                Lockstep::new(runs.to_vec(), say, Some(bars.clone())),
                Lockstep::new(runs.to_vec(), None, None),
            ]
        }
    }
}

/// `--seeds` on an online experiment: member e trains into `runs[e]` with
/// `train.seed = seeds[e]`, the run it would train alone. With [`OnlineMembers::Lockstep`]
/// (the default) the members train side by side in lockstep, their agents one batched model
/// (HIRO: one per level; [`super::lockstep`], [`lockstep_levels`]); with
/// [`OnlineMembers::Separate`]`(n)` as separate runs, n of them side by side (each steps its own env copies on its config's threads). On
/// `--resume` each member goes on
/// as `subgoal train --resume` would take it (a finished one is done, one a Ctrl-C stopped
/// continues from its checkpoint, exactly on the CPU), and one with no checkpoint yet (not
/// reached before the stop) starts. A Ctrl-C stops the members training, and no other
/// starts; the error names the command that goes on. A member that fails does not stop the
/// others; its error is returned once they are done.
pub fn train_online_seeds(
    opts: &TrainOptions,
    seeds: &[u64],
    runs: &[PathBuf],
    (base, source): (ExperimentConfig, PathBuf),
) -> Result<Vec<TrainSummary>> {
    if !opts.resume
        && let Some(run) = runs
            .iter()
            .find(|r| checkpoint::checkpoint_dir(r).is_some())
    {
        return Err(run_err(
            run,
            "this member's run folder already has a checkpoint",
            "pass --resume to continue the seeds, or choose another --out",
        ));
    }
    let online = base.online.as_ref().expect("an online experiment");
    // The members' bars (drawn when more than one trains at a time), which notes go above.
    let group = crate::progress::new_group();
    let lockstep = opts.online_members == OnlineMembers::Lockstep;
    let levels = if lockstep && seeds.len() > 1 {
        lockstep_levels(online, runs, opts.quiet, &group)
    } else {
        Vec::new()
    };
    let jobs = match (levels.is_empty(), opts.online_members) {
        (false, _) => seeds.len(),
        // Lockstep with no batched levels (one member, or HIRO members whose warm-up lies
        // within a copy's first c steps): one after another.
        (true, OnlineMembers::Lockstep) => 1,
        (true, OnlineMembers::Separate(n)) => n.clamp(1, seeds.len().max(1)),
    };
    let bars = (jobs > 1 && !opts.quiet).then_some(group);
    // Above the bars, and also where they are hidden (a log file: `println` would drop it).
    let say = |line: String| match &bars {
        Some(group) => group.suspend(|| eprintln!("{line}")),
        None => eprintln!("{line}"),
    };
    let leave = |e: usize| {
        for lockstep in &levels {
            lockstep.leave(e);
        }
    };
    let train_member = |e: usize| {
        let (seed, run) = (seeds[e], &runs[e]);
        if !opts.quiet {
            say(format!(
                "[train] seed {seed} ({} of {}): {}",
                e + 1,
                seeds.len(),
                run.display()
            ));
        }
        let member = TrainOptions {
            config: None,
            out: run.clone(),
            resume: false,
            progress: bars.clone(),
            lockstep: (!levels.is_empty()).then(|| LockstepSeat {
                levels: levels.clone(),
                member: e,
            }),
            ..opts.clone()
        };
        let outcome = if opts.resume && checkpoint::checkpoint_dir(run).is_some() {
            super::runner::train(&TrainOptions {
                resume: true,
                ..member
            })
        } else {
            super::runner::train_loaded(&member, member_config(&base, seeds, seed), None, &source)
        };
        // Done, stopped or failed (before joining too): the other members stop waiting for it.
        leave(e);
        outcome
    };
    // Members in order, each taken by the next free worker; none starts after a Ctrl-C.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let outcomes: Vec<std::sync::Mutex<Option<Result<TrainSummary>>>> =
        seeds.iter().map(|_| Default::default()).collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let e = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(slot) = outcomes.get(e) else { break };
                    if crate::interrupt::requested() {
                        // Not started; lockstep members stop waiting for it.
                        leave(e);
                        continue;
                    }
                    let outcome = train_member(e);
                    *slot.lock().unwrap_or_else(|p| p.into_inner()) = Some(outcome);
                }
            });
        }
    });
    let mut summaries = Vec::with_capacity(seeds.len());
    let (mut stopped, mut failed) = (Vec::new(), None);
    for (e, slot) in outcomes.into_iter().enumerate() {
        match slot.into_inner().unwrap_or_else(|p| p.into_inner()) {
            Some(Ok(summary)) => summaries.push(summary),
            Some(Err(crate::Error::Interrupted { what, .. })) => stopped.push(what),
            Some(Err(other)) => {
                failed.get_or_insert(other);
            }
            None => stopped.push(format!("{} not started", runs[e].display())),
        }
    }
    if !stopped.is_empty() {
        // The stop is what the command reports; a member that failed meanwhile is said too.
        if let Some(e) = &failed {
            eprintln!("error: {e}");
        }
        let list: Vec<String> = seeds.iter().map(u64::to_string).collect();
        return Err(crate::interrupt::stopped(
            format!(
                "{} ({} of {} members done)",
                stopped.join("; "),
                summaries.len(),
                seeds.len()
            ),
            format!(
                "subgoal train --out {} --seeds {} --resume",
                opts.out.display(),
                list.join(",")
            ),
        ));
    }
    match failed {
        Some(e) => Err(e),
        None => Ok(summaries),
    }
}

/// [`train_seeds`] for members that may also differ in their agents' per-member
/// hyperparameters (`agents::batched::per_member_keys`; a sweep's settings): member e trains
/// with seed `seeds[e]` into `runs[e]`, and with `agents[e]` as its `[agent.config]` where
/// given (fresh and resumed runs alike), the config's own otherwise. Seeds may repeat.
pub fn train_members(
    opts: &TrainOptions,
    seeds: &[u64],
    runs: &[PathBuf],
    agents: Option<&[toml::Table]>,
) -> Result<Vec<TrainSummary>> {
    let root = opts.out.clone();
    assert!(
        runs.len() == seeds.len() && agents.is_none_or(|a| a.len() == seeds.len()),
        "train_members: one run folder (and agent table) per member"
    );
    if seeds.len() > MAX_MEMBERS {
        return Err(run_err(
            &root,
            format!(
                "--seeds: {} seeds, but one run trains at most {MAX_MEMBERS}",
                seeds.len()
            ),
            "split the seeds into several runs, each with its own --out",
        ));
    }
    if opts.resume {
        finish_member_commits(runs)?;
    }
    let ckpts: Vec<Option<PathBuf>> = runs.iter().map(|r| checkpoint::checkpoint_dir(r)).collect();
    let (mut base, source) = if opts.resume {
        if let Some((run, _)) = runs.iter().zip(&ckpts).find(|(_, c)| c.is_none()) {
            return Err(run_err(
                run,
                "--resume --seeds: this member has no checkpoint",
                "resume with the seeds the run was started with, or train without --resume",
            ));
        }
        (
            ExperimentConfig::load(&runs[0].join("config.toml"))?,
            runs[0].join("config.toml"),
        )
    } else {
        if let Some((run, _)) = runs.iter().zip(&ckpts).find(|(_, c)| c.is_some()) {
            return Err(run_err(
                run,
                "this member's run folder already has a checkpoint",
                "pass --resume to continue the seeds, or choose another --out",
            ));
        }
        let file = opts
            .config
            .as_ref()
            .ok_or_else(|| run_err(&root, "no experiment config given", "pass --config FILE"))?;
        (
            ExperimentConfig::load_with_sets(file, &opts.sets)?,
            super::config::path_with_sets(file, &opts.sets),
        )
    };
    if let Some(s) = opts.steps {
        if s == 0 {
            return Err(run_err(&root, "--steps 0", "train for at least one step"));
        }
        base.train.steps = s;
        base.check_steps_flag(&source)?;
    }
    if let Some(d) = opts.device {
        base.train.device = d;
    }
    if base.online.is_some() {
        return Err(run_err(
            &root,
            "batched members train offline experiments (no [online]); online seeds train one \
             after another",
            "train the seeds with `subgoal train --seeds` (train_seeds), or each as its own run",
        ));
    }
    if !batched::KINDS.contains(&base.agent.kind.as_str()) {
        return Err(run_err(
            &root,
            format!(
                "--seeds: agent `{}` has no batched form (batched: {})",
                base.agent.kind,
                batched::KINDS.join(", ")
            ),
            "train this agent's seeds as separate runs (a sweep over train.seed)",
        ));
    }
    if let Some(from) = &base.train.init_from {
        return Err(run_err(
            &root,
            format!(
                "--seeds with `train.init_from` = {}: the members would all start from one run's networks",
                from.display()
            ),
            "fine-tune each seed as its own run (`--set train.seed=N` with `train.init_from` set to that seed's run)",
        ));
    }
    // Before the device line and the member folders: the files the run reads.
    base.check_inputs(&source, opts.resume)?;
    base = member_config(&base, seeds, seeds[0]);
    let configs: Vec<ExperimentConfig> = seeds
        .iter()
        .enumerate()
        .map(|(e, &s)| {
            let mut c = member_config(&base, seeds, s);
            if let Some(agents) = agents {
                c.agent.config = agents[e].clone();
            }
            c
        })
        .collect();
    let states = if opts.resume {
        let states = ckpts
            .iter()
            .map(|c| checkpoint::load_state(c.as_ref().expect("checked above")))
            .collect::<Result<Vec<_>>>()?;
        for ((state, run), &seed) in states.iter().zip(runs).zip(seeds) {
            if state.step != states[0].step || state.seed != seed {
                return Err(run_err(
                    run,
                    format!(
                        "this member's checkpoint is at step {} with seed {}; member 0's at step {}",
                        state.step, state.seed, states[0].step
                    ),
                    "resume the seeds from checkpoints written together by one --seeds run",
                ));
            }
        }
        Some(states)
    } else {
        None
    };
    let start = states.as_ref().map_or(0, |s| s[0].step);
    if let Some(states) = &states {
        // Every member is at the same step (checked above), so member 0 decides.
        let dirs: Vec<&PathBuf> = ckpts.iter().flatten().collect();
        let flag = opts.steps.is_some();
        if resume_is_done(&runs[0], dirs[0], &states[0], base.train.steps, flag, 0)? {
            return Ok(runs
                .iter()
                .zip(dirs)
                .zip(states)
                .map(|((run, dir), state)| already_done(run, dir, state, opts.quiet))
                .collect());
        }
    }
    // Nothing in the member folders is rewritten until everything a resume needs (device,
    // dataset, checkpoints, optimizer moments) has loaded and checked out.
    // A fresh folder that an early error leaves empty is removed again.
    let _folders = super::runner::NewFolders::create(runs)?;

    let chosen = resolve_device(base.train.device)?;
    super::runner::say_device(&chosen, opts.quiet);
    let device = chosen.device.clone();
    let ds = load_dataset(&base, &root, opts.quiet)?;
    let env = crate::env::make(&base.env.name)?;
    ds.check_env(env.spec())?;
    let space = goal_space(&base)?;
    // Every member's own subgoal CVAE (HiGOC), trained or loaded as its run alone would.
    let codecs = match (&base.cvae, &space) {
        (Some(c), Some(s)) => runs
            .iter()
            .zip(&configs)
            .map(|(run, cfg)| {
                if states.is_some() && !opts.quiet && !run.join(crate::higoc::CVAE_DIR).exists() {
                    eprintln!(
                        "[train] {} has no cvae/: training it again (seeded by the member's \
                         seed) before resuming",
                        run.display()
                    );
                }
                let cvae = crate::higoc::train_or_load_cvae(
                    run,
                    &ds,
                    s,
                    c,
                    cfg.train.seed,
                    &device,
                    opts.quiet,
                )?;
                Ok(Some(cvae.export()?))
            })
            .collect::<Result<Vec<_>>>()?,
        _ => vec![None; seeds.len()],
    };
    let dims = AgentDims {
        obs_dim: ds.obs_dim(),
        act_dim: ds.act_dim(),
        goal_dim: space.as_ref().map_or(0, GoalSpace::dim),
    };
    let mut agent = match &states {
        Some(states) => {
            let dirs: Vec<PathBuf> = ckpts.iter().flatten().cloned().collect();
            for ((dir, state), run) in dirs.iter().zip(states).zip(runs) {
                if state.optimizer_state {
                    checkpoint::check_moments(dir, run)?;
                }
            }
            batched::load(&base.agent.kind, &dirs, &device)?
        }
        None => batched::build(
            &base.agent.kind,
            &configs
                .iter()
                .map(ExperimentConfig::agent_table)
                .collect::<Vec<_>>(),
            dims,
            normalizer(&base, &ds, space.as_ref())?,
            &device,
        )?,
    };
    if agent.dims() != dims {
        return Err(run_err(
            &root,
            format!(
                "the checkpoints' dims {:?} differ from the data's {dims:?}",
                agent.dims()
            ),
            "resume with the runs' own dataset",
        ));
    }
    for (run, cfg) in runs.iter().zip(&configs) {
        crate::files::write_atomic(&run.join("config.toml"), cfg.resolved_toml()?.as_bytes())?;
        // A collected dataset is the member's too (what `plan` and a rerun alone read).
        let collected = root.join("dataset.hdf5");
        if base.dataset.path.is_none() && collected.exists() {
            crate::files::publish(&collected, &run.join("dataset.hdf5"))?;
        }
    }
    let mut logs = runs
        .iter()
        .zip(&ckpts)
        .enumerate()
        .map(|(e, (run, ckpt))| {
            let state = states.as_ref().map(|s| &s[e]);
            RunLog::open(
                run,
                start,
                state,
                ckpt.clone().filter(|_| state.is_some()),
                &chosen.describe(),
            )
        })
        .collect::<Result<Vec<_>>>()?;

    let t = base.train.clone();
    // Each member's sampler: its noisy goals come from its own CVAE.
    let mut samplings: Vec<Sampling> = codecs
        .into_iter()
        .map(|codec| Sampling::new(&ds, space.as_ref(), &base, codec))
        .collect::<Result<_>>()?;
    let mut batches = vec![empty_batch(t.batch_size, dims); seeds.len()];
    // Each member's own returns (bootstrap-AWR's follow that member's V).
    let mut returns: Vec<RowReturns> = samplings.iter().map(RowReturns::new).collect();
    let bar = progress_bar(
        opts.quiet,
        t.steps,
        start,
        format!(
            "train {} × {} {} (batched) on {}",
            base.agent.kind,
            seeds.len(),
            if agents.is_some() { "members" } else { "seeds" },
            chosen.backend
        ),
    );
    let mut step = start;
    let mut interrupted = false;
    while step < t.steps {
        step += 1;
        for (e, (batch, &seed)) in batches.iter_mut().zip(seeds).enumerate() {
            returns[e].refresh(step, || agent.member_returns(e, &ds))?;
            samplings[e].draw(seed, step, batch)?;
            returns[e].attach(&samplings[e], batch);
        }
        let metrics = agent.update(&batches)?;
        let last = step == t.steps || opts.stop_after == Some(step);
        // Ctrl-C / SIGTERM: log and checkpoint every member at this step, then stop.
        interrupted = crate::interrupt::requested();
        let log_now = step % t.log_every == 0 || last || interrupted;
        let ckpt_now = step % t.checkpoint_every == 0 || last || interrupted;
        if log_now || ckpt_now {
            for (log, m) in logs.iter_mut().zip(metrics) {
                let values = m.read()?;
                log.check_finite(&values, step)
                    .inspect_err(|_| bar.abandon())?;
                if log_now {
                    log.train_line(step, &values)?;
                }
            }
        }
        let eval_now = (t.eval_every > 0 && step % t.eval_every == 0) || last;
        if eval_now || ckpt_now {
            for (e, (log, cfg)) in logs.iter_mut().zip(&configs).enumerate() {
                let member = agent.member(e)?;
                if eval_now {
                    log.evaluate(member.as_ref(), cfg, step)?;
                }
                if ckpt_now {
                    log.stage_checkpoint(member.as_ref(), step, cfg.train.seed)
                        .inspect_err(|_| bar.abandon())?;
                }
            }
            // Only once every member's checkpoint is staged complete does any become the
            // checkpoint: a crash before leaves all at the old step, one during the commits
            // leaves the rest staged (`checkpoint::commit_staged_at` on resume).
            if ckpt_now {
                for log in logs.iter_mut() {
                    log.commit_checkpoint().inspect_err(|_| bar.abandon())?;
                }
            }
        }
        bar.set_position(step);
        if opts.stop_after == Some(step) || interrupted {
            break;
        }
    }
    bar.finish_and_clear();
    let summaries = logs
        .into_iter()
        .map(|log| log.finish(start, step, &chosen))
        .collect::<Result<Vec<_>>>()?;
    if interrupted && step < t.steps {
        let list: Vec<String> = seeds.iter().map(u64::to_string).collect();
        let extra = format!(" --seeds {}", list.join(","));
        return Err(super::runner::stopped_at(&opts.out, step, t.steps, &extra));
    }
    Ok(summaries)
}

/// A crash between the members' checkpoint commits leaves some members at the new step and
/// the rest with it staged (`.checkpoint.new`): commits those, so the members resume from one
/// step. Anything else (no checkpoint, a staged folder at another step) is left for the
/// resume's own checks.
fn finish_member_commits(runs: &[PathBuf]) -> Result<()> {
    let steps: Vec<Option<u64>> = runs
        .iter()
        .map(|r| {
            checkpoint::checkpoint_dir(r)
                .and_then(|d| checkpoint::load_state(&d).ok())
                .map(|s| s.step)
        })
        .collect();
    let Some(newest) = steps.iter().flatten().max().copied() else {
        return Ok(());
    };
    for (run, step) in runs.iter().zip(&steps) {
        if *step != Some(newest) && checkpoint::commit_staged_at(run, newest)? {
            eprintln!(
                "[train] {}: finished the checkpoint commit a stop cut off (step {newest})",
                run.display()
            );
        }
    }
    Ok(())
}
