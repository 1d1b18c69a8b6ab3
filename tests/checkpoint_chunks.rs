//! Chunked replay files (`data::columns`): a checkpoint writes the chunks that changed since
//! the one before and links the rest; what it reads back is what was written, and damage to
//! any chunk is an error naming it.

#[path = "common/scratch.rs"]
mod scratch;

use scratch::Scratch;
use std::os::unix::fs::MetadataExt;
use std::path::Path;
use subgoal::agents::AgentDims;
use subgoal::data::columns::{self, WriteStats};
use subgoal::data::replay::{ReplayBuffer, Transition};

/// A table of `rows` rows: column `a` 3 floats per row, `b` 1, with values from `salt`.
fn table(rows: usize, salt: f32) -> (Vec<f32>, Vec<f32>) {
    let a = (0..rows * 3).map(|i| i as f32 * 0.5 + salt).collect();
    let b = (0..rows).map(|i| -(i as f32) - salt).collect();
    (a, b)
}

fn write(path: &Path, rows: usize, t: &(Vec<f32>, Vec<f32>), prev: Option<&Path>) -> WriteStats {
    // 16 bytes a row, 64 a chunk: chunks of 4 rows.
    columns::write_chunked(
        path,
        serde_json::json!({ "rows": rows }),
        rows,
        &[("a", &t.0), ("b", &t.1)],
        prev,
        64,
    )
    .unwrap()
}

fn read(path: &Path) -> (serde_json::Value, Vec<f32>, Vec<f32>) {
    let (meta, mut cols) = columns::read_columns(path).unwrap();
    let rows = meta["rows"].as_u64().unwrap() as usize;
    let a = columns::take_column(path, &mut cols, "a", rows * 3).unwrap();
    let b = columns::take_column(path, &mut cols, "b", rows).unwrap();
    (meta, a, b)
}

fn inode(path: &Path) -> u64 {
    std::fs::metadata(path).unwrap().ino()
}

#[test]
fn a_checkpoint_links_the_chunks_that_did_not_change_and_writes_the_others() {
    let dir = Scratch::new("checkpoint_chunks", "links");
    let (one, two) = (dir.join("one"), dir.join("two"));
    std::fs::create_dir_all(&one).unwrap();
    std::fs::create_dir_all(&two).unwrap();
    // 10 rows: chunks of 4, 4 and 2.
    let mut t = table(10, 1.0);
    let first = write(&one.join("t.bin"), 10, &t, None);
    assert_eq!(first.reused, 0);
    assert!(first.written >= 160, "{first:?}");
    let (_, a, b) = read(&one.join("t.bin"));
    assert_eq!((a, b), t.clone(), "read back as written");
    let chunks = columns::chunk_files(&one.join("t.bin"));
    let names: Vec<_> = chunks
        .iter()
        .map(|p| p.file_name().unwrap().to_str().unwrap().to_owned())
        .collect();
    assert_eq!(names, ["t.bin.0000", "t.bin.0001", "t.bin.0002"]);

    // Row 5 changes (chunk 1): chunks 0 and 2 are the same files, chunk 1 is new.
    t.0[5 * 3] = 99.0;
    let second = write(&two.join("t.bin"), 10, &t, Some(&one));
    assert_eq!(second.reused, 64 + 32, "{second:?}");
    let same = |k: usize| inode(&one.join(&names[k])) == inode(&two.join(&names[k]));
    assert!(same(0) && !same(1) && same(2));
    // The old folder goes (as the checkpoint it replaced does): the new one reads complete.
    std::fs::remove_dir_all(&one).unwrap();
    let (_, a, b) = read(&two.join("t.bin"));
    assert_eq!((a, b), t.clone());

    // Grown by 3 rows (a buffer filling up): the full chunks are kept, the last is rewritten.
    let three = dir.join("three");
    std::fs::create_dir_all(&three).unwrap();
    let grown = table(13, 1.0);
    let mut g = grown.clone();
    g.0[5 * 3] = 99.0;
    let third = write(&three.join("t.bin"), 13, &g, Some(&two));
    assert_eq!(third.reused, 128, "chunks 0 and 1 of four: {third:?}");
    assert_eq!(read(&three.join("t.bin")).1, g.0);

    // A previous table of other columns or chunk size shares nothing, and is not taken for
    // this one's.
    let four = dir.join("four");
    std::fs::create_dir_all(&four).unwrap();
    let other = columns::write_chunked(
        &four.join("t.bin"),
        serde_json::json!({ "rows": 13 }),
        13,
        &[("a", &g.0), ("b", &g.1)],
        Some(&three),
        128,
    )
    .unwrap();
    assert_eq!(other.reused, 0, "chunks of 8 rows, not 4");
    assert_eq!(read(&four.join("t.bin")).1, g.0);

    // Rewritten in place with fewer rows: the chunks it no longer has are gone.
    let small = table(3, 2.0);
    write(&three.join("t.bin"), 3, &small, Some(&three));
    let mut left: Vec<_> = std::fs::read_dir(&three)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    left.sort();
    assert_eq!(left, ["t.bin", "t.bin.0000"]);
    assert_eq!(read(&three.join("t.bin")).1, small.0);
}

