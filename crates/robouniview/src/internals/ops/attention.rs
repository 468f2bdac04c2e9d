//! Multi-head softmax attention without a materialised score matrix: a kernel family for GPUs
//! (flash attention), one for CPU adapters, and a generic fallback (see docs/kernels.md).

use super::params::AttentionParams;
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, AdapterKind, GpuTensor, PlanBuilder};

/// Which attention kernel: chosen by adapter kind unless forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionVariant {
    /// The GPU family: flash attention (`attention_flash.wgsl`), with subgroup reductions where
    /// the adapter offers subgroups of 4 or more (`FlashSubgroup`), else `Flash`; `Generic` when
    /// the workgroup grid or workgroup memory does not allow it.
    Gpu,
    /// Register tiles of queries per lane, each key/value row loaded once per workgroup and
    /// handed to the lanes with subgroup broadcasts (`attention_cpu.wgsl`): for CPU adapters.
    /// Takes head_dim 64 and 128 with 8-float aligned layouts; anything else runs `Generic`.
    Cpu,
    /// One query per invocation, keys loaded by every invocation (`attention.wgsl`): any
    /// vec4-aligned layout.
    Generic,
    /// Flash attention, one invocation per query, key/value tiles in workgroup memory.
    Flash,
    /// Flash attention, four invocations per query summing their scores with subgroup shuffles
    /// (needs subgroups of at least 4).
    FlashSubgroup,
    /// `FlashSubgroup` with f16 key/value tiles, f32 arithmetic (needs SHADER_F16 too).
    FlashSubgroupF16,
}

impl AttentionVariant {
    pub fn for_kind(kind: AdapterKind) -> Self {
        match kind {
            AdapterKind::Cpu => Self::Cpu,
            AdapterKind::Gpu => Self::Gpu,
        }
    }
}

/// Where q, k, v and o live. All offsets and strides are in f32 elements and must be multiples
/// of 4 (the kernel loads vec4). Query row (b, i) starts at `q_offset + (b*seq_q + i)*q_stride`
/// and head h at `+ h*head_dim`; keys and values likewise with their offsets and strides.
#[derive(Clone, Debug)]
pub struct AttentionShape {
    pub batch: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub seq_q: usize,
    pub seq_k: usize,
    pub q_offset: usize,
    pub q_stride: usize,
    pub k_offset: usize,
    pub v_offset: usize,
    /// Row strides of keys and values.
    pub k_stride: usize,
    pub v_stride: usize,
    pub o_stride: usize,
    pub scale: f32,
    pub causal: bool,
    /// ALiBi bias maximum (MPT: 8); 0 disables it.
    pub alibi_max: f32,
}

impl AttentionShape {
    /// Self-attention over a fused QKV buffer `[batch*seq, 3*width]` (q | k | v), output `[batch*seq, width]`.
    pub fn fused_qkv(batch: usize, seq: usize, heads: usize, head_dim: usize) -> Self {
        let width = heads * head_dim;
        Self {
            batch,
            heads,
            head_dim,
            seq_q: seq,
            seq_k: seq,
            q_offset: 0,
            q_stride: 3 * width,
            k_offset: width,
            v_offset: 2 * width,
            k_stride: 3 * width,
            v_stride: 3 * width,
            o_stride: width,
            scale: 1.0 / (head_dim as f32).sqrt(),
            causal: false,
            alibi_max: 0.0,
        }
    }
}

/// Record `o = attention(q, k, v)` with k and v in one buffer (`kv`).
pub fn attention(
    plan: &mut PlanBuilder,
    s: &AttentionShape,
    q: &GpuTensor,
    kv: &GpuTensor,
    key_mask: Option<&GpuTensor>,
    o: &GpuTensor,
) -> Result<()> {
    attention_kv(plan, s, q, kv, kv, key_mask, o)
}

/// Record `o = attention(q, k, v)`; `key_mask` (`[batch, seq_k]`, 0 = hidden) is optional.
pub fn attention_kv(
    plan: &mut PlanBuilder,
    s: &AttentionShape,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    key_mask: Option<&GpuTensor>,
    o: &GpuTensor,
) -> Result<()> {
    let variant = AttentionVariant::for_kind(plan.ctx().kind);
    attention_with(plan, variant, s, q, k, v, key_mask, o)
}

