//! Reporting: plain-text tables, charts and raster pictures, TensorBoard event files; each
//! written atomically ([`crate::files::write_atomic`]).

pub mod canvas;
pub mod font;
pub mod plot;
pub mod table;
pub mod tensorboard;

/// This machine's host name (`gethostname`), or "unknown".
pub fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname writes at most that much.
    let r = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    match (r, std::str::from_utf8(&buf[..end])) {
        (0, Ok(name)) if !name.is_empty() => name.to_string(),
        _ => "unknown".into(),
    }
}
