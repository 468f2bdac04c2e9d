//! **Unstable internals**, public for the project's own tools (the `robouniview` command's
//! `verify` and `bench`, the tests and benchmarks), with no stability promise: they change with
//! every kernel and stage. A robot program needs none of it: the product is
//! [`crate::policy`] (with the options re-exported at the crate root), [`crate::camera`],
//! [`crate::preprocess::RgbImage`], [`crate::view`] and [`crate::Error`] (docs/api.md).
//!
//! [`gpu`] owns the device, pipelines, buffers and recorded dispatch plans; [`ops`] has one host
//! wrapper per kernel family (`shaders/*.wgsl`); [`model`] has one file per model stage;
//! [`weights`] loads safetensors by the authors' tensor names; [`tokenizer`] builds the prompt.

pub mod gpu;
pub mod model;
pub mod ops;
pub mod tokenizer;
pub mod weights;

/// Hooks of the benchmarks (`robouniview bench`), not for a control loop.
pub mod bench {
    /// Time the steady state (the LSTM over a full history) without running `window` steps
    /// first: the next steps run the full-history plans over whatever the history holds.
    pub fn assume_full_history(policy: &mut crate::Policy) {
        policy.assume_full_history();
    }
}
