//! The HiGOC subgoal CVAE (`higoc::cvae`): it learns a two-mode subgoal distribution (the
//! latent carries the mode, prior samples decode to both), the host export matches the burn
//! networks, checkpoints round-trip, and configs are strict.

use burn::tensor::Device;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use subgoal::data::{
    Dataset, DatasetParts, GoalCodec, GoalSpace, Infos, Rows, SubgoalPairBatch, SubgoalPairConfig,
    SubgoalPairSampler,
};
use subgoal::higoc::cvae::{CvaeConfig, SubgoalCvae, train_cvae};
use subgoal::nn::normalizer::Normalizer;

/// N in the synthetic data and the CVAE config.
const SPACING: usize = 4;
/// Rows per episode.
const EPISODE: usize = 24;
const EPISODES: usize = 200;
/// Start positions are uniform in [0, BOX)², wide against the 5.75-unit drift of one episode,
/// so g_t says little about an episode's direction.
const BOX: f32 = 10.0;

/// Goal space = obs dims 0 and 1. Episode e starts uniformly in the box and moves
/// 1/SPACING per step along +x (even e) or +y (odd e), so g_{t+N} − g_t is (1, 0) or (0, 1)
/// (shorter for the last N rows of an episode, where the partner clamps at its end).
fn two_mode_dataset() -> Dataset {
    let mut rng = SmallRng::seed_from_u64(7);
    let (mut obs, mut timeouts) = (Vec::new(), Vec::new());
    for e in 0..EPISODES {
        let (x0, y0): (f32, f32) = (rng.random_range(0.0..BOX), rng.random_range(0.0..BOX));
        let (dx, dy) = if e % 2 == 0 { (1.0, 0.0) } else { (0.0, 1.0) };
        for t in 0..EPISODE {
            let s = t as f32 / SPACING as f32;
            obs.extend_from_slice(&[x0 + dx * s, y0 + dy * s, t as f32]);
            timeouts.push(t + 1 == EPISODE);
        }
    }
    let n = EPISODES * EPISODE;
    Dataset::new(DatasetParts {
        origin: PathBuf::from("<memory>"),
        observations: Rows::new(obs, 3),
        actions: Rows::new(vec![0.0; n], 1),
        rewards: vec![0.0; n],
        terminals: vec![false; n],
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

fn tiny(epochs: usize) -> CvaeConfig {
    CvaeConfig {
        hidden: vec![32],
        latent_dim: 2,
        lr: 1e-2,
        epochs,
        batch_size: 256,
        spacing: SPACING,
        // The offsets are about a third of a normalised unit, so the reconstruction gain from
        // knowing the mode is small in loss units; β = 1 would rather not pay the KL for it.
        kl_weight: 0.01,
        max_steps_per_epoch: Some(20),
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("subgoal-higoc_cvae-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Σ_d Var((g_{t+N} − g_t)_d / std_d) over many sampled pairs: the reconstruction error
/// (normalised units) of the best decoder that ignores the latent, when g_t says nothing
/// about the mode (the offset's mean is then the best guess).
fn latent_free_error(ds: &Dataset, norm: &Normalizer) -> f32 {
    let mut sampler =
        SubgoalPairSampler::new(ds, space(), SubgoalPairConfig { spacing: SPACING }, 99).unwrap();
    let mut batch = SubgoalPairBatch::new(20_000, 2);
    sampler.sample_into(&mut batch);
    (0..2)
        .map(|d| {
            let offsets: Vec<f32> = (0..batch.len())
                .map(|b| (batch.target[2 * b + d] - batch.cond[2 * b + d]) / norm.std[d])
                .collect();
            let mean = offsets.iter().sum::<f32>() / offsets.len() as f32;
            offsets.iter().map(|o| (o - mean).powi(2)).sum::<f32>() / offsets.len() as f32
        })
        .sum()
}

#[test]
fn learns_both_subgoal_modes() {
    let ds = two_mode_dataset();
    let (cvae, report) = train_cvae(&ds, &space(), &tiny(150), 3, &Device::flex(), true).unwrap();
    assert_eq!(report.epochs.len(), 150);
    let (first, last) = (report.epochs[0], *report.epochs.last().unwrap());
    for e in &report.epochs {
        assert!(
            e.loss.is_finite() && e.recon.is_finite() && e.kl.is_finite(),
            "{e:?}"
        );
    }
    let baseline = latent_free_error(&ds, cvae.goal_normalizer());
    println!("first {first:?}\nlast {last:?}\nlatent-free error {baseline}");
    // (1) The reconstruction falls well below its first epoch and below what the condition
    // alone explains: the latent carries the mode.
    assert!(
        last.recon < 0.25 * first.recon,
        "recon {} → {}",
        first.recon,
        last.recon
    );
    assert!(
        last.recon < 0.5 * baseline,
        "recon {} vs latent-free {baseline}",
        last.recon
    );
    assert!(
        last.kl > 0.1,
        "the posterior collapsed onto the prior: {last:?}"
    );

    // (2) Prior samples from a fixed condition decode to both offsets, through the burn
    // networks and through the host export alike.
    let cond = [5.0f32, 5.0];
    let n = 400;
    let mut rng = SmallRng::seed_from_u64(11);
    let z: Vec<f32> = (0..n * 2)
        .map(|_| rand_distr::Distribution::<f32>::sample(&rand_distr::StandardNormal, &mut rng))
        .collect();
    let conds: Vec<f32> = cond.iter().copied().cycle().take(n * 2).collect();
    let burn_goals = cvae.decode(&conds, &z).unwrap();
    let host = cvae.export().unwrap();
    let mut host_goals = vec![0.0; n * 2];
    host.decode_batch(n, &conds, &z, &mut host_goals);
    for goals in [&burn_goals, &host_goals] {
        let near = |target: [f32; 2]| {
            goals
                .chunks_exact(2)
                .filter(|g| ((g[0] - target[0]).powi(2) + (g[1] - target[1]).powi(2)).sqrt() < 0.35)
                .count()
        };
        let (along_x, along_y) = (near([6.0, 5.0]), near([5.0, 6.0]));
        println!("near +x: {along_x}, near +y: {along_y} of {n}");
        assert!(
            along_x >= n / 10 && along_y >= n / 10,
            "modes: +x {along_x}, +y {along_y} of {n}"
        );
    }
}

/// An untrained CVAE with a non-trivial normaliser, so the folded affine maps matter.
fn untrained(seed: u64) -> SubgoalCvae {
    let norm = Normalizer {
        mean: vec![3.0, -2.0, 0.5],
        std: vec![2.0, 0.5, 1.5],
    };
    let config = CvaeConfig {
        hidden: vec![16, 8],
        latent_dim: 3,
        ..CvaeConfig::default()
    };
    SubgoalCvae::new(3, norm, config, seed, &Device::flex()).unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32) -> Result<(), String> {
    if a.len() != b.len() {
        return Err(format!("lengths {} vs {}", a.len(), b.len()));
    }
    match a.iter().zip(b).position(|(x, y)| (x - y).abs() > tol) {
        Some(i) => Err(format!("element {i}: {} vs {}", a[i], b[i])),
        None => Ok(()),
    }
}

#[test]
fn export_matches_the_burn_networks() {
    let cvae = untrained(5);
    assert_eq!((cvae.goal_dim(), cvae.latent_dim()), (3, 3));
    let host = cvae.export().unwrap();
    assert_eq!((host.goal_dim, host.latent_dim), (3, 3));
    assert_eq!(host.encoder.input_dim(), 6);
    assert_eq!(host.encoder.output_dim(), 3, "only the μ head is exported");
    assert_eq!(host.decoder.input_dim(), 6);
    assert_eq!(host.decoder.output_dim(), 3);

    let rows = 64;
    let mut rng = SmallRng::seed_from_u64(1);
    let mut draw = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    };
    let (cond, goal, z) = (
        draw(rows * 3, -4.0, 6.0),
        draw(rows * 3, -4.0, 6.0),
        draw(rows * 3, -2.0, 2.0),
    );

    let (mean, log_std) = cvae.encode(&cond, &goal).unwrap();
    assert_eq!((mean.len(), log_std.len()), (rows * 3, rows * 3));
    let mut host_mean = vec![0.0; rows * 3];
    host.encode_batch(rows, &cond, &goal, &mut host_mean);
    close(&mean, &host_mean, 1e-4).unwrap();

    let decoded = cvae.decode(&cond, &z).unwrap();
    let mut host_decoded = vec![0.0; rows * 3];
    host.decode_batch(rows, &cond, &z, &mut host_decoded);
    close(&decoded, &host_decoded, 1e-4).unwrap();

    // The per-row trait methods agree with the batched ones.
    let (mut z0, mut g0) = (vec![0.0; 3], vec![0.0; 3]);
    host.encode(&cond[..3], &goal[..3], &mut z0);
    host.decode(&cond[..3], &z[..3], &mut g0);
    close(&z0, &host_mean[..3], 1e-6).unwrap();
    close(&g0, &host_decoded[..3], 1e-6).unwrap();

    // Inputs of the wrong width are errors, not panics.
    assert!(cvae.encode(&cond[..4], &goal[..4]).is_err());
    assert!(cvae.decode(&cond, &z[..5]).is_err());
}

#[test]
fn save_load_round_trips_and_missing_folders_are_errors() {
    let cvae = untrained(9);
    let dir = scratch("ckpt");
    cvae.save(&dir).unwrap();
    let loaded = SubgoalCvae::load(&dir, &Device::flex()).unwrap();
    assert_eq!(loaded.config(), cvae.config());
    assert_eq!(loaded.goal_normalizer(), cvae.goal_normalizer());
    let (a, b) = (cvae.export().unwrap(), loaded.export().unwrap());
    assert_eq!(a.encoder, b.encoder);
    assert_eq!(a.decoder, b.decoder);
    // A differently seeded CVAE really has other weights, so the comparison means something.
    assert_ne!(untrained(10).export().unwrap().decoder, a.decoder);
    // Saving again over an existing checkpoint replaces it.
    untrained(10).save(&dir).unwrap();
    let replaced = SubgoalCvae::load(&dir, &Device::flex()).unwrap();
    assert_ne!(replaced.export().unwrap().decoder, a.decoder);
    let _ = std::fs::remove_dir_all(&dir);

    let missing = scratch("never-written");
    let e = SubgoalCvae::load(&missing, &Device::flex()).unwrap_err();
    let text = e.to_string();
    assert!(text.contains(&*missing.to_string_lossy()), "{text}");
    assert!(text.contains("fix"), "{text}");
}

#[test]
fn configs_are_strict() {
    assert!(toml::from_str::<CvaeConfig>("latent_dim = 4\nlearning_rate = 0.1").is_err());
    let parsed: CvaeConfig = toml::from_str("latent_dim = 4\nhidden = [32, 32]").unwrap();
    assert_eq!(parsed.latent_dim, 4);
    assert_eq!(parsed.hidden, vec![32, 32]);
    assert_eq!(
        parsed.batch_size, 2048,
        "unnamed keys keep the report's defaults"
    );
    CvaeConfig::default().check().unwrap();

    let bad = |c: CvaeConfig, key: &str| {
        let text = c.check().unwrap_err().to_string();
        assert!(text.contains(key), "{text}");
    };
    bad(
        CvaeConfig {
            batch_size: 0,
            ..CvaeConfig::default()
        },
        "batch_size",
    );
    bad(
        CvaeConfig {
            lr: 0.0,
            ..CvaeConfig::default()
        },
        "lr",
    );
    bad(
        CvaeConfig {
            hidden: vec![64, 0],
            ..CvaeConfig::default()
        },
        "hidden",
    );
    bad(
        CvaeConfig {
            max_steps_per_epoch: Some(0),
            ..CvaeConfig::default()
        },
        "max_steps_per_epoch",
    );
    bad(
        CvaeConfig {
            kl_weight: f64::NAN,
            ..CvaeConfig::default()
        },
        "kl_weight",
    );
    // A normaliser of the wrong width is refused at construction.
    let e = SubgoalCvae::new(
        2,
        Normalizer::identity(3),
        CvaeConfig::default(),
        0,
        &Device::flex(),
    );
    assert!(e.is_err());
}
