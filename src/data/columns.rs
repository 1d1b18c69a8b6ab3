//! Chunked column files: how a checkpoint keeps a replay buffer's rows (and HIRO's c-step
//! segments beside its high-level buffer), so that each checkpoint writes only the rows that
//! changed since the one before.
//!
//! A table of `rows` rows with named f32 columns (each `width` floats per row) is stored as
//! a header file `NAME` and chunk files `NAME.0000`, `NAME.0001`, …, each holding
//! `chunk_rows` consecutive rows (the last one the rest): every column's floats of those rows
//! (little-endian), column after column. The header is `MAGIC_V2`, its JSON length (u64
//! little-endian) and the JSON `{"meta", "rows", "chunk_rows", "columns": [[name, width]],
//! "chunks": [{"file", "rows", "bytes", "hash"}]}`, where `hash` is the chunk's XXH3-128.
//!
//! Why chunks: an online run checkpoints its whole replay buffer every `checkpoint_every`
//! steps (HIRO's Ant Maze buffers are ~0.7 GB at a million rows), but a ring buffer changes
//! only around its write position between two checkpoints. A write given the previous
//! checkpoint's folder hard-links from there every chunk whose content hash (and size)
//! is unchanged, and writes the others: the checkpoint folder is still complete on its own
//! (a link is a name of the same bytes, which nothing ever writes into again: every write
//! makes a new file), so it stays atomic as a whole by its writer's rename, and deleting the
//! old checkpoint leaves the new one intact. Where a link cannot be made (a file system
//! without hard links), the chunk is written.
//!
//! Reading checks every chunk's length and hash against the header: a damaged or swapped
//! chunk is an error naming its file. Files of version 1 (`MAGIC_V1`: the header and every
//! column in one file, written before chunking) are still read.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The start of a version-2 (chunked) header file.
const MAGIC_V2: &[u8; 8] = b"SGRPLY2\0";
/// The start of a version-1 file: header and columns in one (read only).
const MAGIC_V1: &[u8; 8] = b"SGRPLY1\0";
/// The size a chunk aims at: small next to a checkpoint of a million rows (so one
/// checkpoint's new rows touch few of them), large enough that a big buffer makes a few
/// hundred files, not millions.
pub const CHUNK_BYTES: usize = 4 << 20;

/// What a write did: bytes written anew, and bytes taken over from the previous folder by
/// a hard link.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WriteStats {
    pub written: u64,
    pub reused: u64,
}

impl std::ops::AddAssign for WriteStats {
    fn add_assign(&mut self, other: Self) {
        self.written += other.written;
        self.reused += other.reused;
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    meta: serde_json::Value,
    rows: usize,
    chunk_rows: usize,
    columns: Vec<(String, usize)>,
    chunks: Vec<ChunkEntry>,
}

#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ChunkEntry {
    file: String,
    rows: usize,
    bytes: u64,
    /// XXH3-128 of the chunk's bytes, as 32 hex digits.
    hash: String,
}

/// [`write_chunked`] with chunks of about [`CHUNK_BYTES`].
pub fn write_columns(
    path: &Path,
    meta: serde_json::Value,
    rows: usize,
    columns: &[(&str, &[f32])],
    previous: Option<&Path>,
) -> Result<WriteStats> {
    write_chunked(path, meta, rows, columns, previous, CHUNK_BYTES)
}