#[test]
fn damaged_missing_or_foreign_chunks_are_errors_naming_the_file() {
    let dir = Scratch::new("checkpoint_chunks", "damage");
    let path = dir.join("t.bin");
    let t = table(10, 0.0);
    let reset = || {
        for f in columns::chunk_files(&path) {
            let _ = std::fs::remove_file(f);
        }
        let _ = std::fs::remove_file(&path);
        write(&path, 10, &t, None);
    };
    let err = || columns::read_columns(&path).unwrap_err().to_string();

    reset();
    let chunk = dir.join("t.bin.0001");
    let mut bytes = std::fs::read(&chunk).unwrap();
    bytes[7] ^= 0x01;
    std::fs::write(&chunk, &bytes).unwrap();
    let e = err();
    assert!(e.contains("t.bin.0001") && e.contains("hash"), "{e}");

    reset();
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() - 4]).unwrap();
    let e = err();
    assert!(e.contains("t.bin.0001") && e.contains("truncated"), "{e}");

    reset();
    std::fs::remove_file(dir.join("t.bin.0002")).unwrap();
    let e = err();
    assert!(e.contains("t.bin.0002") && e.contains("missing"), "{e}");

    // Chunks swapped between two tables of the same shape: the hash tells them apart.
    reset();
    let other = dir.join("u.bin");
    write(&other, 10, &table(10, 5.0), None);
    std::fs::copy(dir.join("u.bin.0000"), dir.join("t.bin.0000")).unwrap();
    let e = err();
    assert!(e.contains("t.bin.0000") && e.contains("hash"), "{e}");

    // A header that names a file outside its folder is refused, not followed.
    reset();
    let header = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&header[16..]).replace("t.bin.0000", "../t.bin.00");
    let mut forged = b"SGRPLY2\0".to_vec();
    forged.extend((text.len() as u64).to_le_bytes());
    forged.extend(text.as_bytes());
    std::fs::write(&path, forged).unwrap();
    let e = err();
    assert!(
        e.contains("t.bin") && e.contains("not a file beside the header"),
        "{e}"
    );

    // The header truncated, or not a table at all.
    reset();
    let header = std::fs::read(&path).unwrap();
    std::fs::write(&path, &header[..header.len() - 3]).unwrap();
    let e = err();
    assert!(e.contains("t.bin") && e.contains("truncated"), "{e}");
    std::fs::write(&path, b"something else entirely").unwrap();
    let e = err();
    assert!(e.contains("t.bin") && e.contains("magic"), "{e}");
}

#[test]
fn a_file_of_the_unchunked_format_still_reads() {
    // Version 1: the magic, the JSON header's length, the header, each column's floats.
    let dir = Scratch::new("checkpoint_chunks", "v1");
    let path = dir.join("old.bin");
    let header = br#"{"meta":{"rows":2},"columns":[["a",6],["b",2]]}"#;
    let mut bytes = b"SGRPLY1\0".to_vec();
    bytes.extend((header.len() as u64).to_le_bytes());
    bytes.extend(header);
    let (a, b) = table(2, 3.0);
    for x in a.iter().chain(&b) {
        bytes.extend(x.to_le_bytes());
    }
    std::fs::write(&path, &bytes).unwrap();
    assert_eq!(read(&path), (serde_json::json!({ "rows": 2 }), a, b));
    std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
    let e = columns::read_columns(&path).unwrap_err().to_string();
    assert!(e.contains("truncated in column `b`"), "{e}");
}

#[test]
fn a_wrapped_replay_buffer_rewrites_only_the_chunks_around_its_write_position() {
    // 812-byte rows: 5165 rows a 4 MiB chunk, so 12000 rows make chunks of 5165, 5165, 1670.
    let dims = AgentDims {
        obs_dim: 100,
        act_dim: 1,
        goal_dim: 0,
    };
    let row = |i: usize| vec![i as f32; 100];
    let push = |buf: &mut ReplayBuffer, i: usize| {
        let (o, n) = (row(i), row(i + 1));
        buf.push(Transition {
            obs: &o,
            action: &[0.5],
            reward: i as f32,
            next_obs: &n,
            mask: 1.0,
            goal: None,
            next_goal: None,
        })
        .unwrap();
    };
    let mut buf = ReplayBuffer::new(12000, dims, 7).unwrap();
    for i in 0..12000 {
        push(&mut buf, i);
    }
    let dir = Scratch::new("checkpoint_chunks", "ring");
    let (one, two) = (dir.join("one"), dir.join("two"));
    std::fs::create_dir_all(&one).unwrap();
    std::fs::create_dir_all(&two).unwrap();
    let first = buf.save(&one.join("replay.bin"), None).unwrap();
    assert_eq!(first.reused, 0);
    // 100 new rows overwrite slots 0..100 (chunk 0): chunks 1 and 2 are linked.
    for i in 12000..12100 {
        push(&mut buf, i);
    }
    let second = buf.save(&two.join("replay.bin"), Some(&one)).unwrap();
    assert_eq!(second.reused, (5165 + 1670) * 812, "{second:?}");
    assert_eq!(
        second.written,
        5165 * 812 + header_len(&two.join("replay.bin"))
    );
    let mut back = ReplayBuffer::new(12000, dims, 0).unwrap();
    back.restore(&two.join("replay.bin"), 0).unwrap();
    for slot in [0, 99, 100, 5164, 5165, 11999] {
        assert_eq!(back.obs(slot), buf.obs(slot), "slot {slot}");
        assert_eq!(back.reward(slot), buf.reward(slot), "slot {slot}");
    }
    assert_eq!(back.pushed(), 12100);
}

fn header_len(path: &Path) -> u64 {
    std::fs::metadata(path).unwrap().len()
}
