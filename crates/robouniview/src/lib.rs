//! robouniview: the RoboUniView robot-manipulation policy on any GPU through wgpu, with the whole
//! forward pass written as WGSL compute shaders.
//!
//! Layout: [`gpu`] owns the device, pipelines, buffers and recorded dispatch plans; [`ops`] has one
//! host wrapper per kernel (`shaders/*.wgsl`); [`model`] has one file per model stage;
//! [`weights`] loads safetensors by the authors' tensor names; [`preprocess`] is the
//! Pillow-exact image resize.
// `!(x > 0.0)` is how this crate rejects NaN together with non-positive values; the lint's
// `partial_cmp` rewrite would hide that.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

// The README's example is compiled as a doctest, so it cannot drift from the API.
#[doc = include_str!("../../../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;

pub mod camera;
pub mod error;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod policy;
pub mod preprocess;
pub mod tokenizer;
pub mod view;
pub mod weights;

pub use error::{Error, Result};
