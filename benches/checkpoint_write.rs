//! What an online checkpoint's replay files cost: the whole table written anew (what every
//! checkpoint did before chunking, plus the content hashes) against the same table written
//! with the previous checkpoint's folder at hand, so that only the chunks that changed are
//! written and the rest are hard-linked (`data::columns`). Timed in alternating rounds
//! (`common::paired`), each write into a fresh folder and synced, as a checkpoint is.
//!
//! - TD3 on Hopper (`configs/td3/hopper.toml`): a full 1M-row ring buffer, 25 000 new rows
//!   (its `checkpoint_every`). Bar (ours): the incremental write >= 5× faster.
//! - HIRO on Ant Maze, its largest file: the high level's c-step segments, 200 000 rows of
//!   c = 10 states (29) and actions (8), 10 000 new rows (100 000 env steps / c). No bar.
//!
//! `SUBGOAL_BENCH_SECS` sets each pair's time budget (default 20 s).

mod common;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use subgoal::agents::AgentDims;
use subgoal::data::columns;
use subgoal::data::replay::{ReplayBuffer, Transition};

fn fresh(dir: &Path) -> PathBuf {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).unwrap();
    dir.to_path_buf()
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

/// Times `write(into, previous)`: anew (`previous` none) against incremental (`previous` =
/// `base`, the folder of the checkpoint before), and prints the ratio and the bytes.
fn compare(
    what: &str,
    root: &Path,
    base: &Path,
    budget: f64,
    bar: Option<f64>,
    write: &dyn Fn(&Path, Option<&Path>) -> columns::WriteStats,
) {
    let (full_dir, incr_dir) = (root.join("full"), root.join("incremental"));
    let full = write(&fresh(&full_dir), None);
    let incr = write(&fresh(&incr_dir), Some(base));
    let (t_full, t_incr, ratio) = common::paired(
        budget,
        &mut || {
            write(&fresh(&full_dir), None);
        },
        &mut || {
            write(&fresh(&incr_dir), Some(base));
        },
    );
    let verdict = bar.map_or("no bar".to_string(), |b| {
        format!("bar >= {b}×: {}", common::pass(ratio >= b))
    });
    println!(
        "[ratio] checkpoint_write: {what}: anew / incremental = {ratio:.2} ({:.1} ms, {:.1} MB \
         written / {:.1} ms, {:.1} MB written + {:.1} MB linked); {verdict}",
        t_full * 1e3,
        mb(full.written),
        t_incr * 1e3,
        mb(incr.written),
        mb(incr.reused),
    );
}

fn main() {
    let budget: f64 = std::env::var("SUBGOAL_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    println!("[bench] checkpoint_write on {}", common::cpu_line());
    let root =
        std::env::temp_dir().join(format!("subgoal-bench-checkpoint-{}", std::process::id()));
    let mut rng = SmallRng::seed_from_u64(0);

    // TD3 on Hopper: obs 11, act 3; a full ring, then one checkpoint interval of new rows.
    let dims = AgentDims {
        obs_dim: 11,
        act_dim: 3,
        goal_dim: 0,
    };
    let mut buf = ReplayBuffer::new(1_000_000, dims, 0).unwrap();
    let mut push = |buf: &mut ReplayBuffer, n: usize| {
        for _ in 0..n {
            let obs: Vec<f32> = (0..11).map(|_| rng.random_range(-1.0..1.0)).collect();
            let next: Vec<f32> = (0..11).map(|_| rng.random_range(-1.0..1.0)).collect();
            let act: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            buf.push(Transition {
                obs: &obs,
                action: &act,
                reward: obs[0],
                next_obs: &next,
                mask: 1.0,
                goal: None,
                next_goal: None,
            })
            .unwrap();
        }
    };
    push(&mut buf, 1_300_000);
    let base = fresh(&root.join("hopper-base"));
    buf.save(&base.join("replay.bin"), None).unwrap();
    push(&mut buf, 25_000);
    compare(
        "TD3 hopper replay, 1M rows, 25k new",
        &root.join("hopper"),
        &base,
        budget,
        Some(5.0),
        &|dir, prev| buf.save(&dir.join("replay.bin"), prev).unwrap(),
    );
    drop(buf);

    // HIRO's high-level segments on Ant Maze: 200k rows of 10 × (29 + 8) floats + a length.
    let (rows, c, o, a) = (200_000usize, 10usize, 29usize, 8usize);
    let mut seg_obs: Vec<f32> = (0..rows * c * o).map(|i| (i % 977) as f32).collect();
    let seg_act: Vec<f32> = (0..rows * c * a).map(|i| (i % 131) as f32).collect();
    let lengths = vec![c as f32; rows];
    let write = |dir: &Path, prev: Option<&Path>, obs: &[f32]| {
        columns::write_columns(
            &dir.join("high_segments.bin"),
            serde_json::json!({ "rows": rows, "c": c }),
            rows,
            &[("obs", obs), ("actions", &seg_act), ("lengths", &lengths)],
            prev,
        )
        .unwrap()
    };
    let base = fresh(&root.join("segments-base"));
    write(&base, None, &seg_obs);
    // 10k new rows at the ring's write position (slots 50 000 .. 60 000).
    for x in &mut seg_obs[50_000 * c * o..60_000 * c * o] {
        *x += 0.5;
    }
    compare(
        "HIRO antmaze high-level segments, 200k rows, 10k new",
        &root.join("segments"),
        &base,
        budget,
        None,
        &|dir, prev| write(dir, prev, &seg_obs),
    );
    let _ = std::fs::remove_dir_all(&root);
}
