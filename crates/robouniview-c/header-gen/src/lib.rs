//! Nothing to link: `tests/header.rs` generates the C header of `robouniview-c` (the crate one
//! folder up) with cbindgen and compares it with the committed `include/robouniview.h`.
