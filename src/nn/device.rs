//! Which burn `Device` the learners run on: `cpu`, `wgpu` or `auto`.
//!
//! burn 0.22 carries the backend in a runtime [`Device`] rather than a type parameter:
//! `Device::flex()` is the pure-Rust CPU backend (the fastest CPU backend measured here),
//! `Device::wgpu_options().device_kind(..).graphics_api(..).init()` opens a wgpu adapter and
//! returns an `Err` when it cannot (the lazy `Device::wgpu(..)` would only fail, with a panic,
//! on first use), and `.autodiff()` turns either into a training device.
//!
//! - `cpu`: burn flex.
//! - `wgpu`: the best real GPU adapter; where there is none, a software adapter (lavapipe),
//!   which is what the WGSL correctness tests run on; where there is no adapter at all, an
//!   `Err` that says so.
//! - `auto`: a real GPU adapter, else the CPU. A software adapter is never chosen: lavapipe
//!   runs a CORL-sized update about 50× slower than flex. The choice carries a sentence that
//!   says why it was made.
//!
//! Adapters are probed with the same `wgpu` crate burn uses, on Vulkan first and then the
//! other native APIs (the order burn's own `Auto` follows). The chosen adapter is then opened
//! through burn, pinned to the API it was found on, by its per-kind index: burn numbers
//! `DiscreteGpu(n)` among the discrete adapters of one API, and so does [`probe_adapters`].
//! A wgpu runtime can be opened once per process, so the opened device is cached.

use crate::error::{Error, Result};
use burn::tensor::wgpu::WgpuBackend;
use burn::tensor::{Device, DeviceKind};
use std::fmt;
use std::str::FromStr;
use std::sync::{Mutex, OnceLock};

/// What the user asked for (`--device cpu|wgpu|auto`).
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// burn flex on the host CPU.
    #[default]
    Cpu,
    /// A wgpu adapter: a real GPU, else a software one; `Err` when there is none.
    Wgpu,
    /// A real GPU adapter if there is one, else the CPU.
    Auto,
}

impl FromStr for DeviceChoice {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(Self::Cpu),
            "wgpu" => Ok(Self::Wgpu),
            "auto" => Ok(Self::Auto),
            _ => Err(Error::DeviceChoice { got: s.to_string() }),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Wgpu => "wgpu",
            Self::Auto => "auto",
        })
    }
}

/// How an adapter was classified.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterClass {
    /// Discrete, integrated or virtual GPU hardware.
    Gpu,
    /// A software rasterizer (lavapipe/llvmpipe, SwiftShader, WARP) or a CPU device type.
    Software,
}

/// One adapter found by [`probe_adapters`].
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub name: String,
    pub driver: String,
    pub api: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub class: AdapterClass,
    /// Index among adapters of the same `device_type` on the same API (burn's numbering).
    pub kind_index: usize,
}

impl AdapterReport {
    fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?}, driver {})",
            self.name, self.device_type, self.api, self.driver
        )
    }

    fn burn_kind(&self) -> DeviceKind {
        match self.device_type {
            wgpu::DeviceType::DiscreteGpu => DeviceKind::DiscreteGpu(self.kind_index),
            wgpu::DeviceType::IntegratedGpu => DeviceKind::IntegratedGpu(self.kind_index),
            wgpu::DeviceType::VirtualGpu => DeviceKind::VirtualGpu(self.kind_index),
            wgpu::DeviceType::Cpu | wgpu::DeviceType::Other => DeviceKind::Cpu,
        }
    }

    fn burn_api(&self) -> WgpuBackend {
        match self.api {
            wgpu::Backend::Vulkan => WgpuBackend::Vulkan,
            wgpu::Backend::Metal => WgpuBackend::Metal,
            wgpu::Backend::Dx12 => WgpuBackend::Dx12,
            wgpu::Backend::Gl => WgpuBackend::Gl,
            wgpu::Backend::BrowserWebGpu => WgpuBackend::WebGpu,
            wgpu::Backend::Noop => WgpuBackend::Auto,
        }
    }
}

