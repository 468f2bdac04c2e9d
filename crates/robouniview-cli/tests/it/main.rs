//! The integration tests of `robouniview-cli`, one binary: one process shares one GPU device and every
//! kernel compiled for any test (compiling is most of a test's time on the software adapter), and
//! the suite links once. Each module is one area; `common` holds the shared helpers.

mod bench_counts;
mod cli_output;
mod common;
mod decoder_fixture;
mod episode_fixture;
mod fuzz;
mod hostile;
mod occupancy_fixture;
mod policy_api;
mod robots;
mod serve;
mod soak;
mod uvformer_fixture;
mod view;
mod vit_fixture;
