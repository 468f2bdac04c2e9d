//! The integration tests of `robouniview`, one binary: one process shares one GPU device and every
//! kernel compiled for any test (compiling is most of a test's time on the software adapter), and
//! the suite links once. Each module is one area; `common` holds the shared helpers.

mod attention_kernels;
mod camera;
mod common;
mod config_bounds;
mod finite_guard;
mod gpu_context;
mod kernel_sources;
mod kernels;
mod occupancy_kernels;
mod resize;
mod robustness;
mod uvformer_kernels;
mod weight_names;
