//! Headless rendering (`subgoal eval --video`): MuJoCo's renderer on an offscreen EGL context
//! draws the env's state (a maze seen whole from above, a hopper followed from the side),
//! and frames become an animated GIF.

use subgoal::env::make;
use subgoal::env::render::{Camera, tile, write_gif};

/// Per-channel spread of a frame's pixels: a blank (one-colour) frame has none.
fn spread(rgb: &[u8]) -> u32 {
    (0..3)
        .map(|c| {
            let px = rgb.iter().skip(c).step_by(3);
            let (lo, hi) = px.fold((255u8, 0u8), |(lo, hi), &v| (lo.min(v), hi.max(v)));
            (hi - lo) as u32
        })
        .sum()
}

#[test]
fn frames_show_the_state_and_follow_it() {
    for name in ["maze2d-umaze", "antmaze-umaze", "hopper"] {
        let mut env = make(name).unwrap();
        env.reset(3);
        let mut cam = Camera::new(env.as_ref(), 96, 64).unwrap_or_else(|e| {
            panic!("{name}: {e} (tools/setup installs Mesa's EGL: libegl1 libegl-mesa0 libgl1-mesa-dri)")
        });
        let first = cam.frame(env.as_ref()).unwrap();
        assert_eq!(first.len(), 96 * 64 * 3);
        assert!(spread(&first) > 60, "{name}: a blank frame");
        // The same state renders the same frame; a moved one another.
        assert_eq!(cam.frame(env.as_ref()).unwrap(), first, "{name}");
        let a = env.spec().act_dim;
        for _ in 0..30 {
            env.step(&vec![0.8; a]).unwrap();
        }
        let later = cam.frame(env.as_ref()).unwrap();
        assert_ne!(later, first, "{name}: the frame follows the state");
    }
}

#[test]
fn tiled_frames_become_an_animated_gif() {
    let (w, h) = (4, 2);
    let red: Vec<u8> = [255, 0, 0].repeat(w * h);
    let blue: Vec<u8> = [0, 0, 255].repeat(w * h);
    let both = tile(&[red.clone(), blue.clone()], w, h);
    // Row 0: four red pixels, then four blue.
    assert_eq!(&both[..3], &[255, 0, 0]);
    assert_eq!(&both[w * 3..w * 3 + 3], &[0, 0, 255]);
    assert_eq!(both.len(), 2 * w * h * 3);
    let dir = std::env::temp_dir().join(format!("subgoal-gif-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("x.gif");
    write_gif(&path, &[both.clone(), both], 2 * w, h, 10).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]) as usize, 2 * w);
    let mut decoder = gif::DecodeOptions::new();
    decoder.set_color_output(gif::ColorOutput::RGBA);
    let mut d = decoder
        .read_info(std::fs::File::open(&path).unwrap())
        .unwrap();
    let mut frames = 0;
    while let Some(f) = d.read_next_frame().unwrap() {
        assert_eq!(&f.buffer[..3], &[255, 0, 0]);
        frames += 1;
    }
    assert_eq!(frames, 2);
    std::fs::remove_dir_all(&dir).unwrap();
}