/// Writes the table of `rows` rows with `columns` (each holding `rows × width` floats, row
/// after row) and `meta` as `path` and its chunk files (`path` must not exist yet: it goes
/// into a fresh folder). `previous`: the folder holding the last version of the same file
/// name (the run's checkpoint before this one), whose unchanged chunks are linked instead of
/// written. `chunk_bytes` sets how many rows go into a chunk (at least one).
pub fn write_chunked(
    path: &Path,
    meta: serde_json::Value,
    rows: usize,
    columns: &[(&str, &[f32])],
    previous: Option<&Path>,
    chunk_bytes: usize,
) -> Result<WriteStats> {
    let widths: Vec<(String, usize)> = columns
        .iter()
        .map(|(name, data)| {
            let width = if rows == 0 { 0 } else { data.len() / rows };
            assert_eq!(
                data.len(),
                rows * width,
                "column `{name}` holds {} floats, not a whole number of {rows} rows",
                data.len()
            );
            ((*name).to_owned(), width)
        })
        .collect();
    let row_bytes = 4 * widths.iter().map(|(_, w)| w).sum::<usize>();
    let chunk_rows = (chunk_bytes / row_bytes.max(1)).max(1);
    let name = file_name(path);
    let dir = path.parent().unwrap_or(Path::new("."));
    // Rewriting a table in place: its old chunks go first (the new one may have fewer), and
    // none of them can be reused from the folder they are being replaced in.
    for old in chunk_files(path) {
        let _ = std::fs::remove_file(old);
    }
    let previous = previous.filter(|p| !same_folder(p, dir));
    let earlier = previous.and_then(|dir| {
        let old = dir.join(&name);
        read_header(&old)
            .ok()
            .filter(|h| h.chunk_rows == chunk_rows && h.columns == widths)
            .map(|h| (dir.to_path_buf(), h.chunks))
    });
    let mut stats = WriteStats::default();
    let mut chunks = Vec::new();
    for (k, start) in (0..rows).step_by(chunk_rows).enumerate() {
        let end = (start + chunk_rows).min(rows);
        let parts: Vec<Cow<[u8]>> = columns
            .iter()
            .zip(&widths)
            .map(|((_, data), (_, w))| le_bytes(&data[start * w..end * w]))
            .collect();
        let mut hasher = xxhash_rust::xxh3::Xxh3Default::new();
        for part in &parts {
            hasher.update(part);
        }
        let entry = ChunkEntry {
            file: format!("{name}.{k:04}"),
            rows: end - start,
            bytes: parts.iter().map(|p| p.len() as u64).sum(),
            hash: format!("{:032x}", hasher.digest128()),
        };
        let target = dir.join(&entry.file);
        let linked = earlier.as_ref().is_some_and(|(old_dir, old)| {
            let old_file = old_dir.join(&entry.file);
            old.get(k) == Some(&entry)
                && std::fs::metadata(&old_file).is_ok_and(|m| m.len() == entry.bytes)
                && std::fs::hard_link(&old_file, &target).is_ok()
        });
        if linked {
            stats.reused += entry.bytes;
        } else {
            write_file(&target, &parts)?;
            stats.written += entry.bytes;
        }
        chunks.push(entry);
    }
    let header = Header {
        meta,
        rows,
        chunk_rows,
        columns: widths,
        chunks,
    };
    let json = serde_json::to_vec(&header).expect("a JSON value serialises");
    let len = (json.len() as u64).to_le_bytes();
    write_file(path, &[&MAGIC_V2[..], &len[..], &json[..]])?;
    stats.written += (MAGIC_V2.len() + len.len() + json.len()) as u64;
    Ok(stats)
}

/// Reads a table written by [`write_columns`] (or a version-1 file): its `meta` and its
/// columns by name, every chunk checked for presence, length and hash.
pub fn read_columns(path: &Path) -> Result<(serde_json::Value, Vec<(String, Vec<f32>)>)> {
    let bytes = read(path)?;
    if bytes.get(..8) == Some(MAGIC_V1.as_slice()) {
        return read_v1(path, &bytes);
    }
    let header = parse_header(path, &bytes)?;
    let bad = |file: &Path, key: &str, message: String| Error::Checkpoint {
        path: file.to_path_buf(),
        key: key.into(),
        message,
    };
    let rows: usize = header.chunks.iter().map(|c| c.rows).sum();
    if rows != header.rows {
        return Err(bad(
            path,
            "chunks",
            format!(
                "its chunks hold {rows} rows, the header says {}",
                header.rows
            ),
        ));
    }
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut columns: Vec<(String, Vec<f32>)> = header
        .columns
        .iter()
        .map(|(name, w)| (name.clone(), Vec::with_capacity(header.rows * w)))
        .collect();
    let row_floats: usize = header.columns.iter().map(|(_, w)| w).sum();
    for (k, chunk) in header.chunks.iter().enumerate() {
        // The file name comes from the header: a plain name in this folder, nothing else.
        if Path::new(&chunk.file).file_name().and_then(|f| f.to_str()) != Some(&chunk.file) {
            return Err(bad(
                path,
                "chunks",
                format!(
                    "chunk {k} names `{}`, not a file beside the header",
                    chunk.file
                ),
            ));
        }
        let last = k + 1 == header.chunks.len();
        if chunk.rows == 0
            || chunk.rows > header.chunk_rows
            || (!last && chunk.rows != header.chunk_rows)
        {
            return Err(bad(
                path,
                "chunks",
                format!(
                    "chunk {k} holds {} rows in chunks of {}",
                    chunk.rows, header.chunk_rows
                ),
            ));
        }
        let file = dir.join(&chunk.file);
        let raw = std::fs::read(&file).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => bad(
                &file,
                "chunks",
                format!("{} names this chunk file and it is missing", path.display()),
            ),
            _ => Error::Io {
                path: file.clone(),
                source: e,
            },
        })?;
        let want = chunk.rows * row_floats * 4;
        if raw.len() != want || chunk.bytes != want as u64 {
            return Err(bad(
                &file,
                "bytes",
                format!(
                    "the chunk holds {} bytes, its {} rows need {want} (the file is truncated or \
                     not this table's)",
                    raw.len(),
                    chunk.rows
                ),
            ));
        }
        let hash = format!("{:032x}", xxhash_rust::xxh3::xxh3_128(&raw));
        if hash != chunk.hash {
            return Err(bad(
                &file,
                "hash",
                format!(
                    "the chunk's content hash is {hash}, {} wrote {}: the file is damaged",
                    path.display(),
                    chunk.hash
                ),
            ));
        }
        let mut at = 0;
        for ((_, column), (_, w)) in columns.iter_mut().zip(&header.columns) {
            let end = at + chunk.rows * w * 4;
            column.extend(floats(&raw[at..end]));
            at = end;
        }
    }
    Ok((header.meta, columns))
}

