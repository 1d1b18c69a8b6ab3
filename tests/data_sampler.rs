//! Every sampler rule on hand-made episodes: future goals stay in their episode, goal-source
//! mixing, TDM (eq. 2) and sparse rewards by hand, masks, noisy goals (eq. 3) with fake
//! codecs, subgoal pairs, and determinism under a seed.

use std::path::PathBuf;
use subgoal::Error;
use subgoal::data::relabel::NO_TARGET;
use subgoal::data::{
    Dataset, DatasetParts, FutureOffset, GoalBatch, GoalCodec, GoalSampler, GoalSamplerConfig,
    GoalSource, GoalSpace, Infos, NoisyGoalConfig, RewardRule, Rows, SubgoalPairBatch,
    SubgoalPairConfig, SubgoalPairSampler,
};

/// Episodes: 0 = rows 0..10 (timeout at 9), 1 = rows 10..16 (terminal at 15), 2 = rows
/// 16..40 (unterminated tail). obs[r] = [r, episode, 0.5 r]; goal space = dims 0 and 1, so
/// the goal of row j is [j, episode(j)] and distances are easy to do by hand.
fn episodes() -> Dataset {
    episodes_with(&[(10, 'o'), (6, 't'), (24, '-')])
}

fn episodes_with(spec: &[(usize, char)]) -> Dataset {
    let (mut obs, mut terminals, mut timeouts) = (vec![], vec![], vec![]);
    let mut r = 0;
    for (e, &(len, end)) in spec.iter().enumerate() {
        for t in 0..len {
            obs.extend_from_slice(&[r as f32, e as f32, 0.5 * r as f32]);
            terminals.push(t + 1 == len && end == 't');
            timeouts.push(t + 1 == len && end == 'o');
            r += 1;
        }
    }
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(obs, 3),
        actions: Rows::new((0..r).map(|i| -(i as f32)).collect(), 1),
        rewards: (0..r).map(|i| 0.25 * i as f32).collect(),
        terminals,
        timeouts,
        next_observations: None,
        infos: Infos::default(),
        source: None,
    })
    .unwrap()
}

fn space() -> GoalSpace {
    GoalSpace::from_indices(3, &[0, 1]).unwrap()
}