/// [`attention_kv`] with the kernel family forced (tests and benchmarks).
#[allow(clippy::too_many_arguments)]
pub fn attention_with(
    plan: &mut PlanBuilder,
    variant: AttentionVariant,
    s: &AttentionShape,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    key_mask: Option<&GpuTensor>,
    o: &GpuTensor,
) -> Result<()> {
    let fours = [s.head_dim, s.q_offset, s.q_stride, s.k_offset, s.v_offset, s.k_stride, s.v_stride, s.o_stride];
    if fours.iter().any(|v| v % 4 != 0) || s.head_dim == 0 || s.head_dim > 128 {
        return Err(Error::shape("attention", format!("layout not vec4-aligned or head_dim > 128: {s:?}")));
    }
    let width = s.heads * s.head_dim;
    let last = |off: usize, stride: usize, rows: usize| off + rows.saturating_sub(1) * stride + width;
    if last(s.q_offset, s.q_stride, s.batch * s.seq_q) > q.numel()
        || last(s.k_offset, s.k_stride, s.batch * s.seq_k) > k.numel()
        || last(s.v_offset, s.v_stride, s.batch * s.seq_k) > v.numel()
        || last(0, s.o_stride, s.batch * s.seq_q) > o.numel()
    {
        return Err(Error::shape("attention", format!("layout exceeds its buffers: {s:?}")));
    }
    if let Some(m) = key_mask {
        if m.numel() != s.batch * s.seq_k {
            return Err(Error::shape("attention", format!("key mask has {} values, expected {}", m.numel(), s.batch * s.seq_k)));
        }
    }
    let ctx = plan.ctx();
    let params = AttentionParams {
        batch: s.batch as u32,
        heads: s.heads as u32,
        seq_q: s.seq_q as u32,
        seq_k: s.seq_k as u32,
        head_dim4: (s.head_dim / 4) as u32,
        q_stride4: (s.q_stride / 4) as u32,
        k_stride4: (s.k_stride / 4) as u32,
        o_stride4: (s.o_stride / 4) as u32,
        q_offset4: (s.q_offset / 4) as u32,
        k_offset4: (s.k_offset / 4) as u32,
        v_offset4: (s.v_offset / 4) as u32,
        causal: s.causal as u32,
        scale: s.scale,
        alibi_max: s.alibi_max,
        flags: key_mask.is_some() as u32,
        v_stride4: (s.v_stride / 4) as u32,
        ..Default::default()
    };
    let mask = key_mask.map(|m| &m.buffer).unwrap_or(ctx.dummy());
    let buffers = [&q.buffer, &k.buffer, &v.buffer, mask, &o.buffer];
    if s.batch * s.heads * s.seq_q == 0 {
        return Ok(());
    }
    if variant == AttentionVariant::Cpu && cpu_kernel_fits(ctx, s) {
        // One dispatch of equal query tiles (workgroup x) for each (batch, head) (workgroup y):
        // as few tiles as QPL <= the maximum allows, each just large enough (257 queries: 3
        // tiles of 8 x 11). Every tile streams all of its keys and values once, so fewer tiles
        // mean fewer row loads, the kernel's most expensive instructions.
        let qpl_max = if s.head_dim == 128 { CPU_QPL_128 } else { CPU_QPL_64 };
        let tiles = s.seq_q.div_ceil(8 * qpl_max);
        let qpl = s.seq_q.div_ceil(8 * tiles);
        let consts = [
            ("QPL", qpl as f64),
            ("HD128", if s.head_dim == 128 { 1.0 } else { 0.0 }),
            ("MASKED", if key_mask.is_some() { 1.0 } else { 0.0 }),
        ];
        let text = if qpl <= 4 { &kernels::ATTENTION_CPU_Q4 } else { &kernels::ATTENTION_CPU_Q12 };
        let pipeline = ctx.kernel(text, &consts)?;
        plan.dispatch(&pipeline, &params, &buffers, [tiles as u32, (s.batch * s.heads) as u32, 1]);
        return Ok(());
    }
    let flash = match variant {
        AttentionVariant::Gpu if flash_grid_fits(ctx, s) => {
            Some(if subgroups_of(ctx, 4) { &kernels::ATTENTION_FLASH_SUBGROUP } else { &kernels::ATTENTION_FLASH })
        }
        AttentionVariant::Flash => Some(&kernels::ATTENTION_FLASH),
        AttentionVariant::FlashSubgroup => Some(&kernels::ATTENTION_FLASH_SUBGROUP),
        AttentionVariant::FlashSubgroupF16 => Some(&kernels::ATTENTION_FLASH_SUBGROUP_F16),
        _ => None,
    };
    if let Some(kernel) = flash {
        let subgroup = !std::ptr::eq(kernel, &kernels::ATTENTION_FLASH);
        let f16 = std::ptr::eq(kernel, &kernels::ATTENTION_FLASH_SUBGROUP_F16);
        if !flash_grid_fits(ctx, s) {
            return Err(Error::shape("attention", format!("{variant:?}: too many queries or heads for one dispatch: {s:?}")));
        }
        if subgroup && !subgroups_of(ctx, 4) {
            return Err(Error::shape("attention", format!("{variant:?} needs subgroups of at least 4 ({})", ctx.describe())));
        }
        if f16 && !ctx.features.contains(wgpu::Features::SHADER_F16) {
            return Err(Error::shape("attention", format!("{variant:?} needs SHADER_F16 ({})", ctx.describe())));
        }
        let consts = [("HD4", (s.head_dim / 4) as f64), ("MASKED", if key_mask.is_some() { 1.0 } else { 0.0 })];
        let pipeline = ctx.kernel(kernel, &consts)?;
        let per_group = if subgroup { FLASH_WG / 4 } else { FLASH_WG };
        plan.dispatch(&pipeline, &params, &buffers, [s.seq_q.div_ceil(per_group) as u32, (s.batch * s.heads) as u32, 1]);
        return Ok(());
    }
    let pipeline = ctx.kernel(&kernels::ATTENTION, &[("HD4", (s.head_dim / 4) as f64)])?;
    let n = (s.batch * s.heads * s.seq_q).div_ceil(64) as u32;
    plan.dispatch(&pipeline, &params, &buffers, groups_1d(ctx, n));
    Ok(())
}

