//! A shortened long run (the full 10,000 steps: `robouniview soak`): after the first sample,
//! neither resident memory nor the GPU buffer count may grow.
use robouniview::internals::gpu::GpuOptions;
use robouniview_cli::soak::{soak, tiny_policy};

#[test]
fn no_growth_over_many_steps() {
    let mut p = tiny_policy(&GpuOptions::default()).unwrap();
    let samples = soak(&mut p, 120, 30, 50, |_| Ok(())).unwrap();
    let (first, last) = (samples.first().unwrap(), samples.last().unwrap());
    assert_eq!(first.gpu_buffers, last.gpu_buffers, "GPU buffers grew");
    // 8 MB covers allocator noise; a per-step leak large enough to matter shows up over a
    // 10,000-step soak, which `robouniview soak` runs.
    let growth = last.rss_bytes as i64 - first.rss_bytes as i64;
    assert!(growth < 8 << 20, "resident memory grew by {growth} bytes over {} steps", last.step - first.step);
}
