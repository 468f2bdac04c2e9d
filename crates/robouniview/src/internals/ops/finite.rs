//! The non-finite guard: a cheap scan of a tensor slice that sets a bit in a flags word when
//! any value is NaN or infinite. The policy scans each stage's output (media, decoder hidden
//! state, pooled feature, LSTM output) and reads the flags back with the action, so a step
//! whose internals are not finite is an error naming the first such stage, even where later
//! maths (max-pool, tanh, a threshold) would have hidden it.

use super::params::CheckFiniteParams;
use crate::error::{Error, Result};
use crate::gpu::{kernels, GpuTensor, PlanBuilder};

/// Values each invocation checks at least (more when the workgroup count would pass the limit).
const PER_INVOCATION: usize = 16;

/// `flags[0] |= bit` when any of `x[offset .. offset + n]` is NaN or infinite. `flags` must be
/// cleared by the caller before the plan runs.
pub fn check_finite(plan: &mut PlanBuilder, x: &GpuTensor, offset: usize, n: usize, bit: u32, flags: &GpuTensor) -> Result<()> {
    let end = offset.checked_add(n);
    if n == 0 || end.is_none_or(|e| e > x.numel()) || bit == 0 || flags.numel() == 0 {
        return Err(Error::shape("check_finite", format!("{n} values of {:?}@{offset}, bit {bit:#x}", x.shape)));
    }
    let (n32, offset32) = match (u32::try_from(n), u32::try_from(offset)) {
        (Ok(a), Ok(b)) => (a, b),
        _ => return Err(Error::shape("check_finite", format!("{n} values at {offset} exceed 32-bit indexing"))),
    };
    let ctx = plan.ctx();
    let k = ctx.kernel(&kernels::CHECK_FINITE, &[])?;
    let max_groups = ctx.limits.max_compute_workgroups_per_dimension.max(1) as usize;
    let groups = n.div_ceil(64 * PER_INVOCATION).min(max_groups);
    let per_invocation = n.div_ceil(64 * groups) as u32;
    let params = CheckFiniteParams { n: n32, bit, offset: offset32, per_invocation };
    plan.dispatch(&k, &params, &[&x.buffer, &flags.buffer], [groups as u32, 1, 1]);
    Ok(())
}
