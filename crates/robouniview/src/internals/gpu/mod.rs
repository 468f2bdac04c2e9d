//! Device ownership, buffers, recorded dispatch plans and the kernel sources.
mod context;
pub mod kernels;
mod plan;
mod tensor;

pub use context::{
    adapter_note, describe_adapter, list_adapters, AdapterKind, BackendChoice, GpuContext, GpuOptions, KernelTier, PipelineCacheDir,
    PipelineStats,
};
pub(crate) use plan::warm_up;
pub use plan::{groups_1d, Binding, Plan, PlanBuilder, PlanStats, Stage, StageCounts};
pub use tensor::{checked_numel, f32_bytes, GpuTensor, Readback};

/// `f(0)`, ..., `f(n - 1)` in order, computed on up to [`compile_threads`] threads (recording
/// plans: each compiles the pipelines it is the first to need, and compiles are what a load on
/// lavapipe spends its time on; checking a weight file's tensors). The first error, by index, is
/// the result.
pub(crate) fn in_parallel<T: Send>(n: usize, f: impl Fn(usize) -> crate::Result<T> + Sync) -> crate::Result<Vec<T>> {
    let threads = compile_threads().min(n.max(1));
    if threads <= 1 {
        return (0..n).map(f).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::Mutex::new(Vec::with_capacity(n));
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let r = f(i);
                if let Ok(mut d) = done.lock() {
                    d.push((i, r));
                }
            });
        }
    });
    let mut done = done.into_inner().unwrap_or_default();
    if done.len() != n {
        return Err(crate::Error::Gpu(format!("{} of {n} parallel tasks finished", done.len())));
    }
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

/// Threads a load uses to record plans and compile pipelines, and to check and convert large
/// weights: the machine's cores, at most 8 (`ROBOUNIVIEW_COMPILE_THREADS` overrides; 1 does
/// everything on the loading thread).
pub(crate) fn compile_threads() -> usize {
    if let Some(n) = std::env::var("ROBOUNIVIEW_COMPILE_THREADS").ok().and_then(|v| v.parse::<usize>().ok()) {
        return n.clamp(1, 64);
    }
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(8)
}
