//! Vectorised runner: N copies of one env stepped on a fixed pool of host threads.
//!
//! Determinism does not depend on the thread count: every copy owns its state, and the seed
//! of copy i's k-th episode is `episode_seed(seed, i, k)`, so scheduling cannot change a
//! single number. Finished copies auto-reset; their last observation is kept in
//! `final_obs` so learners can bootstrap from it. [`VecEnv::save_state`] captures every copy
//! mid-episode, so a checkpointed online run continues its episodes exactly.

use super::{Env, EnvState, StepOutcome, make};
use crate::error::{Error, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Where every copy stands: what [`VecEnv::restore_state`] continues from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VecEnvState {
    /// Each copy's episode index (its next reset's seed is `episode_seed(seed, i, k + 1)`).
    pub episodes: Vec<u64>,
    pub envs: Vec<EnvState>,
    /// The current observations, `[n, obs_dim]`.
    pub obs: Vec<f32>,
}

pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    episodes: Vec<u64>,
    seed: u64,
    obs_dim: usize,
    act_dim: usize,
    pool: rayon::ThreadPool,
    /// Current observation of every copy, row-major `[n, obs_dim]`.
    pub obs: Vec<f32>,
    /// Observation that ended the episode, valid where `done(i)`.
    pub final_obs: Vec<f32>,
    pub outcomes: Vec<StepOutcome>,
}

/// Seed of copy `index`'s `episode`-th reset (SplitMix64 finaliser over the triple).
pub fn episode_seed(seed: u64, index: usize, episode: u64) -> u64 {
    let mut z = seed
        .wrapping_add((index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(episode.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl VecEnv {
    /// `n` copies of `name` on `threads` threads (0 = one per core).
    pub fn new(name: &str, n: usize, threads: usize, seed: u64) -> Result<Self> {
        if n == 0 {
            return Err(Error::VecEnv("needs at least one env copy (n >= 1)".into()));
        }
        let envs = (0..n).map(|_| make(name)).collect::<Result<Vec<_>>>()?;
        Self::from_envs(envs, threads, seed)
    }

    pub fn from_envs(envs: Vec<Box<dyn Env>>, threads: usize, seed: u64) -> Result<Self> {
        let n = envs.len();
        let (obs_dim, act_dim) = (envs[0].spec().obs_dim, envs[0].spec().act_dim);
        if envs
            .iter()
            .any(|e| e.spec().obs_dim != obs_dim || e.spec().act_dim != act_dim)
        {
            return Err(Error::VecEnv(
                "all copies must share observation and action dims".into(),
            ));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("subgoal-env-{i}"))
            .build()
            .map_err(|e| Error::VecEnv(format!("cannot start {threads} threads: {e}")))?;
        let blank = StepOutcome {
            reward: 0.0,
            terminated: false,
            truncated: false,
            success: None,
        };
        let mut v = Self {
            envs,
            episodes: vec![0; n],
            seed,
            obs_dim,
            act_dim,
            pool,
            obs: vec![0.0; n * obs_dim],
            final_obs: vec![0.0; n * obs_dim],
            outcomes: vec![blank; n],
        };
        v.reset();
        Ok(v)
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    pub fn envs(&self) -> &[Box<dyn Env>] {
        &self.envs
    }

    /// Resets every copy to the start of its episode 0.
    pub fn reset(&mut self) -> &[f32] {
        let (seed, d) = (self.seed, self.obs_dim);
        self.episodes.fill(0);
        let envs = &mut self.envs;
        let obs = &mut self.obs;
        self.pool.install(|| {
            envs.par_iter_mut()
                .zip(obs.par_chunks_mut(d))
                .enumerate()
                .for_each(|(i, (env, o))| {
                    env.reset_into(episode_seed(seed, i, 0), o);
                })
        });
        &self.obs
    }

    /// Steps every copy with its row of `actions` (`[n, act_dim]`), auto-resetting the ones
    /// that end. Errors name the first offending copy.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        let (n, d, a) = (self.envs.len(), self.obs_dim, self.act_dim);
        if actions.len() != n * a {
            return Err(Error::VecEnv(format!(
                "actions has {} values, expected {n} copies × {a} = {}",
                actions.len(),
                n * a
            )));
        }
        let seed = self.seed;
        let envs = &mut self.envs;
        let (obs, final_obs, outcomes, episodes) = (
            &mut self.obs,
            &mut self.final_obs,
            &mut self.outcomes,
            &mut self.episodes,
        );
        let errors: Vec<(usize, Error)> = self.pool.install(|| {
            envs.par_iter_mut()
                .zip(obs.par_chunks_mut(d))
                .zip(final_obs.par_chunks_mut(d))
                .zip(outcomes.par_iter_mut())
                .zip(episodes.par_iter_mut())
                .enumerate()
                .filter_map(|(i, ((((env, o), fo), out), ep))| {
                    match env.step_into(&actions[i * a..(i + 1) * a], o) {
                        Ok(step) => {
                            *out = step;
                            if step.terminated || step.truncated {
                                fo.copy_from_slice(o);
                                *ep += 1;
                                env.reset_into(episode_seed(seed, i, *ep), o);
                            }
                            None
                        }
                        Err(e) => Some((i, e)),
                    }
                })
                .collect()
        });
        match errors.into_iter().min_by_key(|(i, _)| *i) {
            None => Ok(()),
            Some((i, e)) => Err(Error::VecEnv(format!("env copy {i}: {e}"))),
        }
    }

    /// Every copy's state, episode index and observation.
    pub fn save_state(&self) -> VecEnvState {
        VecEnvState {
            episodes: self.episodes.clone(),
            envs: self.envs.iter().map(|e| e.save_state()).collect(),
            obs: self.obs.clone(),
        }
    }

    /// Puts every copy back where `state` (of a runner of as many copies of the same env,
    /// built with the same seed) found it.
    pub fn restore_state(&mut self, state: &VecEnvState) -> Result<()> {
        let n = self.envs.len();
        if state.envs.len() != n || state.episodes.len() != n || state.obs.len() != n * self.obs_dim
        {
            return Err(Error::VecEnv(format!(
                "the saved state is of {} env copies ({} observation values), this runner has \
                 {n} copies of {} values",
                state.envs.len(),
                state.obs.len(),
                self.obs_dim
            )));
        }
        for (i, (env, saved)) in self.envs.iter_mut().zip(&state.envs).enumerate() {
            env.restore_state(saved)
                .map_err(|e| Error::VecEnv(format!("env copy {i}: {e}")))?;
        }
        self.episodes.clone_from(&state.episodes);
        self.obs.clone_from(&state.obs);
        Ok(())
    }

    /// Whether copy `i`'s last step ended its episode.
    pub fn done(&self, i: usize) -> bool {
        self.outcomes[i].terminated || self.outcomes[i].truncated
    }
}
