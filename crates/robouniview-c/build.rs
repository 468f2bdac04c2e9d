//! The shared library's ELF SONAME (Mach-O install name) is the C library's name with the ABI
//! version, as cargo-c gives it: `librobouniview.so.0.1` for 0.1.z (0.y.z: major and minor;
//! x.y.z from 1.0 on: the major), so a program linked against one version refuses an
//! incompatible one instead of misreading its structs.

fn main() {
    let major: u32 = env("CARGO_PKG_VERSION_MAJOR").parse().unwrap_or(0);
    let minor = env("CARGO_PKG_VERSION_MINOR");
    let abi = if major == 0 { format!("0.{minor}") } else { major.to_string() };
    match env("CARGO_CFG_TARGET_OS").as_str() {
        "linux" | "android" | "freebsd" | "netbsd" | "openbsd" | "dragonfly" => {
            println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,librobouniview.so.{abi}");
        }
        "macos" | "ios" => {
            println!("cargo:rustc-cdylib-link-arg=-Wl,-install_name,@rpath/librobouniview.{abi}.dylib");
        }
        _ => {}
    }
    println!("cargo:rerun-if-changed=build.rs");
}

fn env(key: &str) -> String {
    std::env::var(key).unwrap_or_default()
}
