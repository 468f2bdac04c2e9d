//! The one place that owns the wgpu instance, adapter, device, queue and the pipeline cache.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use crate::error::{Error, Result};

/// Which wgpu backend to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendChoice {
    Auto,
    Vulkan,
    Gl,
    Metal,
    Dx12,
}

impl std::str::FromStr for BackendChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "vulkan" => Ok(Self::Vulkan),
            "gl" | "gles" | "opengl" => Ok(Self::Gl),
            "metal" => Ok(Self::Metal),
            "dx12" => Ok(Self::Dx12),
            other => Err(Error::BadInput {
                what: "backend".into(),
                message: format!("unknown backend `{other}` (use auto, vulkan, gl, metal or dx12)"),
            }),
        }
    }
}

impl BackendChoice {
    fn backends(self) -> wgpu::Backends {
        match self {
            Self::Auto => wgpu::Backends::all(),
            Self::Vulkan => wgpu::Backends::VULKAN,
            Self::Gl => wgpu::Backends::GL,
            Self::Metal => wgpu::Backends::METAL,
            Self::Dx12 => wgpu::Backends::DX12,
        }
    }
}

/// How the adapter runs: kernels are chosen per kind (a CPU wants register tiles and no
/// barriers, a GPU wants workgroup tiling).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterKind {
    Cpu,
    Gpu,
}

/// The matmul kernel tier: which kernels the GPU family runs, chosen per adapter at load from
/// what it reports (see `docs/kernels.md`, "Kernel tiers"), or forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelTier {
    /// The CPU family: register tiles and the row-vector kernel, no workgroup memory (lavapipe).
    Cpu,
    /// f32 operands: 128x128 workgroup tiles, and a subgroup row-vector kernel for at most 32
    /// rows. Any adapter.
    Gpu,
    /// As `Gpu`, with f16 operands (f32 sums) for f16-stored weights. Needs `SHADER_F16`; f32
    /// weights run the `Gpu` kernels, so f32 accuracy is unchanged.
    GpuF16,
    /// As `GpuF16`, with cooperative (tensor-core) matrices for panel weights
    /// (`Features::EXPERIMENTAL_COOPERATIVE_MATRIX`) in the shape the adapter lists: 16x16x16
    /// with f16 operands and f32 sums (NVIDIA's Vulkan drivers; x and f32 weights are then
    /// rounded to f16 too, so f32 weights get f16 accuracy: [`GpuContext::rounds_f32_weights_to_f16`]),
    /// else 8x8x8 f32. Experimental and unproven (no adapter here has them): only when forced.
    GpuCoop,
}

impl KernelTier {
    /// The name `--kernels` takes and `robouniview info` and the bench JSON show.
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Gpu => "gpu",
            Self::GpuF16 => "gpu-f16",
            Self::GpuCoop => "gpu-coop",
        }
    }

    /// The kernel family of the tier's other kernels (attention, ...).
    pub fn kind(self) -> AdapterKind {
        match self {
            Self::Cpu => AdapterKind::Cpu,
            _ => AdapterKind::Gpu,
        }
    }
}

impl std::str::FromStr for KernelTier {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "cpu" => Ok(Self::Cpu),
            "gpu" => Ok(Self::Gpu),
            "gpu-f16" => Ok(Self::GpuF16),
            "gpu-coop" => Ok(Self::GpuCoop),
            other => Err(Error::BadInput {
                what: "kernel tier".into(),
                message: format!("unknown tier `{other}` (use cpu, gpu, gpu-f16 or gpu-coop)"),
            }),
        }
    }
}

/// Options for [`GpuContext::new`].
#[derive(Debug, Clone, PartialEq)]
pub struct GpuOptions {
    pub backend: BackendChoice,
    /// Case-insensitive substring of the adapter name; `None` takes the best adapter.
    pub adapter_filter: Option<String>,
    /// Force a kernel family instead of choosing by adapter type (testing both on one machine);
    /// its tier is then the best of that family the adapter offers. `kernel_tier` overrides it.
    pub kernel_kind: Option<AdapterKind>,
    /// Force a kernel tier. Tiers whose feature the adapter lacks fall back, kernel by kernel, to
    /// the next tier down (`GpuCoop` to `GpuF16` to `Gpu`).
    pub kernel_tier: Option<KernelTier>,
    /// Where compiled pipelines are kept between processes (see [`PipelineCacheDir`]).
    pub pipeline_cache: PipelineCacheDir,
    /// A device of its own for the policy instead of the process's shared one
    /// ([`GpuContext::shared`]): isolates a device fault, costs a second compile of every kernel.
    pub own_device: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        Self {
            backend: BackendChoice::Auto,
            adapter_filter: None,
            kernel_kind: None,
            kernel_tier: None,
            pipeline_cache: PipelineCacheDir::Default,
            own_device: false,
        }
    }
}

/// The folder of the on-disk pipeline cache (wgpu's `PIPELINE_CACHE`, where the adapter offers
/// it): one file per adapter, driver and kernel-source set, `pipelines-<hash>.bin`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum PipelineCacheDir {
    /// `$ROBOUNIVIEW_CACHE_DIR` when set (`off` or empty: no cache), else the per-user cache
    /// folder: `$XDG_CACHE_HOME/robouniview`, `~/.cache/robouniview` (Linux),
    /// `~/Library/Caches/robouniview` (macOS), `%LOCALAPPDATA%\robouniview` (Windows).
    #[default]
    Default,
    /// This folder (created when missing).
    At(std::path::PathBuf),
    /// No cache on disk.
    Off,
}

