//! The wgpu device for the tests that need one: a real GPU, else lavapipe; on a machine with
//! no wgpu adapter at all, `None` after saying the test is skipped and why.

use subgoal::nn::device::{ChosenDevice, DeviceChoice, resolve_device};

pub fn wgpu_or_skip() -> Option<ChosenDevice> {
    match resolve_device(DeviceChoice::Wgpu) {
        Ok(w) => {
            println!("{}", w.reason);
            Some(w)
        }
        Err(e) => {
            println!("skipped: {e}");
            None
        }
    }
}
