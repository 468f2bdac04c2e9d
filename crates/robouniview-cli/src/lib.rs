//! What only the `robouniview` command needs: fixture verification against the PyTorch
//! reference outputs, recorded-episode readers, benchmarks, synthetic inputs and the soak test.
//! The runtime itself is the `robouniview` library crate; nothing here is on a robot's hot path.

pub mod bench;
pub mod episode;
pub mod output;
pub mod report;
pub mod soak;
pub mod synthetic;
pub mod verify;
pub mod verify_episode;
pub mod verify_media;
pub mod verify_occupancy;
pub mod verify_vision;
pub mod view;
pub mod view_occupancy;
