//! The non-finite guard kernel: every NaN or infinity inside the checked slice sets the bit,
//! values outside it and large finite values (3e38, subnormals, -0.0) do not.
use crate::common;

use common::*;
use robouniview::internals::gpu::PlanBuilder;
use robouniview::internals::ops::check_finite;

/// Runs the guard over `x[offset .. offset + n]` with bit 4 and returns the flags word.
fn flags(ctx: &robouniview::internals::gpu::GpuContext, x: &[f32], offset: usize, n: usize) -> u32 {
    let xt = ctx.upload("x", &[x.len()], x).unwrap();
    let ft = ctx.upload("flags", &[1], &[0.0]).unwrap();
    let mut plan = PlanBuilder::new(ctx).without_timestamps();
    check_finite(&mut plan, &xt, offset, n, 4, &ft).unwrap();
    plan.finish().unwrap().run(ctx).unwrap();
    ctx.read(&ft).unwrap()[0].to_bits()
}

#[test]
fn every_non_finite_value_in_the_slice_is_flagged() {
    let ctx = context();
    let mut rng = Rng::new(11);
    for &(len, offset, n) in &[(1usize, 0usize, 1usize), (1000, 0, 1000), (5000, 17, 3001), (70_000, 1, 69_999), (2_000_000, 5, 1_999_990)]
    {
        let clean: Vec<f32> = rng.vec(len, 1.0);
        assert_eq!(flags(&ctx, &clean, offset, n), 0, "clean {len}");
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN] {
            // First, last and a random position of the slice.
            for pos in [offset, offset + n - 1, offset + rng.range(0, n - 1)] {
                let mut x = clean.clone();
                x[pos] = bad;
                assert_eq!(flags(&ctx, &x, offset, n), 4, "{bad} at {pos} of {len} (slice {offset}+{n})");
            }
        }
    }
}

#[test]
fn finite_extremes_and_values_outside_the_slice_are_not_flagged() {
    let ctx = context();
    let mut x = vec![f32::MAX, -f32::MAX, 3e38, 1e-45, -0.0, f32::MIN_POSITIVE, 0.0, 1.0];
    assert_eq!(flags(&ctx, &x, 0, x.len()), 0);
    x.push(f32::NAN);
    x.insert(0, f32::INFINITY);
    assert_eq!(flags(&ctx, &x, 1, x.len() - 2), 0, "non-finite values just outside the slice");
    assert_eq!(flags(&ctx, &x, 0, x.len()), 4);
}

#[test]
fn bad_arguments_are_errors() {
    let ctx = context();
    let xt = ctx.upload("x", &[4], &[0.0; 4]).unwrap();
    let ft = ctx.upload("flags", &[1], &[0.0]).unwrap();
    let mut plan = PlanBuilder::new(&ctx).without_timestamps();
    for (offset, n, bit) in [(0, 0, 1), (0, 5, 1), (3, 2, 1), (usize::MAX, 2, 1), (0, 4, 0)] {
        let e = check_finite(&mut plan, &xt, offset, n, bit, &ft).unwrap_err().to_string();
        assert!(e.starts_with("check_finite"), "{e}");
    }
}
