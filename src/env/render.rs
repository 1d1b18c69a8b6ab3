//! Headless frames of an env's state: MuJoCo's own renderer (mujoco-rs `renderer`) on an
//! offscreen EGL context, no display needed. Mesa's EGL gives one on a machine without a GPU
//! (llvmpipe); Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri packages provide it.
//!
//! A [`Camera`] mirrors an env into its own copy of the simulation (the env's data is never
//! touched, so rendering cannot change an episode), then renders RGB frames. Mazes are seen
//! from straight above, whole; the other envs from a camera that follows the body.
//! [`write_gif`] turns frames into an animated GIF.

use super::Env;
use super::sim::Sim;
use crate::error::{Error, Result};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use std::path::Path;

fn render_err(message: String) -> Error {
    Error::Render {
        message,
        fix: "rendering needs an EGL driver: apt-get install libegl1 libegl-mesa0 \
              libgl1-mesa-dri (Mesa renders on the CPU where there is no GPU)"
            .into(),
    }
}

/// Renders one env's state as `width × height` RGB frames.
pub struct Camera {
    sim: Sim,
    renderer: MjRenderer,
    pub width: usize,
    pub height: usize,
}

impl Camera {
    /// A camera for `env` (any env of its kind: only the model is read).
    pub fn new(env: &dyn Env, width: usize, height: usize) -> Result<Self> {
        let mut sim = env.sim().twin();
        sim.set_state(env.qpos(), env.qvel())?;
        let name = env.spec().name;
        let walls = sim.box_geoms_xy_bounds().filter(|_| name.contains("maze"));
        let model = sim.model();
        let camera = if let Some((lo, hi)) = walls {
            // The whole maze from straight above: looking at the walls' centre from where the
            // larger side fills the view (45° field of view) with a tenth to spare.
            let mut c = MjvCamera::new_free(model);
            c.lookat = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, 0.0];
            let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]);
            c.distance = 1.1 * extent / 2.0 / (22.5f64).to_radians().tan();
            c.elevation = -90.0;
            c.azimuth = 90.0;
            c
        } else {
            // Follow the torso (body 1) from the side, a little above.
            let mut c = MjvCamera::new_tracking(1);
            c.distance = 4.0;
            c.elevation = -15.0;
            c.azimuth = 90.0;
            c
        };
        let renderer = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .camera(camera)
            .rgb(true)
            .depth(false)
            .build(model)
            .map_err(|e| {
                render_err(format!("{name}: the offscreen renderer did not start: {e}"))
            })?;
        Ok(Self {
            sim,
            renderer,
            width,
            height,
        })
    }

    /// The frame of `env`'s current state, row-major RGB, top row first.
    pub fn frame(&mut self, env: &dyn Env) -> Result<Vec<u8>> {
        self.sim.set_state(env.qpos(), env.qvel())?;
        self.renderer
            .sync_data(self.sim.data_mut())
            .map_err(|e| render_err(format!("scene update: {e}")))?;
        self.renderer
            .render()
            .map_err(|e| render_err(format!("render: {e}")))?;
        let rgb = self
            .renderer
            .rgb_flat()
            .ok_or_else(|| render_err("the renderer kept no RGB buffer".into()))?;
        Ok(rgb.to_vec())
    }
}

/// Frames side by side: `frames[k]` (each `width × height` RGB) in column k of one picture.
pub fn tile(frames: &[Vec<u8>], width: usize, height: usize) -> Vec<u8> {
    let n = frames.len();
    let mut out = vec![0u8; n * width * height * 3];
    for (k, f) in frames.iter().enumerate() {
        for y in 0..height {
            let src = &f[y * width * 3..(y + 1) * width * 3];
            let at = (y * n * width + k * width) * 3;
            out[at..at + width * 3].copy_from_slice(src);
        }
    }
    out
}

/// Writes RGB `frames` (`width × height`) as an animated GIF looping forever, `delay_cs`
/// hundredths of a second per frame, atomically.
pub fn write_gif(
    path: &Path,
    frames: &[Vec<u8>],
    width: usize,
    height: usize,
    delay_cs: u16,
) -> Result<()> {
    let gif_err = |e: gif::EncodingError| Error::Render {
        message: format!("{}: {e}", path.display()),
        fix: "write to a folder that exists and is writable".into(),
    };
    let (w, h) = (
        u16::try_from(width)
            .map_err(|_| render_err(format!("{width} px is too wide for a GIF")))?,
        u16::try_from(height)
            .map_err(|_| render_err(format!("{height} px is too tall for a GIF")))?,
    );
    let mut bytes = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut bytes, w, h, &[]).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        for f in frames {
            // Speed 10: NeuQuant palettes at a tenth of the pixels, a few ms per frame.
            let mut frame = gif::Frame::from_rgb_speed(w, h, f, 10);
            frame.delay = delay_cs;
            enc.write_frame(&frame).map_err(gif_err)?;
        }
    }
    crate::files::write_atomic(path, &bytes)
}

/// Writes RGB `frames` (`width × height`) as an H.264 MP4 at `fps` through `ffmpeg` (raw
/// frames on its stdin), into a temporary file renamed at the end; a missing ffmpeg is said,
/// with the fix.
pub fn write_mp4(
    path: &Path,
    frames: &[Vec<u8>],
    width: usize,
    height: usize,
    fps: u32,
) -> Result<()> {
    use std::io::Write;
    let fail = |message: String| Error::Render {
        message: format!("{}: {message}", path.display()),
        fix: "install ffmpeg (apt-get install ffmpeg), or write a .gif".into(),
    };
    let tmp = path.with_extension("tmp.mp4");
    let mut child = std::process::Command::new("ffmpeg")
        .args([
            "-y",
            "-loglevel",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
        ])
        .arg(format!("{width}x{height}"))
        .args(["-r", &fps.to_string(), "-i", "-", "-pix_fmt", "yuv420p"])
        .arg(&tmp)
        .stdin(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| fail(format!("ffmpeg did not start ({e})")))?;
    {
        let stdin = child.stdin.as_mut().expect("piped");
        for f in frames {
            stdin
                .write_all(f)
                .map_err(|e| fail(format!("writing frames to ffmpeg: {e}")))?;
        }
    }
    let status = child.wait().map_err(|e| fail(format!("ffmpeg: {e}")))?;
    if !status.success() {
        let _ = std::fs::remove_file(&tmp);
        return Err(fail(format!("ffmpeg failed ({status})")));
    }
    std::fs::rename(&tmp, path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}
