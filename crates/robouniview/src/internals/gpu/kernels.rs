//! Kernel sources: one WGSL source per kernel variant, compiled into the binary. `build.rs`
//! expands them from the templates in `shaders/` (one per kernel family, its variants declared
//! with `#variant`; see `docs/kernels.md`); `robouniview kernels --show NAME` prints what a
//! variant compiles, and `tests/it/kernel_sources.rs` fails when an expansion drifts from the
//! golden list `shaders/kernels.golden`.
//!
//! A variant's constant is typed by its uniform: `KernelSource<MatmulParams>` compiles to a
//! `Kernel<MatmulParams>`, which [`PlanBuilder::dispatch`](super::PlanBuilder::dispatch) takes
//! with a `MatmulParams` only. The matmul variants are also found by key
//! ([`matmul_kernel`], generated from their defines).

use std::marker::PhantomData;

use super::GpuContext;
use crate::error::Result;

/// One kernel variant's WGSL and where it came from.
#[derive(Debug)]
pub struct KernelText {
    /// Its name: the pipeline's label, the name in profiles and in `shaders/kernels.golden`.
    pub name: &'static str,
    /// The template (`shaders/<template>`) and the defines it was expanded with.
    pub template: &'static str,
    pub defines: &'static [&'static str],
    /// The name of its uniform's Rust struct in `ops::params`.
    pub params: &'static str,
    /// The expanded WGSL.
    pub source: &'static str,
}

/// A kernel variant whose uniform (binding 0) is the Rust struct `P`.
#[derive(Debug)]
pub struct KernelSource<P> {
    pub text: KernelText,
    params: PhantomData<fn() -> P>,
}

impl<P> KernelSource<P> {
    pub const fn new(text: KernelText) -> Self {
        Self { text, params: PhantomData }
    }
}

impl<P> std::ops::Deref for KernelSource<P> {
    type Target = KernelText;
    fn deref(&self) -> &KernelText {
        &self.text
    }
}

// `pub const <NAME>: KernelSource<Params>` for every variant, `ALL`, and `matmul_kernel`.
include!(concat!(env!("OUT_DIR"), "/kernel_sources.rs"));

/// A compiled kernel: its pipeline and the name of its variant (for profiles and errors); `P` is
/// its uniform's type.
#[derive(Debug)]
pub struct Kernel<P> {
    pub name: &'static str,
    pub pipeline: wgpu::ComputePipeline,
    params: PhantomData<fn() -> P>,
}

impl<P> Clone for Kernel<P> {
    fn clone(&self) -> Self {
        Self { name: self.name, pipeline: self.pipeline.clone(), params: PhantomData }
    }
}

impl GpuContext {
    /// The pipeline of a kernel, built on first use and cached.
    pub fn kernel<P>(&self, k: &KernelSource<P>, constants: &[(&str, f64)]) -> Result<Kernel<P>> {
        Ok(Kernel { name: k.name, pipeline: self.pipeline(k.name, k.source, constants)?, params: PhantomData })
    }
}
