//! What only the `robouniview` command needs: fixture verification against the PyTorch
//! reference outputs, recorded-episode readers, benchmarks, synthetic inputs, the soak test and
//! the policy server (`serve`). The runtime itself is the `robouniview` library crate.

pub mod bench;
pub mod bench_batch;
pub mod episode;
pub mod load_test;
pub mod output;
pub mod report;
pub mod save_weights;
pub mod serve;
pub mod soak;
pub mod synthetic;
pub mod verify;
pub mod verify_episode;
pub mod verify_media;
pub mod verify_occupancy;
pub mod verify_vision;
pub mod view;
pub mod view_occupancy;
