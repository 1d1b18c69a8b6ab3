//! The wgpu device for the tests that need one: a real GPU, else lavapipe. Such a test skips
//! only where the machine has no wgpu adapter at all, and says so on the real stderr (libtest
//! hides a passing test's output); an adapter that is there but does not open fails the test,
//! and `SUBGOAL_REQUIRE_WGPU=1` (set by `tools/gpu-check run`) turns every skip into a failure.

use std::io::Write;
use subgoal::nn::device::{ChosenDevice, DeviceChoice, probe_adapters, resolve_device};

/// `true` (after saying why the test skips) where this machine has no wgpu adapter.
pub fn no_adapter(test: &str) -> bool {
    if !probe_adapters().is_empty() {
        return false;
    }
    let why = "no wgpu adapter on this machine (Debian: apt install mesa-vulkan-drivers)";
    if std::env::var_os("SUBGOAL_REQUIRE_WGPU").is_some() {
        panic!("{test}: {why}, and SUBGOAL_REQUIRE_WGPU is set");
    }
    // Straight to the process's stderr: the print macros are captured for passing tests.
    let _ = writeln!(std::io::stderr(), "[skip] {test}: {why}");
    true
}

/// The wgpu device, or `None` (after saying so) where this machine has no adapter.
#[allow(dead_code)] // not every test binary that includes this file uses both helpers
pub fn wgpu_or_skip(test: &str) -> Option<ChosenDevice> {
    if no_adapter(test) {
        return None;
    }
    let w = resolve_device(DeviceChoice::Wgpu)
        .unwrap_or_else(|e| panic!("{test}: a wgpu adapter was found but did not open: {e}"));
    println!("{}", w.reason);
    Some(w)
}
