//! HDF5 plumbing shared by the D4RL and Minari readers and the D4RL writer: opening with a
//! clear error for non-HDF5 or truncated files, reading float columns stored as float32 or
//! float64 (or integers), reading flag columns stored as h5py bools or integers, and writing
//! columns the way h5py does.
//!
//! Flags: h5py stores a numpy bool array as an HDF5 enum over int8 with members FALSE = 0
//! and TRUE = 1. hdf5-metno maps exactly that type to Rust `bool` (and writes `bool` the same
//! way, so files we write read back in Python as `dtype=bool`). Reading such a column
//! straight into `bool` would be undefined behaviour if a file held any other byte, so flags
//! are read into [`Flag8`], an `i8` with the same enum type, and checked to be 0 or 1.
//! Integer flags (u8, i8, or wider) are read through HDF5's integer conversion and checked
//! the same way.

use super::dataset::dataset_err;
use crate::error::Result;
use hdf5::types::{
    EnumMember, EnumType, FloatSize, H5Type, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode,
};
use std::io::Read;
use std::path::Path;

/// The HDF5 superblock signature. It sits at offset 0, or at 512·2^k after a user block.
const SIGNATURE: [u8; 8] = [0x89, b'H', b'D', b'F', b'\r', b'\n', 0x1a, b'\n'];

/// Opens `path` read-only. A missing file, a file without the HDF5 signature, or one HDF5
/// refuses to open (typically truncated: the superblock's end-of-file address lies past the
/// real end) each get an error that says which.
pub(crate) fn open(path: &Path) -> Result<hdf5::File> {
    let io_err = |e: std::io::Error| {
        let (what, fix) = match e.kind() {
            std::io::ErrorKind::NotFound => (
                "it does not exist".to_string(),
                "check the path (relative paths start at the current folder)",
            ),
            std::io::ErrorKind::IsADirectory => (
                "it is a folder, and not a Minari dataset folder (one holds \
                 data/metadata.json and data/main_data.hdf5)"
                    .to_string(),
                "pass a D4RL .hdf5 file or a Minari dataset folder",
            ),
            _ => (e.to_string(), "check the path and its permissions"),
        };
        dataset_err(
            path,
            "/",
            None,
            format!("cannot read the file: {what}"),
            fix,
        )
    };
    let mut file = std::fs::File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    if !has_signature(&mut file, len).map_err(io_err)? {
        return Err(dataset_err(
            path,
            "/",
            None,
            format!("not an HDF5 file (no HDF5 signature in its {len} bytes)"),
            "pass a D4RL .hdf5 file (or a Minari dataset folder); re-download it if it was overwritten",
        ));
    }
    drop(file);
    hdf5::File::open(path).map_err(|e| {
        dataset_err(
            path,
            "/",
            None,
            format!("HDF5 could not open it (truncated or corrupt?): {e}"),
            "re-download or re-write the file; an interrupted copy leaves a truncated file",
        )
    })
}

fn has_signature(file: &mut std::fs::File, len: u64) -> std::io::Result<bool> {
    use std::io::{Seek, SeekFrom};
    let mut offset = 0u64;
    while offset + 8 <= len {
        file.seek(SeekFrom::Start(offset))?;
        let mut buf = [0u8; 8];
        file.read_exact(&mut buf)?;
        if buf == SIGNATURE {
            return Ok(true);
        }
        offset = if offset == 0 { 512 } else { offset * 2 };
    }
    Ok(false)
}

/// The dataset at `key` (a path like `infos/goal`), `None` if any part of the path is absent.
/// A group where a dataset is expected is an error.
pub(crate) fn optional_dataset(
    file: &hdf5::Group,
    path: &Path,
    key: &str,
) -> Result<Option<hdf5::Dataset>> {
    let mut group = file.clone();
    let parts: Vec<&str> = key.split('/').collect();
    for (i, part) in parts.iter().enumerate() {
        if !group.link_exists(part) {
            return Ok(None);
        }
        if i + 1 < parts.len() {
            group = match group.group(part) {
                Ok(g) => g,
                Err(_) => return Ok(None),
            };
        }
    }
    let last = parts[parts.len() - 1];
    match group.dataset(last) {
        Ok(ds) => Ok(Some(ds)),
        Err(e) => Err(dataset_err(
            path,
            key,
            None,
            format!("is not a dataset ({e})"),
            "store this key as a flat dataset, as D4RL does",
        )),
    }
}

pub(crate) fn required_dataset(
    file: &hdf5::Group,
    path: &Path,
    key: &str,
    fix: &str,
) -> Result<hdf5::Dataset> {
    optional_dataset(file, path, key)?
        .ok_or_else(|| dataset_err(path, key, None, "is missing", fix))
}

/// A read float column: values as f32 and the dataset's shape.
pub(crate) struct FloatColumn {
    pub data: Vec<f32>,
    pub shape: Vec<usize>,
}

impl FloatColumn {
    /// Leading dimension (rows).
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }

    /// Values per row: the product of the trailing dimensions (1 for a 1-D column).
    pub fn dim(&self) -> usize {
        self.shape.iter().skip(1).product()
    }
}

fn hdf5_err(path: &Path, key: &str, what: &str, e: hdf5::Error) -> crate::error::Error {
    dataset_err(
        path,
        key,
        None,
        format!("{what}: {e}"),
        "re-write the file; it may be truncated or corrupt",
    )
}

fn dtype_of(ds: &hdf5::Dataset, path: &Path, key: &str) -> Result<TypeDescriptor> {
    ds.dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| hdf5_err(path, key, "cannot read its datatype", e))
}