/// Invocations per workgroup of the flash kernels; their two key/value tiles take 16 KiB of
/// workgroup memory (the WebGPU default limit).
const FLASH_WG: usize = 64;
const FLASH_TILE_BYTES: u32 = 16384;

fn subgroups_of(ctx: &crate::gpu::GpuContext, n: u32) -> bool {
    ctx.features.contains(wgpu::Features::SUBGROUP) && ctx.info.subgroup_min_size >= n
}

/// Whether the flash kernels' grid (query tiles in x, (batch, head) pairs in y) and workgroup
/// memory fit the adapter.
fn flash_grid_fits(ctx: &crate::gpu::GpuContext, s: &AttentionShape) -> bool {
    let max = ctx.limits.max_compute_workgroups_per_dimension as usize;
    s.seq_q.div_ceil(FLASH_WG / 4) <= max
        && s.batch * s.heads <= max
        && ctx.limits.max_compute_workgroup_storage_size >= FLASH_TILE_BYTES
        && ctx.limits.max_compute_invocations_per_workgroup as usize >= FLASH_WG
}

/// Most queries per lane of the CPU kernel (a workgroup owns 8 times as many).
const CPU_QPL_64: usize = 12;
const CPU_QPL_128: usize = 4;

/// Whether `attention_cpu.wgsl` can run this attention: it reads rows as vec4<u64> (8 floats),
/// so every offset and stride must be a multiple of 8 floats and a head exactly 64 or 128
/// floats; it hands rows between the 8 lanes of a workgroup with subgroup broadcasts, so the
/// adapter needs subgroups of at least 8 and 64-bit integers; (batch, head) pairs index
/// workgroups in y and query tiles in x.
fn cpu_kernel_fits(ctx: &crate::gpu::GpuContext, s: &AttentionShape) -> bool {
    let features = wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64;
    let eights = [s.q_offset, s.q_stride, s.k_offset, s.k_stride, s.v_offset, s.v_stride, s.o_stride];
    ctx.features.contains(features)
        && ctx.info.subgroup_min_size >= 8
        && (s.head_dim == 64 || s.head_dim == 128)
        && eights.iter().all(|v| v % 8 == 0)
        && s.seq_k > 0
        && s.batch * s.heads <= ctx.limits.max_compute_workgroups_per_dimension as usize
        && s.seq_q.div_ceil(8 * CPU_QPL_128) <= ctx.limits.max_compute_workgroups_per_dimension as usize
}
