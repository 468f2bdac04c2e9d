//! Host-side wrappers, one per kernel: each validates shapes and adds dispatches to a plan.
//! Plain-Rust references of the same maths live in `tests/common` for the kernel tests.
pub mod attention;
pub mod cosformer;
pub mod deform;
pub mod elementwise;
pub mod finite;
pub mod layernorm;
pub mod matmul;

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

pub use attention::{attention, attention_kv, attention_with, AttentionShape, AttentionVariant};
pub use elementwise::{add, add_slices, copy, lstm_cell, max_rows, patchify, scale_rows, vit_embed};
pub use finite::check_finite;
pub use layernorm::layernorm;
pub use matmul::{matmul, Linear, MatmulVariant, WeightStorage};
pub use params::Activation;