/// Classifies an adapter from what wgpu reports. Software rasterizers sometimes report
/// themselves as `Other` or even as a GPU type, so their well-known names count too.
pub fn classify_adapter(name: &str, driver: &str, device_type: wgpu::DeviceType) -> AdapterClass {
    let text = format!("{name} {driver}").to_ascii_lowercase();
    let software_name = [
        "llvmpipe",
        "lavapipe",
        "softpipe",
        "swiftshader",
        "microsoft basic render",
        "warp",
    ]
    .iter()
    .any(|s| text.contains(s));
    match device_type {
        _ if software_name => AdapterClass::Software,
        wgpu::DeviceType::DiscreteGpu
        | wgpu::DeviceType::IntegratedGpu
        | wgpu::DeviceType::VirtualGpu => AdapterClass::Gpu,
        wgpu::DeviceType::Cpu | wgpu::DeviceType::Other => AdapterClass::Software,
    }
}

/// Why an explicit `wgpu` got `adapter`: a software one is a warning, since it runs far
/// slower than the CPU path (shared with the planner's device selection, `gpu::select`).
pub fn wgpu_reason(adapter: &str, software: bool) -> String {
    if software {
        format!(
            "wgpu: WARNING: no GPU adapter, using the software adapter {adapter}: for checking \
             correctness only, it trains and plans far slower than the CPU (--device cpu)"
        )
    } else {
        format!("wgpu: GPU adapter {adapter}")
    }
}

/// Every adapter on the native graphics APIs, Vulkan first (burn's `Auto` order); GL only
/// where none of the others has one, since probing GL on a machine without a display makes
/// Mesa's EGL print "XDG_RUNTIME_DIR is invalid" lines for nothing. Cheap: no device is
/// opened.
pub fn probe_adapters() -> Vec<AdapterReport> {
    let mut out = Vec::new();
    for api in [
        wgpu::Backend::Vulkan,
        wgpu::Backend::Metal,
        wgpu::Backend::Dx12,
        wgpu::Backend::Gl,
    ] {
        if api == wgpu::Backend::Gl && !out.is_empty() {
            break;
        }
        let backends = wgpu::Backends::from(api);
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let mut per_type = [0usize; 5];
        for adapter in adapters {
            let info = adapter.get_info();
            let slot = match info.device_type {
                wgpu::DeviceType::DiscreteGpu => 0,
                wgpu::DeviceType::IntegratedGpu => 1,
                wgpu::DeviceType::VirtualGpu => 2,
                wgpu::DeviceType::Cpu => 3,
                wgpu::DeviceType::Other => 4,
            };
            let kind_index = per_type[slot];
            per_type[slot] += 1;
            out.push(AdapterReport {
                class: classify_adapter(&info.name, &info.driver, info.device_type),
                name: info.name,
                driver: info.driver,
                api,
                device_type: info.device_type,
                kind_index,
            });
        }
    }
    out
}

/// What a [`DeviceChoice`] resolved to.
#[derive(Clone, Debug)]
pub struct ChosenDevice {
    /// The plain (inference) device; call [`ChosenDevice::train_device`] for autodiff.
    pub device: Device,
    /// `cpu` or `wgpu`.
    pub backend: &'static str,
    /// The adapter, for wgpu.
    pub adapter: Option<String>,
    /// Whether the adapter is a software rasterizer (never for `auto`).
    pub software: bool,
    /// One sentence on why this device was chosen.
    pub reason: String,
}

impl ChosenDevice {
    /// The backend and adapter in words, as run records keep it: `cpu`, `wgpu (NVIDIA H100)`.
    pub fn describe(&self) -> String {
        match &self.adapter {
            Some(a) => format!("{} ({a})", self.backend),
            None => self.backend.to_string(),
        }
    }

    /// The CPU (burn flex) device.
    pub fn cpu(reason: impl Into<String>) -> Self {
        Self {
            device: Device::flex(),
            backend: "cpu",
            adapter: None,
            software: false,
            reason: reason.into(),
        }
    }