impl PipelineCacheDir {
    /// The folder this choice names, or `None` for no cache.
    pub fn resolve(&self) -> Option<std::path::PathBuf> {
        use std::path::PathBuf;
        match self {
            Self::Off => None,
            Self::At(p) => Some(p.clone()),
            Self::Default => {
                if let Some(v) = std::env::var_os("ROBOUNIVIEW_CACHE_DIR") {
                    return if v.is_empty() || v == "off" || v == "0" { None } else { Some(PathBuf::from(v)) };
                }
                let home = std::env::var_os("HOME").filter(|h| !h.is_empty()).map(PathBuf::from);
                let base = if cfg!(target_os = "windows") {
                    std::env::var_os("LOCALAPPDATA").map(PathBuf::from)
                } else if cfg!(target_os = "macos") {
                    home.map(|h| h.join("Library/Caches"))
                } else {
                    std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()).map(PathBuf::from).or(home.map(|h| h.join(".cache")))
                };
                base.map(|b| b.join("robouniview"))
            }
        }
    }
}

/// The tier for an adapter: forced, or the family's best the adapter offers (`GpuCoop` only
/// when forced).
fn choose_tier(opts: &GpuOptions, device_type: wgpu::DeviceType, features: wgpu::Features) -> KernelTier {
    if let Some(t) = opts.kernel_tier {
        return t;
    }
    let kind = opts.kernel_kind.unwrap_or(if device_type == wgpu::DeviceType::Cpu { AdapterKind::Cpu } else { AdapterKind::Gpu });
    match kind {
        AdapterKind::Cpu => KernelTier::Cpu,
        AdapterKind::Gpu if features.contains(wgpu::Features::SHADER_F16) => KernelTier::GpuF16,
        AdapterKind::Gpu => KernelTier::Gpu,
    }
}

/// Device, queue and everything built once per model.
pub struct GpuContext {
    pub(crate) adapter: wgpu::Adapter,
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub kind: AdapterKind,
    /// The matmul kernel tier (see [`KernelTier`]); `kind` is its family.
    pub tier: KernelTier,
    /// The cooperative matrix configurations the adapter reports (empty without them).
    pub cooperative_matrices: Vec<wgpu::CooperativeMatrixProperties>,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    /// Compiled pipelines by (name, constants); a slot is filled once, by the first thread that
    /// asks, while the others wait for it (no kernel compiles twice).
    pipelines: Mutex<HashMap<String, PipelineSlot>>,
    /// Shader modules by kernel variant name, shared by that variant's pipelines (each set of
    /// override constants): naga parses a variant's WGSL once. The 12-query CPU attention text's
    /// 12,346 lines take 0.8 s to parse, and the paper model builds its two texts with ten
    /// constant sets.
    modules: Mutex<HashMap<String, ModuleSlot>>,
    stats: Mutex<PipelineStats>,
    disk_cache: Option<DiskCache>,
    buffers_created: AtomicU64,
    bytes_allocated: AtomicU64,
    texture_bytes: AtomicU64,
    lost: Arc<Mutex<Option<String>>>,
    dummy: wgpu::Buffer,
    staged: AtomicU64,
    /// The queue flush before the last one ([`Self::note_upload`]).
    last_flush: Mutex<Option<wgpu::SubmissionIndex>>,
    /// Staging buffers of texture uploads, in the order their copies were submitted, each mapped
    /// again (or being mapped) for the next upload ([`Self::upload_texture_with`]).
    staging: Mutex<std::collections::VecDeque<Staging>>,
    /// See [`Self::matmul_x_texture`].
    x_texture: Mutex<Option<(wgpu::Texture, wgpu::TextureView)>>,
}

/// The context's pipeline cache, from its file where that is whole and of this adapter, driver
/// and kernel set; empty otherwise (a warning says why, and the next save replaces the file).
fn open_disk_cache(
    device: &wgpu::Device,
    info: &wgpu::AdapterInfo,
    tier: KernelTier,
    dir: &std::path::Path,
    stats: &mut PipelineStats,
) -> DiskCache {
    let path = dir.join(cache_file_name(info, tier));
    let bytes = match std::fs::read(&path) {
        Ok(b) => Some(b),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => {
            log::warn!("pipeline cache {}: not read ({e}); compiling from scratch", path.display());
            None
        }
    };
    let data = bytes.as_deref().and_then(|b| match parse_cache_file(b) {
        Ok(d) => Some(d),
        Err(why) => {
            log::warn!("pipeline cache {}: ignored, {why}; it will be rebuilt", path.display());
            None
        }
    });
    stats.cache_bytes_read = data.map_or(0, <[u8]>::len);
    stats.cache_hit = data.is_some();
    // SAFETY: wgpu requires the data to come from `PipelineCache::get_data` of a compatible
    // adapter. The file name keys adapter, driver and kernel sources; the checksum rejects a
    // damaged file; `fallback: true` makes wgpu (which checks its own header: adapter, driver
    // version, length) and the driver start empty on data they do not accept.
    let cache = unsafe {
        device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor { label: Some("robouniview pipelines"), data, fallback: true })
    };
    let written = data.map_or(0, fnv64);
    DiskCache { cache, path, written: Mutex::new(written) }
}

