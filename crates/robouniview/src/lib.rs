//! robouniview: the RoboUniView robot-manipulation policy on any GPU through wgpu, with the whole
//! forward pass written as WGSL compute shaders.
//!
//! The product, and what this crate keeps stable (docs/api.md): [`policy`] ([`Policy`]: load,
//! step, reset, the batched and multi-robot steps; [`PolicyOptions`], [`Observation`],
//! [`Action`]), the load options re-exported here ([`GpuOptions`], [`BackendChoice`],
//! [`KernelTier`], [`PipelineCacheDir`], [`WeightStorage`]), [`camera`], [`preprocess::RgbImage`],
//! [`view`] (the picture of what the policy sees) and [`Error`]. Everything else, the device,
//! kernels, stages and weight loading, is in [`internals`]: public for the project's own tools,
//! with no stability promise.
// `!(x > 0.0)` is how this crate rejects NaN together with non-positive values; the lint's
// `partial_cmp` rewrite would hide that.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

// The README's example is compiled as a doctest, so it cannot drift from the API.
#[doc = include_str!("../../../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;

pub mod camera;
pub mod error;
pub mod internals;
pub mod policy;
pub mod preprocess;
pub mod view;

// The internals under their short names inside the crate (`crate::gpu::...`).
use internals::{gpu, model, ops, tokenizer, weights};

pub use error::{Error, Result};
pub use gpu::{BackendChoice, GpuOptions, KernelTier, PipelineCacheDir};
pub use model::config::ModelConfig;
pub use ops::WeightStorage;
pub use policy::{Action, LoadStats, Observation, Policy, PolicyOptions};
