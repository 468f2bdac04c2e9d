//! The C API of the robouniview runtime: `librobouniview`, with the header `robouniview.h`
//! (generated from this crate by cbindgen, see `tests/header.rs`) and the header-only C++17
//! wrapper `robouniview.hpp`. docs/embedding.md is the guide; the header documents every item.
//!
//! Rules every entry point follows:
//! - Opaque handles: an `rv_policy` is made by `rv_policy_load` and released by `rv_policy_free`.
//! - Every function that can fail returns an `rv_status`; the message of the last failure on
//!   the calling thread (the runtime's own words, naming the argument) is
//!   `rv_last_error_message()`. A call that succeeds leaves it empty.
//! - No panic crosses the boundary: each body runs under `catch_unwind`, a panic is
//!   `RV_INTERNAL` with its message.
//! - Inputs are the caller's memory, read during the call only and never kept: images as
//!   pointer, width, height and row stride (RGB8), calibrations as row-major arrays, the robot
//!   state as 15 floats, the instruction as UTF-8 pointer and length. Outputs are written into
//!   the caller's structs; strings the library returns say how long they live.
//! - Threads: a policy is internally locked (calls on it from several threads serialize);
//!   error messages, batch messages and copied warnings are per thread.

// The C names (`rv_policy`, `RV_OK`) are the API.
#![allow(non_camel_case_types)]
#![warn(missing_docs)]

use std::ffi::c_char;

mod camera;
mod convert;
mod policy;
mod status;
mod types;

pub use camera::*;
pub use policy::*;
pub use status::rv_status;
pub use types::*;

/// The library's major version.
pub const RV_VERSION_MAJOR: u32 = 0;
/// The library's minor version (before 1.0, a new minor version may change the ABI: the
/// shared library's SONAME carries it, `librobouniview.so.0.1`).
pub const RV_VERSION_MINOR: u32 = 1;
/// The library's patch version.
pub const RV_VERSION_PATCH: u32 = 0;

/// A decimal number at compile time (the version parts cargo gives).
const fn parse(s: &str) -> u32 {
    let b = s.as_bytes();
    let mut i = 0;
    let mut n = 0u32;
    while i < b.len() {
        n = n * 10 + (b[i] - b'0') as u32;
        i += 1;
    }
    n
}

// The header's version macros are literals (cbindgen copies them); they must be the crate's.
const _: () = assert!(parse(env!("CARGO_PKG_VERSION_MAJOR")) == RV_VERSION_MAJOR, "RV_VERSION_MAJOR != the crate's version");
const _: () = assert!(parse(env!("CARGO_PKG_VERSION_MINOR")) == RV_VERSION_MINOR, "RV_VERSION_MINOR != the crate's version");
const _: () = assert!(parse(env!("CARGO_PKG_VERSION_PATCH")) == RV_VERSION_PATCH, "RV_VERSION_PATCH != the crate's version");
// The header's limits are the runtime's.
const _: () = assert!(RV_MAX_ROBOTS == robouniview::policy::MAX_ROBOTS);
const _: () = assert!(RV_ROBOT_OBS_LEN == robouniview::policy::ROBOT_OBS_LEN);

/// The library's version, `"MAJOR.MINOR.PATCH"` (static; compare with the `RV_VERSION_*`
/// macros of the header a program was built with).
#[no_mangle]
pub extern "C" fn rv_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The name of a status code (`"RV_OK"`, `"RV_INVALID_ARGUMENT"`, ...; `"RV_UNKNOWN_STATUS"`
/// for a value that is none). Static.
#[no_mangle]
pub extern "C" fn rv_status_name(status: i32) -> *const c_char {
    status::name(status)
}

/// The message of the last call on this thread that failed, NUL-terminated UTF-8: the runtime's
/// own words, naming the argument, camera, tensor or file (`observation.rgb_static.stride: 300
/// bytes is shorter than a row (200 pixels x 3 = 600 bytes)`). "" after a call that succeeded.
/// Valid until this thread's next call into the library; copy it to keep it.
#[no_mangle]
pub extern "C" fn rv_last_error_message() -> *const c_char {
    status::last_error()
}

#[cfg(test)]
mod tests {
    use std::ffi::CStr;

    #[test]
    fn version_is_the_crates() {
        let v = unsafe { CStr::from_ptr(super::rv_version()) };
        assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    }
}