fn clean_cfg() -> GoalSamplerConfig {
    GoalSamplerConfig {
        noisy: NoisyGoalConfig {
            eta: 0.0,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// E(c, g) = g − c, D(c, z) = c + z + shift: with zero latent noise the noisy goal is the
/// clean goal moved by `shift`.
struct ShiftCodec {
    shift: [f32; 2],
}

impl GoalCodec for ShiftCodec {
    fn latent_dim(&self) -> usize {
        2
    }
    fn encode(&self, cond: &[f32], goal: &[f32], z: &mut [f32]) {
        for i in 0..2 {
            z[i] = goal[i] - cond[i];
        }
    }
    fn decode(&self, cond: &[f32], z: &[f32], goal: &mut [f32]) {
        for i in 0..2 {
            goal[i] = cond[i] + z[i] + self.shift[i];
        }
    }
}

/// D(c, z) = c: exposes the condition the sampler chose.
struct CondCodec;

impl GoalCodec for CondCodec {
    fn latent_dim(&self) -> usize {
        1
    }
    fn encode(&self, _: &[f32], _: &[f32], z: &mut [f32]) {
        z[0] = 0.0;
    }
    fn decode(&self, cond: &[f32], _: &[f32], goal: &mut [f32]) {
        goal.copy_from_slice(cond);
    }
}

fn draw(
    ds: &Dataset,
    cfg: GoalSamplerConfig,
    seed: u64,
    batches: usize,
    codec: Option<&dyn GoalCodec>,
) -> Vec<GoalBatch> {
    let mut s = GoalSampler::new(ds, space(), cfg, seed).unwrap();
    (0..batches)
        .map(|_| {
            let mut b = GoalBatch::for_sampler(&s, 256);
            s.sample_into(&mut b, codec).unwrap();
            b
        })
        .collect()
}

fn each_row(batches: &[GoalBatch], mut f: impl FnMut(&GoalBatch, usize)) {
    for b in batches {
        for i in 0..b.len() {
            f(b, i);
        }
    }
}

fn ds_mask(ds: &Dataset, row: usize) -> f32 {
    if ds.terminals()[row] { 0.0 } else { 1.0 }
}

#[test]
fn future_goals_stay_in_their_episode_and_clamp_at_its_end() {
    let ds = episodes();
    for offset in [
        FutureOffset::Uniform { max_horizon: 100 },
        FutureOffset::Uniform { max_horizon: 3 },
        FutureOffset::Geometric { p: 0.2 },
    ] {
        let batches = draw(
            &ds,
            GoalSamplerConfig {
                future_offset: offset,
                ..clean_cfg()
            },
            1,
            8,
            None,
        );
        let mut clamped = 0;
        each_row(&batches, |b, i| {
            let (row, j) = (b.rows[i] as usize, b.goal_rows[i] as usize);
            let ep = *ds.episode_of(row);
            assert_eq!(b.sources[i], GoalSource::Future);
            assert!(
                ep.start <= j && j <= ep.last(),
                "{offset:?}: goal row {j} outside episode {ep:?} of row {row}"
            );
            if row == ep.last() {
                assert_eq!(j, row, "a terminal row's future is clamped to itself");
            } else {
                assert!(j > row);
            }
            if let FutureOffset::Uniform { max_horizon } = offset {
                assert!(j - row <= max_horizon);
            }
            clamped += (j == ep.last()) as usize;
            assert_eq!(b.goal(i), &[j as f32, ds.obs(j)[1]]);
            assert_eq!(b.targets[i], j as u32);
            assert_eq!(&b.obs[i * 3..i * 3 + 3], ds.obs(row));
            assert_eq!(b.next_obs_row(i), ds.obs(row + 1));
            assert_eq!(b.actions[i], -(row as f32));
        });
        if offset == (FutureOffset::Uniform { max_horizon: 100 }) {
            // Episodes are at most 24 rows, so most offsets up to 100 overshoot and clamp.
            assert!(
                clamped > 8 * 256 * 7 / 10,
                "clamped {clamped} of {}",
                8 * 256
            );
        }
    }
}

#[test]
fn offsets_follow_their_distribution() {
    let ds = episodes_with(&[(20_000, '-')]);
    let offsets = |offset| {
        let batches = draw(
            &ds,
            GoalSamplerConfig {
                future_offset: offset,
                ..clean_cfg()
            },
            3,
            40,
            None,
        );
        let mut v = Vec::new();
        each_row(&batches, |b, i| v.push((b.goal_rows[i] - b.rows[i]) as f64));
        v
    };
    // Geometric(0.25) on {1, 2, ...}: mean 4, P(k = 1) = 0.25 (rows near the end clamp; they
    // are 0.1% of the data here).
    let g = offsets(FutureOffset::Geometric { p: 0.25 });
    let mean = g.iter().sum::<f64>() / g.len() as f64;
    let ones = g.iter().filter(|&&k| k == 1.0).count() as f64 / g.len() as f64;
    assert!((mean - 4.0).abs() < 0.15, "geometric mean {mean}");
    assert!((ones - 0.25).abs() < 0.02, "P(k=1) = {ones}");
    assert!(g.iter().all(|&k| k >= 1.0));
    // Uniform{1..=5}: each value ~20%.
    let u = offsets(FutureOffset::Uniform { max_horizon: 5 });
    for k in 1..=5 {
        let f = u.iter().filter(|&&x| x == k as f64).count() as f64 / u.len() as f64;
        assert!((f - 0.2).abs() < 0.02, "P(k={k}) = {f}");
    }
    assert!(u.iter().all(|&k| (1.0..=5.0).contains(&k)));
}

#[test]
fn random_and_next_goals_and_their_mixture() {
    let ds = episodes();
    let random = draw(
        &ds,
        GoalSamplerConfig {
            p_future: 0.0,
            p_random: 1.0,
            ..clean_cfg()
        },
        2,
        8,
        None,
    );
    let mut other_episode = 0;
    each_row(&random, |b, i| {
        let j = b.goal_rows[i] as usize;
        assert_eq!(
            (b.sources[i], b.targets[i]),
            (GoalSource::Random, NO_TARGET)
        );
        assert_eq!(b.goal(i), &ds.obs(j)[..2]);
        other_episode += (ds.row_episode()[j] != ds.row_episode()[b.rows[i] as usize]) as usize;
    });
    assert!(
        other_episode > 256,
        "random goals come from the whole dataset"
    );

    let next = draw(
        &ds,
        GoalSamplerConfig {
            p_future: 0.0,
            p_next: 1.0,
            ..clean_cfg()
        },
        2,
        4,
        None,
    );
    each_row(&next, |b, i| {
        let row = b.rows[i] as usize;
        assert_eq!(
            (b.sources[i], b.goal_rows[i], b.targets[i]),
            (GoalSource::Next, row as u32 + 1, row as u32 + 1)
        );
        assert_eq!(b.goal(i), &b.next_obs_row(i)[..2]);
    });

    let cfg = GoalSamplerConfig {
        p_future: 0.5,
        p_random: 0.3,
        p_next: 0.2,
        ..clean_cfg()
    };
    let mixed = draw(&ds, cfg, 4, 40, None);
    let mut counts = [0usize; 3];
    each_row(&mixed, |b, i| counts[b.sources[i] as usize] += 1);
    let total = (40 * 256) as f64;
    for (c, p) in counts.iter().zip([0.5, 0.3, 0.2]) {
        assert!(
            (*c as f64 / total - p).abs() < 0.02,
            "source frequencies {counts:?}"
        );
    }
}

#[test]
fn tdm_reward_is_paid_only_at_the_target_time() {
    let ds = episodes();
    // Clean goals: d(s_t, g_t) = 0 at τ = t, so every reward is 0; the mask drops at τ = t.
    let cfg = GoalSamplerConfig {
        future_offset: FutureOffset::Uniform { max_horizon: 4 },
        ..clean_cfg()
    };
    let mut at_target = 0;
    each_row(&draw(&ds, cfg, 5, 8, None), |b, i| {
        let row = b.rows[i] as usize;
        assert_eq!(b.rewards[i], 0.0);
        if b.targets[i] == row as u32 + 1 {
            at_target += 1;
            assert_eq!(b.masks[i], 0.0, "the goal's horizon ends at τ = t");
        } else {
            assert_eq!(b.masks[i], ds_mask(&ds, row));
        }
    });
    assert!(
        at_target > 256,
        "k = 1 is drawn about a quarter of the time: {at_target}"
    );

    // Noisy goals shifted by (3, 4) with one-step horizon: τ = t on every non-terminal row,
    // so r = −||φ(s_τ) − (g + (3, 4))|| = −5 exactly, mask 0. The terminal row 15 clamps to
    // t = 15 ≠ τ = 16: reward 0, mask 0 from the dataset.
    let codec = ShiftCodec { shift: [3.0, 4.0] };
    let cfg = GoalSamplerConfig {
        future_offset: FutureOffset::Uniform { max_horizon: 1 },
        noisy: NoisyGoalConfig {
            eta: 1.0,
            latent_noise_std: 0.0,
            context_offset: 5,
        },
        ..Default::default()
    };
    let mut terminal_rows = 0;
    each_row(&draw(&ds, cfg, 6, 8, Some(&codec)), |b, i| {
        let row = b.rows[i] as usize;
        assert!(b.noisy[i]);
        if row == 15 {
            terminal_rows += 1;
            assert_eq!((b.rewards[i], b.masks[i]), (0.0, 0.0));
        } else {
            assert_eq!(b.goal(i), &[row as f32 + 4.0, ds.obs(row + 1)[1] + 4.0]);
            assert!(
                (b.rewards[i] + 5.0).abs() < 1e-5,
                "row {row}: reward {}",
                b.rewards[i]
            );
            assert_eq!(b.masks[i], 0.0);
        }
    });
    assert!(terminal_rows > 0);

    // Random goals have no target time in the episode: δ never fires.
    let cfg = GoalSamplerConfig {
        p_future: 0.0,
        p_random: 1.0,
        ..clean_cfg()
    };
    each_row(&draw(&ds, cfg, 7, 4, None), |b, i| {
        assert_eq!(
            (b.rewards[i], b.masks[i]),
            (0.0, ds_mask(&ds, b.rows[i] as usize))
        );
    });
}

#[test]
fn sparse_reward_and_mask_by_hand() {
    let ds = episodes();
    let cfg = GoalSamplerConfig {
        future_offset: FutureOffset::Uniform { max_horizon: 3 },
        reward: RewardRule::Sparse { epsilon: 0.5 },
        ..clean_cfg()
    };
    for respect in [true, false] {
        let cfg = GoalSamplerConfig {
            respect_dataset_terminals: respect,
            ..cfg
        };
        let mut reached = 0;
        each_row(&draw(&ds, cfg, 8, 8, None), |b, i| {
            let (row, j) = (b.rows[i] as usize, b.goal_rows[i] as usize);
            let next = ds.obs(row + 1);
            let d = ((next[0] - j as f32).powi(2) + (next[1] - ds.obs(j)[1]).powi(2)).sqrt();
            let dm = if respect { ds_mask(&ds, row) } else { 1.0 };
            if d <= 0.5 {
                reached += 1;
                assert_eq!((b.rewards[i], b.masks[i]), (0.0, 0.0), "row {row} goal {j}");
            } else {
                assert_eq!((b.rewards[i], b.masks[i]), (-1.0, dm), "row {row} goal {j}");
            }
        });
        assert!(reached > 0);
    }

    // A noisy goal exactly 5 away (shift (3, 4)): outside a 4.9 radius, inside 5.1.
    let codec = ShiftCodec { shift: [3.0, 4.0] };
    for (eps, want) in [(4.9f32, (-1.0f32, 1.0f32)), (5.1, (0.0, 0.0))] {
        let cfg = GoalSamplerConfig {
            future_offset: FutureOffset::Uniform { max_horizon: 1 },
            reward: RewardRule::Sparse { epsilon: eps },
            noisy: NoisyGoalConfig {
                eta: 1.0,
                latent_noise_std: 0.0,
                context_offset: 5,
            },
            respect_dataset_terminals: false,
            ..Default::default()
        };
        each_row(&draw(&ds, cfg, 9, 2, Some(&codec)), |b, i| {
            if b.rows[i] != 15 {
                assert_eq!((b.rewards[i], b.masks[i]), want, "epsilon {eps}");
            }
        });
    }

    // The env rule keeps the dataset's reward and mask.
    let cfg = GoalSamplerConfig {
        reward: RewardRule::Env,
        ..clean_cfg()
    };
    each_row(&draw(&ds, cfg, 10, 2, None), |b, i| {
        let row = b.rows[i] as usize;
        assert_eq!(
            (b.rewards[i], b.masks[i]),
            (0.25 * row as f32, ds_mask(&ds, row))
        );
    });
}

#[test]
fn noisy_goals_follow_eta_and_use_the_codec() {
    let ds = episodes();
    let codec = ShiftCodec { shift: [3.0, 4.0] };
    let cfg = GoalSamplerConfig {
        noisy: NoisyGoalConfig {
            eta: 0.3,
            latent_noise_std: 0.0,
            context_offset: 5,
        },
        ..Default::default()
    };
    let mut noisy = 0;
    let batches = draw(&ds, cfg, 11, 40, Some(&codec));
    each_row(&batches, |b, i| {
        let j = b.goal_rows[i] as usize;
        let clean = [j as f32, ds.obs(j)[1]];
        if b.noisy[i] {
            noisy += 1;
            assert_eq!(b.goal(i), &[clean[0] + 3.0, clean[1] + 4.0]);
        } else {
            assert_eq!(b.goal(i), &clean);
        }
    });
    let frac = noisy as f64 / (40.0 * 256.0);
    assert!((frac - 0.3).abs() < 0.02, "noisy fraction {frac}");

    // The condition is φ(s_{max(j − N, episode start)}).
    let cfg = GoalSamplerConfig {
        noisy: NoisyGoalConfig {
            eta: 1.0,
            latent_noise_std: 0.0,
            context_offset: 4,
        },
        ..Default::default()
    };
    each_row(&draw(&ds, cfg, 12, 4, Some(&CondCodec)), |b, i| {
        let j = b.goal_rows[i] as usize;
        let c = j.saturating_sub(4).max(ds.episode_of(j).start);
        assert_eq!(b.goal(i), &ds.obs(c)[..2], "goal row {j}");
    });

    // Latent noise ε ~ N(0, σ²): with a zero shift the goal moves by ε itself.
    let zero = ShiftCodec { shift: [0.0, 0.0] };
    let cfg = GoalSamplerConfig {
        noisy: NoisyGoalConfig {
            eta: 1.0,
            latent_noise_std: 2.0,
            context_offset: 5,
        },
        ..Default::default()
    };
    let mut eps = Vec::new();
    each_row(&draw(&ds, cfg, 13, 20, Some(&zero)), |b, i| {
        let j = b.goal_rows[i] as usize;
        eps.push((b.goal(i)[0] - j as f32) as f64);
        eps.push((b.goal(i)[1] - ds.obs(j)[1]) as f64);
    });
    let mean = eps.iter().sum::<f64>() / eps.len() as f64;
    let std = (eps.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / eps.len() as f64).sqrt();
    assert!(
        mean.abs() < 0.08 && (std - 2.0).abs() < 0.06,
        "noise mean {mean} std {std}"
    );

    // η > 0 without a codec is a config error naming noisy.eta (the default η is 0.1).
    let mut s = GoalSampler::new(&ds, space(), GoalSamplerConfig::default(), 0).unwrap();
    let mut b = GoalBatch::for_sampler(&s, 8);
    match s.sample_into(&mut b, None).unwrap_err() {
        Error::DataConfig { key, .. } => assert_eq!(key, "noisy.eta"),
        other => panic!("{other:?}"),
    }
}

type Fingerprint = (Vec<f32>, Vec<f32>, Vec<u32>, Vec<bool>);

#[test]
fn sampling_is_deterministic_under_a_seed() {
    let ds = episodes();
    let codec = ShiftCodec { shift: [1.0, 0.0] };
    let cfg = GoalSamplerConfig {
        p_future: 0.6,
        p_random: 0.2,
        p_next: 0.2,
        future_offset: FutureOffset::Geometric { p: 0.3 },
        noisy: NoisyGoalConfig {
            eta: 0.5,
            latent_noise_std: 1.0,
            context_offset: 3,
        },
        ..Default::default()
    };
    // Everything random in a batch: goals (noise included), rewards, rows, noisy flags.
    let key = |bs: &[GoalBatch]| -> Vec<Fingerprint> {
        bs.iter()
            .map(|b| {
                (
                    b.goals.clone(),
                    b.rewards.clone(),
                    b.rows.clone(),
                    b.noisy.clone(),
                )
            })
            .collect()
    };
    let a = key(&draw(&ds, cfg, 42, 3, Some(&codec)));
    let b = key(&draw(&ds, cfg, 42, 3, Some(&codec)));
    let c = key(&draw(&ds, cfg, 43, 3, Some(&codec)));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn subgoal_pairs_are_n_apart_in_one_episode() {
    let ds = episodes();
    let mut s = SubgoalPairSampler::new(&ds, space(), SubgoalPairConfig { spacing: 7 }, 3).unwrap();
    let mut b = SubgoalPairBatch::new(512, 2);
    s.sample_into(&mut b);
    let mut clamped = 0;
    for i in 0..b.len() {
        let (t, j) = (b.rows[i] as usize, b.target_rows[i] as usize);
        let ep = *ds.episode_of(t);
        assert_eq!(j, (t + 7).min(ep.last()));
        clamped += (t + 7 > ep.last()) as usize;
        assert_eq!(&b.cond[i * 2..i * 2 + 2], &ds.obs(t)[..2]);
        assert_eq!(&b.target[i * 2..i * 2 + 2], &ds.obs(j)[..2]);
    }
    assert!(clamped > 0 && clamped < b.len());
    let mut again =
        SubgoalPairSampler::new(&ds, space(), SubgoalPairConfig { spacing: 7 }, 3).unwrap();
    let mut b2 = SubgoalPairBatch::new(512, 2);
    again.sample_into(&mut b2);
    assert_eq!(b.rows, b2.rows);
    assert!(SubgoalPairSampler::new(&ds, space(), SubgoalPairConfig { spacing: 0 }, 3).is_err());
}

#[test]
fn configs_are_strict_and_default_to_the_paper() {
    let d: GoalSamplerConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(d, GoalSamplerConfig::default());
    assert_eq!(
        (d.p_future, d.reward, d.noisy.eta),
        (1.0, RewardRule::Tdm, 0.1)
    );
    assert!(
        serde_json::from_str::<GoalSamplerConfig>(r#"{"p_futur": 1.0}"#).is_err(),
        "misspelt key"
    );
    assert!(
        serde_json::from_str::<GoalSamplerConfig>(r#"{"noisy": {"eta": 0.2, "sigma": 1}}"#)
            .is_err()
    );
    let c: GoalSamplerConfig = serde_json::from_str(
        r#"{"reward": {"kind": "sparse", "epsilon": 0.5}, "future_offset": {"kind": "geometric", "p": 0.1}}"#,
    )
    .unwrap();
    assert_eq!(
        (c.reward, c.future_offset),
        (
            RewardRule::Sparse { epsilon: 0.5 },
            FutureOffset::Geometric { p: 0.1 }
        )
    );
    assert!(
        serde_json::from_str::<GoalSamplerConfig>(
            r#"{"reward": {"kind": "sparse", "epsilon": 0.5, "x": 1}}"#
        )
        .is_err()
    );
    let pairs: SubgoalPairConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(pairs.spacing, 50);

    let ds = episodes();
    let bad = [
        GoalSamplerConfig {
            p_future: 0.5,
            ..clean_cfg()
        },
        GoalSamplerConfig {
            p_future: 1.5,
            p_random: -0.5,
            ..clean_cfg()
        },
        GoalSamplerConfig {
            future_offset: FutureOffset::Geometric { p: 0.0 },
            ..clean_cfg()
        },
        GoalSamplerConfig {
            future_offset: FutureOffset::Uniform { max_horizon: 0 },
            ..clean_cfg()
        },
        GoalSamplerConfig {
            reward: RewardRule::Sparse { epsilon: f32::NAN },
            ..clean_cfg()
        },
        GoalSamplerConfig {
            noisy: NoisyGoalConfig {
                eta: 2.0,
                ..Default::default()
            },
            ..clean_cfg()
        },
    ];
    for cfg in bad {
        assert!(
            matches!(
                GoalSampler::new(&ds, space(), cfg, 0),
                Err(Error::DataConfig { .. })
            ),
            "{cfg:?}"
        );
    }
    assert!(
        GoalSampler::new(&ds, GoalSpace::full(4), clean_cfg(), 0).is_err(),
        "goal space of another obs_dim"
    );
    assert!(GoalSpace::from_indices(3, &[3]).is_err());
}