    /// The same device with autodiff enabled, for training.
    pub fn train_device(&self) -> Device {
        self.device.clone().autodiff()
    }
}

/// Keeps freed tensor buffers in the heap instead of handing them back to the kernel.
///
/// burn flex allocates a fresh output buffer for nearly every op (256 KiB to 1 MiB at CORL
/// shapes). glibc serves blocks that size with `mmap`, or trims them off the heap top, so
/// every update page-faults and zero-fills its buffers again: 15 to 20% of a CPU update here,
/// and it is also what kept the two-thread GEMM from scaling. Raising glibc's mmap threshold
/// (to 32 MiB) and trim threshold (to 256 MiB) keeps them in the heap, at the cost of the
/// process holding on to up to that much freed memory. Process-wide and idempotent;
/// [`resolve_device`] calls it whenever it settles on the CPU. Returns whether it applied
/// (false off glibc).
pub fn tune_host_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc's <malloc.h>.
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        static DONE: OnceLock<bool> = OnceLock::new();
        *DONE.get_or_init(|| {
            // SAFETY: mallopt only adjusts allocator parameters and is thread-safe in glibc.
            let mmap = unsafe { mallopt(M_MMAP_THRESHOLD, 32 << 20) };
            let trim = unsafe { mallopt(M_TRIM_THRESHOLD, 256 << 20) };
            mmap == 1 && trim == 1
        })
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Resolves a choice against the adapters this machine has.
pub fn resolve_device(choice: DeviceChoice) -> Result<ChosenDevice> {
    let chosen = resolve_untuned(choice)?;
    if chosen.backend == "cpu" {
        tune_host_allocator();
    }
    Ok(chosen)
}

fn resolve_untuned(choice: DeviceChoice) -> Result<ChosenDevice> {
    match choice {
        DeviceChoice::Cpu => Ok(ChosenDevice::cpu("cpu was asked for (burn flex)")),
        DeviceChoice::Auto => {
            let adapters = probe_adapters();
            match adapters.iter().find(|a| a.class == AdapterClass::Gpu) {
                Some(gpu) => match open_wgpu(gpu) {
                    Ok(device) => Ok(ChosenDevice {
                        device,
                        backend: "wgpu",
                        adapter: Some(gpu.describe()),
                        software: false,
                        reason: format!("auto: found GPU adapter {}", gpu.describe()),
                    }),
                    Err(message) => Ok(ChosenDevice::cpu(format!(
                        "auto: GPU adapter {} did not open ({message}); using the CPU",
                        gpu.describe()
                    ))),
                },
                None => Ok(ChosenDevice::cpu(auto_cpu_reason(&adapters))),
            }
        }
        DeviceChoice::Wgpu => {
            let adapters = probe_adapters();
            let pick = adapters
                .iter()
                .find(|a| a.class == AdapterClass::Gpu)
                .or_else(|| adapters.iter().find(|a| a.class == AdapterClass::Software));
            let Some(pick) = pick else {
                return Err(Error::NoWgpuAdapter {
                    reason: "no adapter on Vulkan, Metal, DX12 or GL".to_string(),
                });
            };
            let device = open_wgpu(pick).map_err(|message| Error::NoWgpuAdapter {
                reason: format!("{} was found but did not open: {message}", pick.describe()),
            })?;
            let software = pick.class == AdapterClass::Software;
            Ok(ChosenDevice {
                device,
                backend: "wgpu",
                adapter: Some(pick.describe()),
                software,
                reason: wgpu_reason(&pick.describe(), software),
            })
        }
    }
}

/// Why `auto` fell back to the CPU, naming what was found.
pub fn auto_cpu_reason(adapters: &[AdapterReport]) -> String {
    if adapters.is_empty() {
        "auto: no wgpu adapter found; using the CPU (burn flex)".to_string()
    } else {
        let names: Vec<String> = adapters.iter().map(AdapterReport::describe).collect();
        format!(
            "auto: only software adapters found ({}); they are far slower than the CPU path, using the CPU (burn flex)",
            names.join("; ")
        )
    }
}

