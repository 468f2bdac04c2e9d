//! Adapter selection errors say what is available and what to install.
use robouniview::internals::gpu::{BackendChoice, GpuContext, GpuOptions};

#[test]
fn unknown_adapter_lists_what_exists() {
    let opts = GpuOptions { adapter_filter: Some("no-such-adapter-xyz".into()), ..Default::default() };
    let e = GpuContext::new(&opts).err().expect("no adapter matches").to_string();
    assert!(e.contains("no-such-adapter-xyz"), "{e}");
    assert!(e.contains("available:") || e.contains("mesa-vulkan-drivers"), "{e}");
}

#[test]
fn unknown_backend_is_an_error() {
    let e = "cuda".parse::<BackendChoice>().unwrap_err().to_string();
    assert!(e.contains("cuda") && e.contains("vulkan"), "{e}");
    assert_eq!("GL".parse::<BackendChoice>().unwrap(), BackendChoice::Gl);
}

#[test]
fn auto_picks_an_adapter_and_raises_limits() {
    let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
    // The model binds single weights up to 64 MiB (MPT-1B's MLP) and needs 6 storage buffers per kernel.
    assert!(ctx.limits.max_storage_buffer_binding_size >= 64 << 20, "{:?}", ctx.limits.max_storage_buffer_binding_size);
    assert!(ctx.limits.max_storage_buffers_per_shader_stage >= 6);
}