/// Takes column `name` of `columns`, checking it holds `len` floats.
pub fn take_column(
    path: &Path,
    columns: &mut Vec<(String, Vec<f32>)>,
    name: &str,
    len: usize,
) -> Result<Vec<f32>> {
    let bad = |message: String| Error::Checkpoint {
        path: path.to_path_buf(),
        key: name.into(),
        message,
    };
    let i = columns
        .iter()
        .position(|(n, _)| n == name)
        .ok_or_else(|| bad("the column is missing".into()))?;
    let (_, column) = columns.swap_remove(i);
    if column.len() != len {
        return Err(bad(format!(
            "the column holds {} floats, the header's rows need {len}",
            column.len()
        )));
    }
    Ok(column)
}

/// The chunk files a header at `path` names (none for a version-1 file or one that cannot
/// be read), so that a caller moving or checking a table sees every file of it.
pub fn chunk_files(path: &Path) -> Vec<PathBuf> {
    let dir = path.parent().unwrap_or(Path::new("."));
    read_header(path)
        .map(|h| h.chunks.iter().map(|c| dir.join(&c.file)).collect())
        .unwrap_or_default()
}

fn same_folder(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .and_then(|f| f.to_str())
        .expect("a table file has a UTF-8 name")
        .to_owned()
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn read_header(path: &Path) -> Result<Header> {
    parse_header(path, &read(path)?)
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let bad = |message: String| Error::Checkpoint {
        path: path.to_path_buf(),
        key: "replay".into(),
        message,
    };
    if bytes.get(..8) != Some(MAGIC_V2.as_slice()) {
        return Err(bad("not a subgoal replay file (wrong magic bytes)".into()));
    }
    let json = json_span(bytes).ok_or_else(|| bad("the header is truncated".into()))?;
    if json.end != bytes.len() {
        return Err(bad(format!(
            "{} bytes follow the header",
            bytes.len() - json.end
        )));
    }
    serde_json::from_slice(&bytes[json]).map_err(|e| bad(format!("the header: {e}")))
}

/// Where the JSON header of a file lies (after the magic and its u64 length); `None` where
/// the file is too short for it. Lengths come from the file: checked arithmetic, so a
/// damaged one is an error, not a panic.
fn json_span(bytes: &[u8]) -> Option<std::ops::Range<usize>> {
    let len = u64::from_le_bytes(bytes.get(8..16)?.try_into().expect("8 bytes"));
    let end = usize::try_from(len)
        .ok()?
        .checked_add(16)
        .filter(|&end| end <= bytes.len())?;
    Some(16..end)
}

/// A version-1 file: `{"meta", "columns": [[name, floats]]}`, then each column's floats.
fn read_v1(path: &Path, bytes: &[u8]) -> Result<(serde_json::Value, Vec<(String, Vec<f32>)>)> {
    let bad = |message: String| Error::Checkpoint {
        path: path.to_path_buf(),
        key: "replay".into(),
        message,
    };
    let json = json_span(bytes).ok_or_else(|| bad("the header is truncated".into()))?;
    let mut at = json.end;
    let header: serde_json::Value = serde_json::from_slice(&bytes[json])
        .map_err(|e| bad(format!("the header is not JSON: {e}")))?;
    let names: Vec<(String, usize)> = serde_json::from_value(header["columns"].clone())
        .map_err(|e| bad(format!("header `columns`: {e}")))?;
    let mut columns = Vec::with_capacity(names.len());
    for (name, len) in names {
        let end = len
            .checked_mul(4)
            .and_then(|n| n.checked_add(at))
            .filter(|&end| end <= bytes.len())
            .ok_or_else(|| bad(format!("the file is truncated in column `{name}`")))?;
        columns.push((name, floats(&bytes[at..end]).collect()));
        at = end;
    }
    if at != bytes.len() {
        return Err(bad(format!(
            "{} bytes follow the last column",
            bytes.len() - at
        )));
    }
    Ok((header["meta"].clone(), columns))
}

/// `values` as little-endian bytes: borrowed where the host is little-endian.
fn le_bytes(values: &[f32]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(values))
    } else {
        Cow::Owned(values.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
}

fn floats(raw: &[u8]) -> impl Iterator<Item = f32> + '_ {
    raw.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
}

/// Writes `parts` one after another as the new file `path` and syncs it.
fn write_file(path: &Path, parts: &[impl AsRef<[u8]>]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    // A new file, never an old one truncated: a name left over could be a link to a chunk of
    // the previous checkpoint, whose bytes must not change.
    let _ = std::fs::remove_file(path);
    let mut out = std::io::BufWriter::new(std::fs::File::create_new(path).map_err(io)?);
    for part in parts {
        out.write_all(part.as_ref()).map_err(io)?;
    }
    out.into_inner()
        .map_err(|e| io(e.into_error()))?
        .sync_all()
        .map_err(io)
}
