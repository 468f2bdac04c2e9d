//! Byte-exact check of `preprocess::resize_bicubic` against Pillow's `resize(size, BICUBIC)`
//! on the `resize.<name>.input` / `resize.<name>.output` cases of
//! `tests/fixtures/resize.safetensors` (format: docs/fixtures.md). Any differing byte fails:
//! the model was trained on Pillow output.

use robouniview::preprocess::{resize_bicubic, RgbImage};
use safetensors::{Dtype, SafeTensors};
use std::path::PathBuf;

fn fixture_path() -> PathBuf {
    match std::env::var_os("ROBOUNIVIEW_RESIZE_FIXTURE") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/resize.safetensors"),
    }
}

/// Checks dtype and `[H, W, 3]` shape; returns (width, height, bytes).
fn rgb<'a>(st: &'a SafeTensors<'a>, key: &str) -> Result<(usize, usize, &'a [u8]), String> {
    let t = st.tensor(key).map_err(|e| format!("{key}: {e}"))?;
    if t.dtype() != Dtype::U8 {
        return Err(format!("{key}: dtype {:?}, expected U8", t.dtype()));
    }
    match *t.shape() {
        [h, w, 3] => Ok((w, h, t.data())),
        ref s => Err(format!("{key}: shape {s:?}, expected [H, W, 3]")),
    }
}

#[test]
fn resize_matches_pillow_byte_for_byte() {
    let path = fixture_path();
    let bytes = std::fs::read(&path).unwrap_or_else(|e| {
        panic!("missing resize fixture {}: {e} (write it with reference/make_fixtures.py, see docs/fixtures.md)", path.display())
    });
    let st = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{}: not a safetensors file: {e}", path.display()));

    let mut names: Vec<String> =
        st.names().into_iter().filter_map(|k| k.strip_prefix("resize.")?.strip_suffix(".input").map(str::to_string)).collect();
    names.sort();
    assert!(!names.is_empty(), "{}: no resize.<name>.input tensors", path.display());

    let mut failures = Vec::new();
    for name in &names {
        let result = (|| -> Result<(), String> {
            let (w, h, input) = rgb(&st, &format!("resize.{name}.input"))?;
            let (ow, oh, expected) = rgb(&st, &format!("resize.{name}.output"))?;
            let img = RgbImage::new(name, w, h, input).map_err(|e| e.to_string())?;
            let got = resize_bicubic(&img, ow, oh);
            if got.len() != expected.len() {
                return Err(format!("{w}x{h}->{ow}x{oh}: output has {} bytes, expected {}", got.len(), expected.len()));
            }
            let mut diff = got.iter().zip(expected).enumerate().filter(|(_, (g, e))| g != e);
            if let Some((i, (g, e))) = diff.next() {
                let count = 1 + diff.count();
                let (px, c) = (i / 3, i % 3);
                return Err(format!(
                    "{w}x{h}->{ow}x{oh}: {count} of {} bytes differ; first at y={} x={} channel {c}: got {g}, Pillow {e}",
                    expected.len(),
                    px / ow,
                    px % ow
                ));
            }
            Ok(())
        })();
        match result {
            Ok(()) => eprintln!("resize.{name}: exact"),
            Err(msg) => failures.push(format!("resize.{name}: {msg}")),
        }
    }
    assert!(failures.is_empty(), "{} of {} resize cases differ from Pillow:\n{}", failures.len(), names.len(), failures.join("\n"));
}
