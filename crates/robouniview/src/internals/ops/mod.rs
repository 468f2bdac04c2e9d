//! Host-side wrappers, one per kernel: each validates shapes and adds dispatches to a plan.
//! Plain-Rust references of the same maths live in `tests/common` for the kernel tests.
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, GpuContext};

pub mod attention;
pub mod cosformer;
pub mod deform;
pub mod elementwise;
pub mod finite;
pub mod layernorm;
pub mod matmul;
pub mod volume;

// The grammar of `params.rs`, which `build.rs` reads with macros of its own: the enum and the
// constants as written, and each Params struct as a `#[repr(C)]` Pod with its field table.
macro_rules! activation_codes {
    ($($item:tt)*) => { $($item)* };
}

macro_rules! kernel_constants {
    ($($item:tt)*) => { $($item)* };
}

macro_rules! kernel_params {
    ($($(#[$meta:meta])* pub struct $name:ident { $($(#[$fmeta:meta])* pub $field:ident: $ty:ty),* $(,)? })*) => {
        $(
            $(#[$meta])*
            #[repr(C)]
            #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
            pub struct $name {
                $($(#[$fmeta])* pub $field: $ty),*
            }

            impl $name {
                /// Every field's name, Rust type and byte offset, in order.
                pub const FIELDS: &'static [$crate::ops::ParamField] = &[$($crate::ops::ParamField {
                    name: stringify!($field),
                    ty: stringify!($ty),
                    offset: std::mem::offset_of!($name, $field),
                }),*];
            }
        )*

        /// Every Params struct, for the layout tests.
        pub const ALL: &[$crate::ops::ParamsLayout] =
            &[$($crate::ops::ParamsLayout { name: stringify!($name), size: std::mem::size_of::<$name>(), fields: $name::FIELDS }),*];
    };
}

/// What the host hands the kernels, defined once: the activation codes, the matmul flag bits and
/// every kernel's uniform Params struct. `build.rs` writes the shaders' side from the same file.
pub mod params;

/// One field of a Params struct.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamField {
    pub name: &'static str,
    /// Rust type: u32, i32 or f32 (the WGSL type of the same name).
    pub ty: &'static str,
    pub offset: usize,
}

/// A Params struct's name, size in bytes and fields.
#[derive(Debug, Clone, Copy)]
pub struct ParamsLayout {
    pub name: &'static str,
    pub size: usize,
    pub fields: &'static [ParamField],
}

/// `offset + n <= len`, without overflow (offsets and counts come from configurations).
pub(crate) fn fits(offset: usize, n: usize, len: usize) -> bool {
    offset.checked_add(n).is_some_and(|end| end <= len)
}

/// The product of `factors`, or `None` when it overflows.
pub(crate) fn product(factors: &[usize]) -> Option<usize> {
    factors.iter().try_fold(1usize, |p, &f| p.checked_mul(f))
}

/// `v` as the u32 a kernel's Params hold, or a shape error of `op` naming `what`. Storage buffers
/// hold fewer than 2^32 elements (`GpuContext::check_buffer_size`), so counts and offsets inside
/// one always fit; this turns a violation into an error instead of a wrapped index.
pub(crate) fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("{what} = {v} exceeds 32-bit indexing")))
}

/// Workgroups for `n` invocations of 64, split over x and y (see [`groups_1d`]).
pub(crate) fn groups_for(op: &'static str, ctx: &GpuContext, n: usize) -> Result<[u32; 3]> {
    Ok(groups_1d(ctx, u32_of(op, "workgroups", n.div_ceil(64))?))
}

pub use attention::{attention, attention_kv, attention_with, AttentionShape, AttentionVariant};
pub use elementwise::{add, add_slices, copy, lstm_cell, max_rows, patchify, scale_rows, vit_embed};
pub use finite::check_finite;
pub use layernorm::{layernorm, layernorm_groups};
pub use matmul::{matmul, matmul_lstm, placement_for, texture_only_supported, Linear, MatmulVariant, Placement, WeightStorage};
pub use params::Activation;
