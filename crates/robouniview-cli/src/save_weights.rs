//! The synthetic weights written to a `.safetensors` file (`robouniview bench --save-weights`), so
//! that a load can be timed from disk as a real checkpoint is (`bench --model FILE`): every
//! tensor the configuration's load reads, f32 little-endian, with a weight file's metadata
//! (docs/weights.md: format, version, generator, seed, the configuration and the tokenizer). The tensors
//! are generated and written one at a time (the paper model is about 7 GB), into a temporary file
//! beside `path` that is renamed over it at the end, so a reader never sees half a file.

use std::io::Write;

use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::tensor_specs;
use robouniview::internals::weights::{Synthetic, WeightSource};
use robouniview::{Error, Result};

/// Write the weights of `cfg` drawn from `seed` (the values `bench --model paper|tiny --seed`
/// loads) to `path`; returns the file's size in bytes.
pub fn save_synthetic(cfg: &ModelConfig, seed: u64, tokenizer_json: &str, path: &str) -> Result<u64> {
    let io = |e: std::io::Error| Error::BadInput { what: "--save-weights".into(), message: format!("{path}: {e}") };
    let specs = tensor_specs(cfg)?;
    let mut header = serde_json::Map::new();
    // The metadata of a weight file (docs/weights.md), so `verify` and `Policy::load` treat it as one.
    let mut metadata = serde_json::Map::new();
    metadata.insert("robouniview.format".into(), "weights".into());
    metadata.insert("robouniview.version".into(), "1".into());
    metadata.insert("robouniview.generator".into(), "robouniview bench --save-weights (synthetic weights)".into());
    metadata.insert("robouniview.seed".into(), seed.to_string().into());
    metadata.insert("robouniview.config".into(), cfg.to_json().into());
    metadata.insert("robouniview.tokenizer".into(), tokenizer_json.into());
    header.insert("__metadata__".into(), metadata.into());
    let mut offset = 0u64;
    for s in &specs {
        let end = offset + s.numel() as u64 * 4;
        header.insert(s.name.clone(), serde_json::json!({ "dtype": "F32", "shape": s.shape, "data_offsets": [offset, end] }));
        offset = end;
    }
    // The header is padded with spaces to a multiple of 8 bytes, as the format recommends.
    let mut json = serde_json::Value::Object(header).to_string().into_bytes();
    json.resize(json.len().next_multiple_of(8), b' ');
    let tmp = format!("{path}.tmp-{}", std::process::id());
    let written = (|| -> Result<()> {
        let mut out = std::io::BufWriter::with_capacity(1 << 22, std::fs::File::create(&tmp).map_err(io)?);
        out.write_all(&(json.len() as u64).to_le_bytes()).map_err(io)?;
        out.write_all(&json).map_err(io)?;
        let source = Synthetic { seed };
        for (i, s) in specs.iter().enumerate() {
            let values = source.load(s)?;
            let mut bytes = Vec::with_capacity(values.len() * 4);
            for v in values {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            out.write_all(&bytes).map_err(io)?;
            if (i + 1) % 64 == 0 || i + 1 == specs.len() {
                eprintln!("save-weights: {}/{} tensors", i + 1, specs.len());
            }
        }
        out.into_inner().map_err(|e| io(e.into_error()))?.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    Ok(8 + json.len() as u64 + offset)
}
