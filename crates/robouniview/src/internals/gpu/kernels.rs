//! Kernel sources: one WGSL source per kernel variant, compiled into the binary. `build.rs`
//! expands them from the templates in `shaders/` (one per kernel family, its variants declared
//! with `#variant`; see `docs/kernels.md`); `robouniview kernels --show NAME` prints what a
//! variant compiles, and `tests/it/kernel_sources.rs` fails when an expansion drifts from the
//! golden list `shaders/kernels.golden`.

use super::GpuContext;
use crate::error::Result;

/// One kernel variant's WGSL.
#[derive(Debug)]
pub struct KernelSource {
    /// Its name: the pipeline's label, the name in profiles and in `shaders/kernels.golden`.
    pub name: &'static str,
    /// The template (`shaders/<template>`) and the defines it was expanded with.
    pub template: &'static str,
    pub defines: &'static [&'static str],
    /// The expanded WGSL.
    pub source: &'static str,
}

// `pub const <NAME>: KernelSource` for every variant, and `ALL`.
include!(concat!(env!("OUT_DIR"), "/kernel_sources.rs"));

/// A compiled kernel: its pipeline and the name of its variant (for profiles and errors).
#[derive(Clone, Debug)]
pub struct Kernel {
    pub name: &'static str,
    pub pipeline: wgpu::ComputePipeline,
}

impl GpuContext {
    /// The pipeline of a kernel, built on first use and cached.
    pub fn kernel(&self, k: &KernelSource, constants: &[(&str, f64)]) -> Result<Kernel> {
        Ok(Kernel { name: k.name, pipeline: self.pipeline(k.name, k.source, constants)? })
    }
}
