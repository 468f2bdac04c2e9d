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

/// The on-disk pipeline cache: a file that is damaged (truncated, flipped, foreign, empty) is
/// ignored and rebuilt, never a crash or a failed load, and what a load writes is read by the
/// next context; two contexts saving into one folder at once leave a whole file.
#[test]
fn a_damaged_pipeline_cache_file_is_ignored_and_rebuilt() {
    use robouniview::internals::gpu::{kernels, PipelineCacheDir};
    let dir = std::env::temp_dir().join(format!("robouniview-cache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let opts = GpuOptions { pipeline_cache: PipelineCacheDir::At(dir.clone()), ..Default::default() };
    let compile = |ctx: &GpuContext| ctx.kernel(&kernels::ADD, &[]).map(|_| ()).expect("the add kernel compiles");
    let first = GpuContext::new(&opts).unwrap();
    let Some(path) = first.pipeline_cache_path().map(|p| p.to_path_buf()) else {
        eprintln!("skipped: {} offers no pipeline cache", first.describe());
        return;
    };
    assert!(!first.pipeline_stats().cache_hit);
    compile(&first);
    first.save_pipeline_cache();
    let whole = std::fs::read(&path).expect("the cache file is written");
    assert!(GpuContext::new(&opts).unwrap().pipeline_stats().cache_hit, "a whole file is read back");
    let mut flipped = whole.clone();
    *flipped.last_mut().unwrap() ^= 0x55;
    let damaged: [(&str, Vec<u8>); 5] = [
        ("empty", Vec::new()),
        ("truncated header", whole[..10].to_vec()),
        ("truncated data", whole[..whole.len() - 1].to_vec()),
        ("flipped", flipped),
        ("foreign", b"\x7fELF this is some other program's file, long enough for a header".to_vec()),
    ];
    for (what, bytes) in damaged {
        std::fs::write(&path, &bytes).unwrap();
        let ctx = GpuContext::new(&opts).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(!ctx.pipeline_stats().cache_hit, "{what} file was taken");
        compile(&ctx);
        ctx.save_pipeline_cache();
        assert!(GpuContext::new(&opts).unwrap().pipeline_stats().cache_hit, "{what}: not rebuilt");
    }
    // Two writers at once: each renames a whole temporary file over the other's.
    std::fs::remove_file(&path).unwrap();
    let (a, b) = (GpuContext::new(&opts).unwrap(), GpuContext::new(&opts).unwrap());
    compile(&a);
    compile(&b);
    std::thread::scope(|s| {
        s.spawn(|| a.save_pipeline_cache());
        s.spawn(|| b.save_pipeline_cache());
    });
    assert!(GpuContext::new(&opts).unwrap().pipeline_stats().cache_hit, "concurrent writers left a damaged file");
    let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok()).filter(|e| e.path() != path).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