/// Reads a numeric column as f32. float32 is read as is; float64 is read as f64 and narrowed
/// here (an out-of-range value becomes ±Inf and is then caught by the finite check, rather
/// than silently clamped by HDF5's conversion); integers go through HDF5's conversion.
pub(crate) fn read_floats(ds: &hdf5::Dataset, path: &Path, key: &str) -> Result<FloatColumn> {
    let shape = ds.shape();
    if shape.is_empty() {
        return Err(dataset_err(
            path,
            key,
            None,
            "is a scalar, expected one row per step",
            "store it as [N] or [N, dim]",
        ));
    }
    let read_err = |e| hdf5_err(path, key, "cannot read its values", e);
    let data = match dtype_of(ds, path, key)? {
        TypeDescriptor::Float(FloatSize::U4) => ds.read_raw::<f32>().map_err(read_err)?,
        TypeDescriptor::Float(FloatSize::U8) => ds
            .read_raw::<f64>()
            .map_err(read_err)?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            ds.read_raw::<f32>().map_err(read_err)?
        }
        other => {
            return Err(dataset_err(
                path,
                key,
                None,
                format!("has datatype {other}, expected float32 or float64"),
                "store float columns as float32 (D4RL) or float64",
            ));
        }
    };
    Ok(FloatColumn { data, shape })
}

/// An `i8` with h5py's bool enum type, so bool columns read without trusting their bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(transparent)]
pub(crate) struct Flag8(i8);

// SAFETY: `Flag8` is a transparent i8, and the descriptor is an enum over a 1-byte signed
// integer, so HDF5 writes exactly one i8 per element into the buffer.
unsafe impl H5Type for Flag8 {
    fn type_descriptor() -> TypeDescriptor {
        TypeDescriptor::Enum(EnumType {
            size: IntSize::U1,
            signed: true,
            members: vec![
                EnumMember {
                    name: "FALSE".to_owned(),
                    value: 0,
                },
                EnumMember {
                    name: "TRUE".to_owned(),
                    value: 1,
                },
            ],
        })
    }
}

/// Reads a flag column: h5py bool (enum int8 FALSE/TRUE) or any integer type, values 0 or 1.
pub(crate) fn read_flags(
    ds: &hdf5::Dataset,
    path: &Path,
    key: &str,
) -> Result<(Vec<bool>, Vec<usize>)> {
    let shape = ds.shape();
    if shape.is_empty() {
        return Err(dataset_err(
            path,
            key,
            None,
            "is a scalar, expected one flag per step",
            "store it as [N] bool",
        ));
    }
    let read_err = |e| hdf5_err(path, key, "cannot read its values", e);
    let values: Vec<i64> = match dtype_of(ds, path, key)? {
        TypeDescriptor::Boolean => ds
            .read_raw::<Flag8>()
            .map_err(read_err)?
            .into_iter()
            .map(|f| f.0 as i64)
            .collect(),
        TypeDescriptor::Integer(IntSize::U1) => ds
            .read_raw::<i8>()
            .map_err(read_err)?
            .into_iter()
            .map(i64::from)
            .collect(),
        TypeDescriptor::Unsigned(IntSize::U1) => ds
            .read_raw::<u8>()
            .map_err(read_err)?
            .into_iter()
            .map(i64::from)
            .collect(),
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
            ds.read_raw::<i64>().map_err(read_err)?
        }
        other => {
            return Err(dataset_err(
                path,
                key,
                None,
                format!("has datatype {other}, expected bool or an integer type"),
                "store flags as bool (numpy `.astype(bool)`) or uint8 0/1",
            ));
        }
    };
    if let Some(row) = values.iter().position(|&v| v != 0 && v != 1) {
        return Err(dataset_err(
            path,
            key,
            Some(row),
            format!("flag value {} is neither 0 nor 1", values[row]),
            "store flags as bool or as 0/1 integers",
        ));
    }
    Ok((values.into_iter().map(|v| v == 1).collect(), shape))
}

/// Reads a scalar string dataset (h5py writes a Python `str` as variable-length UTF-8).
/// `None` when the dataset holds something else: metadata is advisory.
pub(crate) fn read_string(ds: &hdf5::Dataset) -> Option<String> {
    if let Ok(s) = ds.read_scalar::<VarLenUnicode>() {
        return Some(s.as_str().to_string());
    }
    ds.read_scalar::<VarLenAscii>()
        .ok()
        .map(|s| s.as_str().to_string())
}

/// Writes an f32 column of shape [rows] (dim == 1 and `one_d`) or [rows, dim].
pub(crate) fn write_floats(
    group: &hdf5::Group,
    name: &str,
    data: &[f32],
    rows: usize,
    dim: usize,
    one_d: bool,
) -> hdf5::Result<()> {
    let ds = if one_d {
        group.new_dataset::<f32>().shape([rows]).create(name)?
    } else {
        group.new_dataset::<f32>().shape([rows, dim]).create(name)?
    };
    ds.write_raw(data)
}

/// Writes a [rows] bool column as h5py's bool enum (hdf5-metno's `bool` type is that enum).
pub(crate) fn write_flags(group: &hdf5::Group, name: &str, flags: &[bool]) -> hdf5::Result<()> {
    group
        .new_dataset::<bool>()
        .shape([flags.len()])
        .create(name)?
        .write_raw(flags)
}

/// Writes a scalar variable-length UTF-8 string dataset, as h5py does for `f[name] = "..."`.
pub(crate) fn write_string(group: &hdf5::Group, name: &str, value: &str) -> hdf5::Result<()> {
    let s: VarLenUnicode = value
        .parse()
        .map_err(|e| hdf5::Error::from(format!("{e}").as_str()))?;
    group
        .new_dataset::<VarLenUnicode>()
        .create(name)?
        .write_scalar(&s)
}