/// Queued uploads are flushed past this many bytes, so loading a multi-GB model does not hold
/// a second copy of it in wgpu's staging memory.
const FLUSH_BYTES: u64 = 256 << 20;

/// Rank adapters for `auto`: discrete GPU, integrated GPU, others, then the CPU adapter.
fn rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

pub fn describe_adapter(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?}, driver {} {})", info.name, info.backend, info.device_type, info.driver, info.driver_info)
}

/// A new instance with these backends, no display.
fn make_instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    wgpu::Instance::new(desc)
}

/// The backends `auto` tries first: GL (EGL) is initialised only when none of these has an
/// adapter, so no EGL context is created beside an application's own (a simulator's renderer).
const NATIVE_BACKENDS: wgpu::Backends = wgpu::Backends::VULKAN.union(wgpu::Backends::METAL).union(wgpu::Backends::DX12);

/// All adapters the backend choice sees, best first, with the instance that owns them. For
/// `auto`: Vulkan, Metal and DX12 adapters; GL ones only when there are none.
pub fn list_adapters(backend: BackendChoice) -> Vec<wgpu::Adapter> {
    adapters_for(backend).1
}

fn adapters_for(backend: BackendChoice) -> (wgpu::Instance, Vec<wgpu::Adapter>) {
    let enumerate = |backends: wgpu::Backends| {
        let instance = make_instance(backends);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        (instance, adapters)
    };
    let (instance, mut adapters) = match backend {
        BackendChoice::Auto => {
            let (instance, adapters) = enumerate(NATIVE_BACKENDS);
            if adapters.is_empty() {
                log::info!("no Vulkan, Metal or DX12 adapter: trying OpenGL");
                enumerate(wgpu::Backends::GL)
            } else {
                (instance, adapters)
            }
        }
        b => enumerate(b.backends()),
    };
    adapters.sort_by_key(|a| {
        let i = a.get_info();
        // Vulkan first among equal device types: it is the backend the kernels are tuned on.
        (rank(i.device_type), if i.backend == wgpu::Backend::Vulkan { 0 } else { 1 })
    });
    (instance, adapters)
}

/// Why `auto` would or would not take an adapter, for `robouniview info`.
pub fn adapter_note(info: &wgpu::AdapterInfo) -> Option<String> {
    if is_cpu_gl(info) {
        Some(CPU_GL_WARNING.to_string())
    } else {
        None
    }
}

/// A CPU OpenGL adapter (Mesa llvmpipe through EGL): what a machine without a Vulkan driver gets.
fn is_cpu_gl(info: &wgpu::AdapterInfo) -> bool {
    info.backend == wgpu::Backend::Gl && (info.device_type == wgpu::DeviceType::Cpu || info.name.to_lowercase().contains("llvmpipe"))
}

const CPU_GL_WARNING: &str = "the adapter is a CPU OpenGL one (llvmpipe through EGL), about 20x slower than the Vulkan \
     software adapter: install a Vulkan driver (Debian/Ubuntu: apt-get install mesa-vulkan-drivers libvulkan1)";

/// Every context [`GpuContext::shared`] handed out, by options.
static SHARED: Mutex<Vec<(GpuOptions, Arc<GpuContext>)>> = Mutex::new(Vec::new());

/// One pipeline of the cache: filled once, with the pipeline or the compile error.
type PipelineSlot = Arc<OnceLock<std::result::Result<wgpu::ComputePipeline, String>>>;
type ModuleSlot = Arc<OnceLock<wgpu::ShaderModule>>;

/// A kept staging buffer: its copy's submission, and whether it is mapped again.
struct Staging {
    buffer: wgpu::Buffer,
    mapped: Arc<AtomicU64>,
    submission: wgpu::SubmissionIndex,
}
const STAGING_PENDING: u64 = 0;
const STAGING_MAPPED: u64 = 1;
const STAGING_FAILED: u64 = 2;

/// Compilation counts of one context (see [`GpuContext::pipeline_stats`]).
#[derive(Debug, Clone, Default)]
pub struct PipelineStats {
    /// Pipelines compiled (each distinct kernel variant and constants once).
    pub compiled: usize,
    /// Their compile time in all, ms (threads compiling side by side each count their own).
    pub compile_ms: f64,
    /// The slowest compiles: (kernel and constants, ms), slowest first, at most 5.
    pub slowest: Vec<(String, f64)>,
    /// Pipeline cache data read from disk at the start (bytes; 0 without one).
    pub cache_bytes_read: usize,
    /// Whether the cache file existed and was taken (false: missing, stale or damaged).
    pub cache_hit: bool,
}

/// The on-disk pipeline cache of one context.
struct DiskCache {
    cache: wgpu::PipelineCache,
    path: std::path::PathBuf,
    /// The checksum of what is on disk, to skip writing unchanged data.
    written: Mutex<u64>,
}

/// File layout: magic, then the data's length and checksum (u64 little-endian each), then the data.
const CACHE_MAGIC: &[u8; 8] = b"RUVPCv1\0";

