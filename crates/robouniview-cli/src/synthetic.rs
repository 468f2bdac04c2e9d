//! Synthetic inputs for benchmarks, the soak test and API tests: deterministic camera images and
//! the committed tiny tokenizer (used with synthetic weights, where no checkpoint is at hand).

/// The tokenizer used with synthetic weights (the committed tiny BPE; any prompt tokenises).
pub const TINY_TOKENIZER: &str = include_str!("../../../weights/tokenizer_tiny.json");

/// Deterministic test images of the camera sizes (smooth colour ramps with a pattern).
pub fn synthetic_image(w: usize, h: usize, seed: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            v.push(((x * 255) / w.max(1)) as u8);
            v.push(((y * 255) / h.max(1)) as u8);
            v.push((((x / 7 + y / 5 + seed) % 2) * 200 + 20) as u8);
        }
    }
    v
}
