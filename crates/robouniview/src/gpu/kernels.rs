//! Kernel sources: one WGSL file per kernel under `shaders/`, compiled into the binary.
//! Kernels with a fused activation get `shaders/common/activation.wgsl` prepended, since WGSL
//! has no include mechanism.

use super::GpuContext;
use crate::error::Result;

pub struct KernelSource {
    pub name: &'static str,
    pub source: &'static str,
    pub needs_activation: bool,
}

const ACTIVATION: &str = include_str!("../../../../shaders/common/activation.wgsl");

macro_rules! kernel {
    ($id:ident, $file:literal, $act:expr) => {
        pub const $id: KernelSource =
            KernelSource { name: $file, source: include_str!(concat!("../../../../shaders/", $file, ".wgsl")), needs_activation: $act };
    };
}

kernel!(MATMUL_NAIVE, "matmul_naive", true);
kernel!(MATMUL_CPU, "matmul_cpu", true);
kernel!(MATMUL_GPU, "matmul_gpu", true);
kernel!(MATMUL_NAIVE_F16, "matmul_naive_f16", true);
kernel!(MATMUL_CPU_F16, "matmul_cpu_f16", true);
kernel!(MATMUL_GPU_F16, "matmul_gpu_f16", true);
kernel!(LAYERNORM, "layernorm", false);
kernel!(ATTENTION, "attention", false);
kernel!(ATTENTION_CPU, "attention_cpu", false);
kernel!(ADD, "add", false);
kernel!(PATCHIFY, "patchify", false);
kernel!(VIT_EMBED, "vit_embed", false);
kernel!(SCALE_ROWS, "scale_rows", false);
kernel!(COPY, "copy", false);
kernel!(LSTM_CELL, "lstm_cell", false);
kernel!(MAX_ROWS, "max_rows", false);
kernel!(COSFORMER_FEATS, "cosformer_feats", false);
kernel!(COSFORMER_NORM, "cosformer_norm", false);
kernel!(MS_DEFORM_ATTN, "ms_deform_attn", false);
kernel!(CONV3D, "conv3d", false);
kernel!(MAX_POOL3D, "max_pool3d", false);
kernel!(UPSAMPLE_TRILINEAR, "upsample_trilinear", false);
kernel!(TRANSPOSE, "transpose", false);

/// Every kernel, for tools that compile them all up front.
pub const ALL: &[&KernelSource] = &[
    &MATMUL_NAIVE,
    &MATMUL_CPU,
    &MATMUL_GPU,
    &MATMUL_NAIVE_F16,
    &MATMUL_CPU_F16,
    &MATMUL_GPU_F16,
    &LAYERNORM,
    &ATTENTION,
    &ATTENTION_CPU,
    &ADD,
    &PATCHIFY,
    &VIT_EMBED,
    &SCALE_ROWS,
    &COPY,
    &LSTM_CELL,
    &MAX_ROWS,
    &COSFORMER_FEATS,
    &COSFORMER_NORM,
    &MS_DEFORM_ATTN,
    &CONV3D,
    &MAX_POOL3D,
    &UPSAMPLE_TRILINEAR,
    &TRANSPOSE,
];

impl KernelSource {
    pub fn full_source(&self) -> String {
        if self.needs_activation {
            format!("{ACTIVATION}\n{}", self.source)
        } else {
            self.source.to_string()
        }
    }
}

/// A compiled kernel: its pipeline and the name of its WGSL file (for profiles and errors).
#[derive(Clone, Debug)]
pub struct Kernel {
    pub name: &'static str,
    pub pipeline: wgpu::ComputePipeline,
}

impl GpuContext {
    /// The pipeline of a kernel, built on first use and cached.
    pub fn kernel(&self, k: &KernelSource, constants: &[(&str, f64)]) -> Result<Kernel> {
        Ok(Kernel { name: k.name, pipeline: self.pipeline(k.name, &k.full_source(), constants)? })
    }
}