/// FNV-1a, 64 bits: the cache file's checksum and the key's hash (not cryptographic: a damaged
/// file, not an attacker, is what it guards against; a foreign file is refused by its name's key
/// and by the driver's own header check).
fn fnv64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// The data of a cache file, or why it is not used.
fn parse_cache_file(bytes: &[u8]) -> std::result::Result<&[u8], String> {
    if bytes.len() < 24 || &bytes[..8] != CACHE_MAGIC {
        return Err("not a robouniview pipeline cache file".into());
    }
    let len = u64::from_le_bytes(bytes[8..16].try_into().unwrap_or_default());
    let sum = u64::from_le_bytes(bytes[16..24].try_into().unwrap_or_default());
    let data = &bytes[24..];
    if data.len() as u64 != len {
        return Err(format!("truncated ({} bytes of data, the header says {len})", data.len()));
    }
    if fnv64(data) != sum {
        return Err("checksum mismatch (damaged)".into());
    }
    Ok(data)
}

/// The cache file's name for this adapter, driver and kernel sources.
fn cache_file_name(info: &wgpu::AdapterInfo, tier: KernelTier) -> String {
    let mut key = format!(
        "{}|{:?}|{}|{}|{}|{}|{}|{}|wgpu 30|",
        env!("CARGO_PKG_VERSION"),
        info.backend,
        info.vendor,
        info.device,
        info.name,
        info.driver,
        info.driver_info,
        tier.name()
    );
    for k in super::kernels::ALL {
        key.push_str(k.name);
        key.push_str(&format!("{:016x}", fnv64(k.source.as_bytes())));
    }
    format!("pipelines-{:016x}.bin", fnv64(key.as_bytes()))
}

impl GpuContext {
    /// The process's context for these options, created on first use: policies loaded with the
    /// same options share one device and every kernel compiled for any of them. A context whose
    /// device was lost is replaced.
    pub fn shared(opts: &GpuOptions) -> Result<Arc<Self>> {
        let mut shared = SHARED.lock().map_err(|_| Error::Gpu("shared contexts poisoned".into()))?;
        shared.retain(|(_, c)| c.check_lost().is_ok());
        if let Some((_, c)) = shared.iter().find(|(o, _)| o == opts) {
            return Ok(c.clone());
        }
        let ctx = Arc::new(Self::new(opts)?);
        shared.push((opts.clone(), ctx.clone()));
        Ok(ctx)
    }

