//! Raw wgpu for the hand-written WGSL kernels (`shaders/`): one device and queue per adapter,
//! opened once per process and shared, and the device choice (`cpu | wgpu | auto`) for the
//! parts of the crate that run those kernels (the CEM planner, [`planner::WgpuPlanner`]).
//!
//! burn keeps its own wgpu device for the learners (`crate::nn::device`); these kernels need
//! buffers, pipelines and dispatch order under their own control, so they open a second
//! device on the same adapter. The adapter is chosen by the same rules, from the same probe
//! and classification (`crate::nn::device::probe_adapters`, `classify_adapter`):
//! - `wgpu`: the first real GPU adapter, else a software one (lavapipe, for the correctness
//!   tests); no adapter at all is [`Error::NoWgpuAdapter`], which names the fix (install a
//!   Vulkan driver: mesa-vulkan-drivers for lavapipe, or the GPU's driver).
//! - `auto`: a real GPU adapter, else the CPU, with a sentence that says why. A software
//!   adapter is never taken: lavapipe is about 100× slower than the CPU planner.
//!
//! The device is requested with WebGPU's downlevel defaults (so GL and older drivers qualify)
//! plus the adapter's own storage-buffer and buffer-size limits: the planner's arena at
//! K = 16384 is tens of MiB, and the default 128 MiB binding cap is the adapter's to raise.

pub mod planner;

pub use planner::WgpuPlanner;

use crate::error::{Error, Result};
use crate::nn::device::{
    AdapterClass, AdapterReport, DeviceChoice, auto_cpu_reason, probe_adapters,
};
use std::sync::{Arc, Mutex, OnceLock};

/// An opened wgpu device and queue on one adapter.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    /// "name (type, API, driver …)".
    pub adapter: String,
    /// A software rasterizer (lavapipe): fine for correctness, never for timings.
    pub software: bool,
    /// Limits the device was opened with.
    pub limits: wgpu::Limits,
    // Adapters and devices hold on to their instance; kept so the owner is explicit.
    _instance: wgpu::Instance,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter)
            .field("software", &self.software)
            .finish()
    }
}

/// What a [`DeviceChoice`] resolved to for the WGSL kernels.
#[derive(Debug, Clone)]
pub struct Selection {
    /// The device, or `None` for the CPU.
    pub context: Option<Arc<GpuContext>>,
    /// One sentence on what was chosen and why.
    pub reason: String,
}

/// Resolves `choice` against this machine's adapters (see the module doc for the rules).
pub fn select(choice: DeviceChoice) -> Result<Selection> {
    match choice {
        DeviceChoice::Cpu => Ok(Selection {
            context: None,
            reason: "cpu was asked for".to_string(),
        }),
        DeviceChoice::Auto => {
            let adapters = probe_adapters();
            let Some(gpu) = adapters.iter().find(|a| a.class == AdapterClass::Gpu) else {
                return Ok(Selection {
                    context: None,
                    reason: auto_cpu_reason(&adapters),
                });
            };
            Ok(match open(gpu) {
                Ok(ctx) => Selection {
                    reason: format!("auto: found GPU adapter {}", ctx.adapter),
                    context: Some(ctx),
                },
                Err(e) => Selection {
                    context: None,
                    reason: format!(
                        "auto: GPU adapter {} did not open ({e}); using the CPU",
                        describe(gpu)
                    ),
                },
            })
        }
        DeviceChoice::Wgpu => {
            let adapters = probe_adapters();
            let pick = adapters
                .iter()
                .find(|a| a.class == AdapterClass::Gpu)
                .or_else(|| adapters.iter().find(|a| a.class == AdapterClass::Software))
                .ok_or_else(|| Error::NoWgpuAdapter {
                    reason: "no adapter on Vulkan, Metal, DX12 or GL".to_string(),
                })?;
            let ctx = open(pick)?;
            let reason = crate::nn::device::wgpu_reason(&ctx.adapter, ctx.software);
            Ok(Selection {
                context: Some(ctx),
                reason,
            })
        }
    }
}

fn describe(a: &AdapterReport) -> String {
    format!(
        "{} ({:?}, {:?}, driver {})",
        a.name, a.device_type, a.api, a.driver
    )
}

/// Opens (once per process and adapter; later calls share it) a device on `report`'s adapter.
pub fn open(report: &AdapterReport) -> Result<Arc<GpuContext>> {
    type Opened = Vec<((wgpu::Backend, String, usize), Arc<GpuContext>)>;
    static OPENED: OnceLock<Mutex<Opened>> = OnceLock::new();
    let key = (
        report.api,
        format!("{:?}", report.device_type),
        report.kind_index,
    );
    let mut opened = OPENED
        .get_or_init(|| Mutex::new(Vec::new()))
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some((_, ctx)) = opened.iter().find(|(k, _)| *k == key) {
        return Ok(ctx.clone());
    }
    let ctx = Arc::new(open_uncached(report)?);
    opened.push((key, ctx.clone()));
    Ok(ctx)
}

fn open_uncached(report: &AdapterReport) -> Result<GpuContext> {
    let backends = wgpu::Backends::from(report.api);
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    });
    // The probe numbers adapters per device type on one API; find the same one again.
    let adapter = pollster::block_on(instance.enumerate_adapters(backends))
        .into_iter()
        .filter(|a| a.get_info().device_type == report.device_type)
        .nth(report.kind_index)
        .ok_or_else(|| Error::NoWgpuAdapter {
            reason: format!("{} disappeared between probe and open", describe(report)),
        })?;
    let have = adapter.limits();
    let limits = wgpu::Limits {
        max_storage_buffer_binding_size: have.max_storage_buffer_binding_size,
        max_buffer_size: have.max_buffer_size,
        ..wgpu::Limits::downlevel_defaults()
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("subgoal kernels"),
        required_features: wgpu::Features::empty(),
        required_limits: limits.clone(),
        ..Default::default()
    }))
    .map_err(|e| Error::NoWgpuAdapter {
        reason: format!("{} was found but did not open: {e}", describe(report)),
    })?;
    Ok(GpuContext {
        device,
        queue,
        adapter: describe(report),
        software: report.class == AdapterClass::Software,
        limits,
        _instance: instance,
    })
}