/// cubecl's settings for the process, before its first kernel (unless its config was
/// already read):
/// - One stream for every thread (cubecl's default is one per thread). Lockstep members
///   (`train::lockstep`) run their batched model's calls on whichever member's thread comes
///   last, and evaluation threads read a shared agent: tensors made on one thread's stream
///   and used on another's went wrong there (NaN actions after a few hundred HIRO updates of
///   two members in lockstep on lavapipe, where each alone trained fine).
/// - On a software adapter, minimal kernel autotuning (unless `CUBECL_AUTOTUNE_LEVEL` says
///   otherwise): every candidate kernel is one more LLVM compilation on the CPU and timing
///   them measures the CPU, so tuning costs minutes (a small wgpu training test: 81 s
///   minimal, over 7 min by default) and buys nothing.
fn configure_cubecl(software: bool) {
    use burn_cubecl::cubecl::config::{
        CubeClRuntimeConfig, RuntimeConfig, autotune::AutotuneLevel, streaming::StreamPolicy,
    };
    let mut config = CubeClRuntimeConfig::from_current_dir().override_from_env();
    config.streaming.policy = StreamPolicy::Single;
    if software && std::env::var_os("CUBECL_AUTOTUNE_LEVEL").is_none() {
        config.autotune.level = AutotuneLevel::Minimal;
    }
    // `false` when cubecl's config is already in use: then it stays as it is.
    let _ = CubeClRuntimeConfig::try_set(config);
}

/// Opens (once per process and adapter) a burn wgpu device.
fn open_wgpu(adapter: &AdapterReport) -> std::result::Result<Device, String> {
    type Opened = Vec<(
        (wgpu::Backend, String, usize),
        std::result::Result<Device, String>,
    )>;
    static OPENED: OnceLock<Mutex<Opened>> = OnceLock::new();
    let key = (
        adapter.api,
        format!("{:?}", adapter.device_type),
        adapter.kind_index,
    );
    let mut opened = OPENED
        .get_or_init(|| Mutex::new(Vec::new()))
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some((_, result)) = opened.iter().find(|(k, _)| *k == key) {
        return result.clone();
    }
    configure_cubecl(adapter.class == AdapterClass::Software);
    let result = Device::wgpu_options()
        .device_kind(adapter.burn_kind())
        .graphics_api(adapter.burn_api())
        .init()
        .map_err(|e| e.to_string());
    opened.push((key, result.clone()));
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_three_names_and_rejects_others() {
        assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
        assert_eq!(
            " WGPU ".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Wgpu
        );
        assert_eq!("auto".parse::<DeviceChoice>().unwrap(), DeviceChoice::Auto);
        let err = "cuda".parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(
            err.contains("cuda") && err.contains("cpu, wgpu, auto"),
            "{err}"
        );
    }

    #[test]
    fn software_adapters_are_recognised_by_type_and_by_name() {
        use wgpu::DeviceType::*;
        assert_eq!(
            classify_adapter("llvmpipe (LLVM 15.0.6, 256 bits)", "llvmpipe", Cpu),
            AdapterClass::Software
        );
        // lavapipe has been seen reporting `Other`; the name still gives it away.
        assert_eq!(
            classify_adapter("llvmpipe (LLVM 15)", "", Other),
            AdapterClass::Software
        );
        assert_eq!(
            classify_adapter("SwiftShader Device", "", IntegratedGpu),
            AdapterClass::Software
        );
        assert_eq!(
            classify_adapter("NVIDIA H100 80GB HBM3", "NVIDIA", DiscreteGpu),
            AdapterClass::Gpu
        );
        assert_eq!(
            classify_adapter("AMD Radeon Graphics (RADV)", "radv", IntegratedGpu),
            AdapterClass::Gpu
        );
    }
}