    /// A context of its own (see [`Self::shared`] for the one most callers want).
    pub fn new(opts: &GpuOptions) -> Result<Self> {
        let (_instance, adapters) = adapters_for(opts.backend);
        let found: Vec<String> = adapters.iter().map(|a| describe_adapter(&a.get_info())).collect();
        let chosen = adapters.into_iter().find(|a| match &opts.adapter_filter {
            Some(f) => a.get_info().name.to_lowercase().contains(&f.to_lowercase()),
            None => true,
        });
        let adapter = chosen.ok_or_else(|| Error::NoAdapter {
            request: format!(
                "backend {:?}{}",
                opts.backend,
                opts.adapter_filter.as_ref().map(|f| format!(", name containing `{f}`")).unwrap_or_default()
            ),
            found,
        })?;
        let info = adapter.get_info();
        if is_cpu_gl(&info) {
            log::warn!("{CPU_GL_WARNING}");
        }
        let offered = adapter.features();
        let tier = choose_tier(opts, info.device_type, offered);
        let kind = tier.kind();

        // Ask for what the model wants; everything optional is taken only when offered. The
        // experimental cooperative matrices only for the tier that uses them.
        let mut wanted = wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
            | wgpu::Features::SHADER_F16
            | wgpu::Features::SUBGROUP
            | wgpu::Features::SHADER_INT64
            | wgpu::Features::PIPELINE_CACHE;
        let cooperative_matrices = adapter.cooperative_matrix_properties();
        if tier == KernelTier::GpuCoop {
            wanted |= wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
        }
        let features = offered & wanted;
        let experimental = if features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
            // SAFETY: only the cooperative matrix feature is experimental here, only requested for
            // the `GpuCoop` tier (forced, never the default), and its kernel is documented as
            // unproven; wgpu asks callers to acknowledge that such features may have bugs.
            unsafe { wgpu::ExperimentalFeatures::enabled() }
        } else {
            wgpu::ExperimentalFeatures::disabled()
        };
        let adapter_limits = adapter.limits();
        // The model binds single weights up to 128 MiB and needs 8 storage buffers per kernel.
        let mut desired = wgpu::Limits::downlevel_defaults();
        desired.max_storage_buffer_binding_size = adapter_limits.max_storage_buffer_binding_size;
        desired.max_buffer_size = adapter_limits.max_buffer_size;
        desired.max_storage_buffers_per_shader_stage =
            adapter_limits.max_storage_buffers_per_shader_stage.min(16).max(desired.max_storage_buffers_per_shader_stage);
        desired.max_compute_workgroup_storage_size = adapter_limits.max_compute_workgroup_storage_size;
        desired.max_compute_invocations_per_workgroup = adapter_limits.max_compute_invocations_per_workgroup;
        desired.max_compute_workgroup_size_x = adapter_limits.max_compute_workgroup_size_x;
        desired.max_compute_workgroup_size_y = adapter_limits.max_compute_workgroup_size_y;
        desired.max_compute_workgroups_per_dimension = adapter_limits.max_compute_workgroups_per_dimension;
        let request = |limits: wgpu::Limits| {
            pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                label: Some("robouniview"),
                required_features: features,
                required_limits: limits,
                experimental_features: experimental,
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            }))
        };
        // Fall back to the adapter's own limits when the raised request is refused.
        let (device, queue, limits) = match request(desired.clone()) {
            Ok((d, q)) => (d, q, desired),
            Err(_) => {
                let (d, q) = request(adapter_limits.clone()).map_err(|e| Error::Device(e.to_string()))?;
                (d, q, adapter_limits)
            }
        };
        let lost = Arc::new(Mutex::new(None));
        let lost2 = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if let Ok(mut l) = lost2.lock() {
                *l = Some(format!("{reason:?}: {msg}"));
            }
        });
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            log::error!("uncaptured GPU error: {e}");
        }));
        // Bound where a kernel's optional input (bias, mask) is absent.
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dummy"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let mut stats = PipelineStats::default();
        let disk_cache = if features.contains(wgpu::Features::PIPELINE_CACHE) {
            opts.pipeline_cache.resolve().map(|dir| open_disk_cache(&device, &info, tier, &dir, &mut stats))
        } else {
            None
        };
        Ok(Self {
            staged: AtomicU64::new(0),
            last_flush: Mutex::new(None),
            staging: Mutex::new(std::collections::VecDeque::new()),
            x_texture: Mutex::new(None),
            dummy,
            adapter,
            device,
            queue,
            info,
            kind,
            tier,
            cooperative_matrices,
            features,
            limits,
            pipelines: Mutex::new(HashMap::new()),
            modules: Mutex::new(HashMap::new()),
            stats: Mutex::new(stats),
            disk_cache,
            buffers_created: AtomicU64::new(0),
            bytes_allocated: AtomicU64::new(0),
            texture_bytes: AtomicU64::new(0),
            lost,
        })
    }

    /// The rgba32float texture, `width` texels a row and at least `height` rows, that the CPU tile
    /// kernels read x from (`MatmulVariant::CpuTilesXTexture`). One texture serves every product
    /// of every plan: each copies its x in just before its dispatch, and the queue runs them in
    /// order. A product that needs more rows replaces it with a taller one (plans recorded
    /// before keep the old one, which their copies and bind groups hold).
    pub(crate) fn matmul_x_texture(&self, width: u32, height: u32) -> Result<(wgpu::Texture, wgpu::TextureView)> {
        let mut slot = self.x_texture.lock().map_err(|_| Error::Gpu("x texture poisoned".into()))?;
        if let Some((t, v)) = slot.as_ref() {
            if t.width() == width && t.height() >= height {
                return Ok((t.clone(), v.clone()));
            }
        }
        let texture = self.create_texture("matmul x", width, height.max(1), wgpu::TextureFormat::Rgba32Float)?;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        *slot = Some((texture.clone(), view.clone()));
        Ok((texture, view))
    }

    /// Every texture goes through here, as buffers go through [`Self::create_buffer`]: a 2-D
    /// `width` x `height` texture of `format` that kernels read as a storage texture and copies
    /// fill; checked against the adapter's size limit, counted, allocation errors captured.
    ///
    /// The texture may have more rows than asked for: a height that is a power of two (1, 2, 4,
    /// ...) gets one or two more. lavapipe compiles a pipeline again for each combination of
    /// "is this bound texture's height a power of two" it meets (part of its shader variant key),
    /// so a kernel that read one small weight (1 row, a power of two) and one of 3 rows was two
    /// compiles, the second in the first step. With no height a power of two, each kernel is one.
    pub fn create_texture(&self, label: &str, width: u32, height: u32, format: wgpu::TextureFormat) -> Result<wgpu::Texture> {
        let max = self.limits.max_texture_dimension_2d;
        let height = match height {
            0..=2 => 3,
            h if h.is_power_of_two() => h + 1,
            h => h,
        }
        .min(max.max(height));
        if width > max || height > max {
            return Err(Error::TooLarge {
                what: format!("texture `{label}`"),
                message: format!("{width} x {height} texels, the adapter allows {max} a side"),
            });
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let texture = self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::OutOfMemory(format!("texture `{label}` ({width} x {height} texels): {e}")));
        }
        let bytes = format.block_copy_size(None).unwrap_or(16);
        self.count_texture_bytes(u64::from(width) * u64::from(height) * u64::from(bytes));
        Ok(texture)
    }

    /// A 16-byte storage buffer to bind where an optional input is absent.
    pub fn dummy(&self) -> &wgpu::Buffer {
        &self.dummy
    }

    pub fn describe(&self) -> String {
        describe_adapter(&self.info)
    }

    /// The kernel tier's name (`cpu`, `gpu`, `gpu-f16`, `gpu-coop`), for reports and the bench
    /// JSON; a forced tier whose feature the adapter lacks says so (`gpu-f16 (no SHADER_F16:
    /// f16 weights run the gpu kernels)`), and `gpu-coop` names its cooperative-matrix shape.
    pub fn describe_kernels(&self) -> String {
        let t = self.tier.name();
        match self.tier {
            KernelTier::GpuCoop if self.has_cooperative_f16_16x16() => {
                format!("{t} (16x16x16 f16 cooperative matrices, f32 sums: x and f32 weights rounded to f16)")
            }
            KernelTier::GpuCoop if self.has_cooperative_f32_8x8() => format!("{t} (8x8x8 f32 cooperative matrices)"),
            KernelTier::GpuF16 | KernelTier::GpuCoop if !self.features.contains(wgpu::Features::SHADER_F16) => {
                format!("{t} (no SHADER_F16: f16 weights run the gpu kernels)")
            }
            KernelTier::GpuCoop => {
                format!("{t} (no 16x16x16 f16 or 8x8x8 f32 cooperative matrices: the gpu-f16 kernels run)")
            }
            _ => t.to_string(),
        }
    }

    /// Whether the device has 8x8x8 f32 cooperative matrices (what `matmul_gpu_coop` uses).
    pub fn has_cooperative_f32_8x8(&self) -> bool {
        self.has_cooperative(8, wgpu::CooperativeScalarType::F32, wgpu::CooperativeScalarType::F32)
    }

    /// Whether the device has 16x16x16 cooperative matrices with f16 operands and f32 sums, and
    /// f16 shader arithmetic (what `matmul_gpu_coop16` uses).
    pub fn has_cooperative_f16_16x16(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_F16)
            && self.has_cooperative(16, wgpu::CooperativeScalarType::F16, wgpu::CooperativeScalarType::F32)
    }

    /// Whether the matmuls of this context round x and f32 weights to f16 operands: the
    /// `gpu-coop` tier where the adapter lists 16x16x16 f16 matrices. Its float outputs then
    /// agree with the f32 reference to `policy::F16_REL_TOL`, as f16 weights do.
    pub fn rounds_f32_weights_to_f16(&self) -> bool {
        self.tier == KernelTier::GpuCoop && self.has_cooperative_f16_16x16()
    }

    /// Whether the device has `size`^3 cooperative matrices of these types (subgroup scope, the
    /// only one wgpu lists).
    fn has_cooperative(&self, size: u32, ab: wgpu::CooperativeScalarType, cr: wgpu::CooperativeScalarType) -> bool {
        self.features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
            && self
                .cooperative_matrices
                .iter()
                .any(|c| (c.m_size, c.n_size, c.k_size) == (size, size, size) && c.ab_type == ab && c.cr_type == cr)
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Error out if the device was lost since the last check.
    pub fn check_lost(&self) -> Result<()> {
        match self.lost.lock().ok().and_then(|l| l.clone()) {
            Some(m) => Err(Error::DeviceLost(m)),
            None => Ok(()),
        }
    }

    /// Account for `bytes` queued by `write_buffer`; flush the queue past [`FLUSH_BYTES`], and
    /// wait for the flush before (so the host prepares the next uploads while the queue copies
    /// the last ones, with at most twice `FLUSH_BYTES` in flight).
    pub(crate) fn note_upload(&self, bytes: u64) -> Result<()> {
        if self.staged.fetch_add(bytes, Ordering::Relaxed) + bytes >= FLUSH_BYTES {
            self.staged.store(0, Ordering::Relaxed);
            let idx = self.queue.submit(std::iter::empty());
            let before = self.last_flush.lock().map_err(|_| Error::Gpu("upload state poisoned".into()))?.replace(idx);
            if let Some(before) = before {
                self.wait(Some(before))?;
            }
        }
        Ok(())
    }

    /// Fill `bytes` of staging memory with `fill` and copy them into `texture` (`rows` rows of
    /// `bytes_per_row` from its origin). The staging buffers are kept and mapped again after
    /// their copy, so a model's upload reuses a few of them: a paper-size load no longer pages
    /// in (and has the kernel zero) 10 GB of fresh staging memory besides the textures' own.
    /// [`Self::release_staging`] drops them.
    pub(crate) fn upload_texture_with(
        &self,
        label: &str,
        texture: &wgpu::Texture,
        bytes_per_row: u32,
        rows: u32,
        fill: impl FnOnce(wgpu::WriteOnly<[u8]>),
    ) -> Result<()> {
        let bytes = u64::from(bytes_per_row) * u64::from(rows);
        let buffer = self.take_staging(label, bytes)?;
        {
            let mut view = buffer.slice(..bytes).get_mapped_range_mut().map_err(|e| Error::Gpu(format!("staging for `{label}`: {e}")))?;
            fill(view.slice(..));
        }
        buffer.unmap();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("texture upload") });
        let layout = wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(bytes_per_row), rows_per_image: Some(rows) };
        let size = wgpu::Extent3d { width: texture.width(), height: rows, depth_or_array_layers: 1 };
        enc.copy_buffer_to_texture(wgpu::TexelCopyBufferInfo { buffer: &buffer, layout }, texture.as_image_copy(), size);
        let submission = self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("uploading `{label}`: {e}")));
        }
        let mapped = Arc::new(AtomicU64::new(STAGING_PENDING));
        let flag = mapped.clone();
        buffer.slice(..).map_async(wgpu::MapMode::Write, move |r| {
            flag.store(if r.is_ok() { STAGING_MAPPED } else { STAGING_FAILED }, Ordering::Release)
        });
        let mut pool = self.staging.lock().map_err(|_| Error::Gpu("staging pool poisoned".into()))?;
        pool.push_back(Staging { buffer, mapped, submission });
        // Two buffers let the host fill one while the queue copies the other; a third, larger
        // one takes over from the smallest.
        if pool.len() > 2 {
            if let Some(i) = (0..pool.len()).min_by_key(|&i| pool[i].buffer.size()) {
                pool.remove(i);
            }
        }
        Ok(())
    }

    /// A mapped staging buffer of at least `bytes`: the oldest kept one that is large enough, once
    /// its copy is done and it is mapped again, else a new one (a power of two of at least 1 MiB,
    /// where the adapter's buffer limit allows).
    fn take_staging(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let kept = {
            let mut pool = self.staging.lock().map_err(|_| Error::Gpu("staging pool poisoned".into()))?;
            let i = pool.iter().position(|s| s.buffer.size() >= bytes);
            i.and_then(|i| pool.remove(i))
        };
        if let Some(s) = kept {
            self.wait(Some(s.submission))?;
            if s.mapped.load(Ordering::Acquire) == STAGING_PENDING {
                // The map callback runs in a poll after the copy is done.
                self.wait(None)?;
            }
            if s.mapped.load(Ordering::Acquire) == STAGING_MAPPED {
                return Ok(s.buffer);
            }
        }
        let usage = wgpu::BufferUsages::MAP_WRITE | wgpu::BufferUsages::COPY_SRC;
        let room = bytes.next_power_of_two().max(1 << 20).min(self.limits.max_buffer_size).max(bytes);
        let size = self.check_buffer_size(label, room, usage)?;
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor { label: Some("staging"), size, usage, mapped_at_creation: true });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::OutOfMemory(format!("staging for `{label}` ({size} bytes): {e}")));
        }
        Ok(buffer)
    }

    /// Drop the kept staging buffers (after a load).
    pub(crate) fn release_staging(&self) {
        if let Ok(mut pool) = self.staging.lock() {
            pool.clear();
        }
    }

    /// Number of GPU buffers this context has created (for leak checks).
    pub fn buffers_created(&self) -> u64 {
        self.buffers_created.load(Ordering::Relaxed)
    }

    pub fn bytes_allocated(&self) -> u64 {
        self.bytes_allocated.load(Ordering::Relaxed)
    }

    /// Bytes of the textures this context has created (matmul weights stored as textures); not
    /// part of [`Self::bytes_allocated`], which counts buffers.
    pub fn texture_bytes(&self) -> u64 {
        self.texture_bytes.load(Ordering::Relaxed)
    }

    fn count_texture_bytes(&self, bytes: u64) {
        self.texture_bytes.fetch_add(bytes, Ordering::Relaxed);
    }

    /// Every buffer goes through here: counted, size-checked, allocation errors captured.
    pub fn create_buffer(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> Result<wgpu::Buffer> {
        let size = self.check_buffer_size(label, size, usage)?;
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::OutOfMemory(format!("buffer `{label}` ({size} bytes): {e}")));
        }
        self.buffers_created.fetch_add(1, Ordering::Relaxed);
        self.bytes_allocated.fetch_add(size, Ordering::Relaxed);
        Ok(buffer)
    }

    /// The size a buffer of `size` bytes gets (at least 4, a multiple of 4, of 32 for storage
    /// buffers), or an error naming
    /// it when it passes the adapter's limits: `max_buffer_size`, and for storage buffers (every
    /// one is bound whole) `max_storage_buffer_binding_size` and the 2^32 - 1 elements a kernel's u32
    /// index reaches (so every element count and offset of a storage buffer fits a u32). Checked before the buffer exists, so the request never reaches the driver.
    pub fn check_buffer_size(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> Result<u64> {
        let too_large = |message: String| Error::TooLarge { what: format!("buffer `{label}`"), message };
        // Storage buffers end on a 32-byte boundary: the CPU matmul kernels read x and w as
        // 32-byte elements, so with this every view of a tensor suits them (`cpu_kernels_fit`),
        // and a weight held only as a texture never meets an x it cannot multiply.
        let align = if usage.contains(wgpu::BufferUsages::STORAGE) { 32 } else { 4 };
        let size = size.max(4).checked_next_multiple_of(align).ok_or_else(|| too_large(format!("{size} bytes overflow")))?;
        if size > self.limits.max_buffer_size {
            return Err(too_large(format!("it needs {size} bytes, the adapter allows {} per buffer", self.limits.max_buffer_size)));
        }
        if usage.contains(wgpu::BufferUsages::STORAGE) {
            let bind = self.limits.max_storage_buffer_binding_size.min(u64::from(u32::MAX) * 4);
            if size > bind {
                return Err(too_large(format!("it needs {size} bytes, the adapter binds at most {bind} bytes per storage buffer")));
            }
        }
        Ok(size)
    }

    /// A compute pipeline for `source` (a WGSL file's text) with override constants, built once and
    /// cached by (name, constants). Threads asking for the same pipeline at once wait for one
    /// compile.
    pub fn pipeline(&self, name: &str, source: &str, constants: &[(&str, f64)]) -> Result<wgpu::ComputePipeline> {
        let mut key = name.to_string();
        for (k, v) in constants {
            key.push_str(&format!(";{k}={v}"));
        }
        let slot = {
            let mut map = self.pipelines.lock().map_err(|_| Error::Gpu("pipeline cache poisoned".into()))?;
            map.entry(key.clone()).or_default().clone()
        };
        let built = slot.get_or_init(|| self.compile(&key, name, source, constants));
        built.clone().map_err(Error::Gpu)
    }

    fn compile(
        &self,
        key: &str,
        name: &str,
        source: &str,
        constants: &[(&str, f64)],
    ) -> std::result::Result<wgpu::ComputePipeline, String> {
        let started = Instant::now();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let slot = {
            let mut map = self.modules.lock().map_err(|_| "shader module cache poisoned".to_string())?;
            map.entry(name.to_string()).or_default().clone()
        };
        let module = slot.get_or_init(|| {
            self.device
                .create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(name), source: wgpu::ShaderSource::Wgsl(source.into()) })
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key),
            layout: None,
            module,
            entry_point: Some("main"),
            compilation_options: wgpu::PipelineCompilationOptions { constants, zero_initialize_workgroup_memory: false },
            cache: self.disk_cache.as_ref().map(|c| &c.cache),
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(format!("kernel `{key}` failed to compile: {e}"));
        }
        let ms = started.elapsed().as_secs_f64() * 1e3;
        log::debug!("pipeline {key}: {ms:.0} ms");
        if let Ok(mut st) = self.stats.lock() {
            st.compiled += 1;
            st.compile_ms += ms;
            st.slowest.push((key.to_string(), ms));
            st.slowest.sort_by(|a, b| b.1.total_cmp(&a.1));
            st.slowest.truncate(5);
        }
        Ok(pipeline)
    }

    /// How many pipelines this context compiled and how long they took.
    pub fn pipeline_stats(&self) -> PipelineStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Write the pipeline cache to its file when it holds something new: atomically (a
    /// temporary file renamed over the old one), so a concurrent reader sees the old file or the
    /// new one, never half of one. A failure is a warning, never an error: the cache only saves
    /// time. Called after a load; safe to call any time.
    pub fn save_pipeline_cache(&self) {
        let Some(dc) = &self.disk_cache else { return };
        let Some(data) = dc.cache.get_data() else { return };
        let sum = fnv64(&data);
        let Ok(mut written) = dc.written.lock() else { return };
        if *written == sum {
            return;
        }
        let write = || -> std::io::Result<()> {
            if let Some(dir) = dc.path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
            let tmp = dc.path.with_extension(format!("tmp.{}.{nanos}", std::process::id()));
            let mut bytes = Vec::with_capacity(data.len() + 24);
            bytes.extend_from_slice(CACHE_MAGIC);
            bytes.extend_from_slice(&(data.len() as u64).to_le_bytes());
            bytes.extend_from_slice(&sum.to_le_bytes());
            bytes.extend_from_slice(&data);
            std::fs::write(&tmp, &bytes)?;
            std::fs::rename(&tmp, &dc.path).inspect_err(|_| {
                let _ = std::fs::remove_file(&tmp);
            })
        };
        match write() {
            Ok(()) => *written = sum,
            Err(e) => log::warn!("pipeline cache {}: not written: {e}", dc.path.display()),
        }
    }

    /// The pipeline cache file, when this context has one.
    pub fn pipeline_cache_path(&self) -> Option<&std::path::Path> {
        self.disk_cache.as_ref().map(|c| c.path.as_path())
    }

    /// Block until all submitted work is done.
    pub fn wait(&self, submission: Option<wgpu::SubmissionIndex>) -> Result<()> {
        let polled = self.device.poll(wgpu::PollType::Wait { submission_index: submission, timeout: None });
        // A lost device also fails the poll: report it as lost, which the caller can act on.
        self.check_lost()?;
        polled.map(|_| ()).map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file_of(data: &[u8]) -> Vec<u8> {
        let mut b = CACHE_MAGIC.to_vec();
        b.extend_from_slice(&(data.len() as u64).to_le_bytes());
        b.extend_from_slice(&fnv64(data).to_le_bytes());
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn a_whole_cache_file_is_read_and_a_damaged_one_refused() {
        let data = b"driver data of some length";
        assert_eq!(parse_cache_file(&file_of(data)).unwrap(), data);
        let whole = file_of(data);
        // Truncated anywhere: in the header, or in the data.
        for cut in [0, 7, 20, whole.len() - 1] {
            assert!(parse_cache_file(&whole[..cut]).is_err(), "cut at {cut}");
        }
        // One flipped bit in the data: the checksum.
        let mut flipped = whole.clone();
        *flipped.last_mut().unwrap() ^= 1;
        assert!(parse_cache_file(&flipped).unwrap_err().contains("checksum"));
        // Another program's file, or a longer one (two writers' bytes run together).
        assert!(parse_cache_file(b"\x89PNG\r\n\x1a\n and more bytes than a header").unwrap_err().contains("not a robouniview"));
        let mut longer = whole.clone();
        longer.extend_from_slice(b"more");
        assert!(parse_cache_file(&longer).unwrap_err().contains("truncated"));
    }

    #[test]
    fn the_cache_file_name_keys_driver_and_kernels() {
        let info = wgpu::AdapterInfo {
            name: "llvmpipe".into(),
            vendor: 0x10005,
            device: 0,
            device_type: wgpu::DeviceType::Cpu,
            driver: "llvmpipe".into(),
            driver_info: "Mesa 22.3.6".into(),
            backend: wgpu::Backend::Vulkan,
            ..wgpu::AdapterInfo::new(wgpu::DeviceType::Cpu, wgpu::Backend::Vulkan)
        };
        let a = cache_file_name(&info, KernelTier::Cpu);
        assert_eq!(a, cache_file_name(&info, KernelTier::Cpu));
        let newer = wgpu::AdapterInfo { driver_info: "Mesa 25.0.7".into(), ..info.clone() };
        assert_ne!(a, cache_file_name(&newer, KernelTier::Cpu));
        assert_ne!(a, cache_file_name(&info, KernelTier::Gpu));
        assert!(a.starts_with("pipelines-") && a.ends_with(".bin"), "{a}");
    }

    #[test]
    fn the_cache_folder_follows_the_environment_and_options() {
        assert_eq!(PipelineCacheDir::Off.resolve(), None);
        assert_eq!(PipelineCacheDir::At("/x/y".into()).resolve(), Some(std::path::PathBuf::from("/x/y")));
    }
}
