//! robouniview: the RoboUniView robot-manipulation policy on any GPU through wgpu, with the whole
//! forward pass written as WGSL compute shaders.
//!
//! Layout: [`gpu`] owns the device, pipelines, buffers and recorded dispatch plans; [`ops`] has one
//! host wrapper per kernel (`shaders/*.wgsl`); [`model`] has one file per model stage;
//! [`weights`] loads safetensors by the authors' tensor names; [`preprocess`] is the
//! Pillow-exact image resize.
// The README's example is compiled as a doctest, so it cannot drift from the API.
#[doc = include_str!("../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;

pub mod error;
pub mod gpu;
pub mod ops;
pub mod preprocess;

pub use error::{Error, Result};
pub mod model;
pub mod verify;
pub mod weights;
pub mod bench;
pub mod camera;
pub mod tokenizer;
pub mod verify_media;
pub mod policy;
pub mod verify_episode;
pub mod episode;
pub mod soak;
