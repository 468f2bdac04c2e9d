//! Small memory-bound kernels: residual add, patch im2col, ViT token assembly.

use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuTensor, PlanBuilder};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct P4 {
    a: u32,
    b: u32,
    c: u32,
    d: u32,
}

/// `y = a + b`, where `b` is either as long as `a` or one row broadcast over `a`'s rows.
pub fn add(plan: &mut PlanBuilder, a: &GpuTensor, b: &GpuTensor, y: &GpuTensor) -> Result<()> {
    let n = a.numel();
    if y.numel() != n || b.numel() == 0 || n % b.numel() != 0 {
        return Err(Error::Gpu(format!("add: shapes {:?} + {:?} -> {:?}", a.shape, b.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::ADD, &[])?;
    plan.dispatch(&p, &P4 { a: n as u32, b: b.numel() as u32, c: 0, d: 0 }, &[&a.buffer, &b.buffer, &y.buffer], groups_1d(ctx, n.div_ceil(64) as u32));
    Ok(())
}

/// im2col of `img` `[batch, 3, size, size]` into `cols` `[batch*grid*grid, 3*patch*patch]`.
pub fn patchify(plan: &mut PlanBuilder, img: &GpuTensor, batch: usize, size: usize, patch: usize, cols: &GpuTensor) -> Result<()> {
    let grid = size / patch;
    if img.numel() != batch * 3 * size * size || cols.numel() != batch * grid * grid * 3 * patch * patch || grid * patch != size {
        return Err(Error::Gpu(format!("patchify: {:?} -> {:?} with patch {patch}", img.shape, cols.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::PATCHIFY, &[])?;
    let n = cols.numel();
    plan.dispatch(
        &p,
        &P4 { a: batch as u32, b: size as u32, c: patch as u32, d: grid as u32 },
        &[&img.buffer, &cols.buffer],
        groups_1d(ctx, n.div_ceil(64) as u32),
    );
    Ok(())
}

/// ViT input sequence: class token + patches, plus positional embedding.
pub fn vit_embed(
    plan: &mut PlanBuilder,
    patches: &GpuTensor,
    cls: &GpuTensor,
    pos: &GpuTensor,
    batch: usize,
    out: &GpuTensor,
) -> Result<()> {
    let width = cls.numel();
    let tokens = patches.numel() / (batch * width).max(1);
    if patches.numel() != batch * tokens * width || pos.numel() != (tokens + 1) * width || out.numel() != batch * (tokens + 1) * width {
        return Err(Error::Gpu(format!(
            "vit_embed: patches {:?}, cls {:?}, pos {:?} -> {:?}",
            patches.shape, cls.shape, pos.shape, out.shape
        )));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::VIT_EMBED, &[])?;
    plan.dispatch(
        &p,
        &P4 { a: batch as u32, b: tokens as u32, c: width as u32, d: 0 },
        &[&patches.buffer, &cls.buffer, &pos.buffer, &out.buffer],
        groups_1d(ctx, out.numel().div_ceil(64) as u32),
    );
    Ok(())
}
