//! The wgpu device: a headless Vulkan instance, adapter listing and choice.
//!
//! The adapter is chosen by `--adapter` / `SIMGAP_ADAPTER` (an index into `simgap
//! adapters`, or a case-insensitive substring of the adapter name); otherwise wgpu's
//! high-performance default, which is the discrete GPU when there is one and Mesa's
//! lavapipe ("llvmpipe") CPU driver otherwise.

use super::RenderError;
use std::sync::{Arc, Mutex};

/// An opened GPU: the device, its queue, and what the adapter is.
pub struct Gpu {
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Name, driver and type of the adapter in use.
    pub info: wgpu::AdapterInfo,
    /// The first validation or out-of-memory error the device reported since the last
    /// [`Gpu::take_error`] (wgpu's default handler would panic instead).
    errors: Arc<Mutex<Option<String>>>,
}

impl Gpu {
    /// Takes the first error the device reported since the last call, as a
    /// [`RenderError::Gpu`]; `Ok` when there was none. The renderer calls it after each
    /// frame, so a bad command surfaces as an error of that frame instead of a panic.
    pub fn take_error(&self) -> Result<(), RenderError> {
        match self.errors.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(message) => Err(RenderError::Gpu(message)),
            None => Ok(()),
        }
    }
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor { backends: wgpu::Backends::VULKAN, ..wgpu::InstanceDescriptor::new_without_display_handle() })
}

/// Every Vulkan adapter wgpu can see, in a stable order.
pub fn list_adapters() -> Vec<wgpu::AdapterInfo> {
    let instance = instance();
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN)).iter().map(|a| a.get_info()).collect()
}

/// A one-line description of an adapter: name, type, driver.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?}, driver {} {})", info.name, info.device_type, info.backend, info.driver, info.driver_info)
}

/// Opens the adapter `selector` names (index or name substring), or the default one.
pub fn open(selector: Option<&str>) -> Result<Gpu, RenderError> {
    let instance = instance();
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
    if adapters.is_empty() {
        return Err(RenderError::NoAdapter);
    }
    let adapter = match selector.map(str::trim).filter(|s| !s.is_empty()) {
        Some(sel) => {
            let by_index = sel.parse::<usize>().ok().and_then(|i| adapters.get(i));
            let by_name = || adapters.iter().find(|a| a.get_info().name.to_lowercase().contains(&sel.to_lowercase()));
            by_index.or_else(by_name).cloned().ok_or_else(|| {
                let names: Vec<String> = adapters.iter().enumerate().map(|(i, a)| format!("{i}: {}", a.get_info().name)).collect();
                RenderError::AdapterNotFound(sel.to_string(), names.join("; "))
            })?
        }
        None => pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions { power_preference: wgpu::PowerPreference::HighPerformance, force_fallback_adapter: false, compatible_surface: None, apply_limit_buckets: false }))
            .map_err(|_| RenderError::NoAdapter)?,
    };
    let info = adapter.get_info();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("simgap"),
        required_features: wgpu::Features::empty(),
        required_limits: wgpu::Limits::default(),
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .map_err(|e| RenderError::Device(e.to_string()))?;
    let errors = Arc::new(Mutex::new(None));
    let sink = Arc::clone(&errors);
    device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
        sink.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert_with(|| e.to_string());
    }));
    Ok(Gpu { device, queue, info, errors })
}
