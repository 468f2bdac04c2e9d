//! Host-side wrappers, one per kernel: each validates shapes and adds dispatches to a plan.
//! Plain-Rust references of the same maths live in `tests/common` for the kernel tests.
pub mod attention;
pub mod cosformer;
pub mod deform;
pub mod elementwise;
pub mod layernorm;
pub mod matmul;
pub mod volume;

pub use attention::{attention, attention_kv, attention_with, AttentionShape, AttentionVariant};
pub use elementwise::{add, add_slices, copy, lstm_cell, max_rows, patchify, scale_rows, vit_embed};
pub use layernorm::layernorm;
pub use matmul::{matmul, Activation, Linear, MatmulVariant, WeightStorage};
