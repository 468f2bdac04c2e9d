//! Shared by the fixture tests: the test device.
#![allow(dead_code)]

use robouniview::gpu::{GpuContext, GpuOptions};

/// The default adapter (lavapipe in CI).
pub fn context() -> GpuContext {
    GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter")
}

/// A repository file (fixtures and the tiny tokenizer live at the workspace root).
pub fn repo_path(rel: &str) -> String {
    format!("{}/../../{rel}", env!("CARGO_MANIFEST_DIR"))
}
