//! Shared by the fixture tests: the test device.
#![allow(dead_code)]

use robouniview::internals::gpu::{GpuContext, GpuOptions};

/// The default adapter (lavapipe in CI): the binary's shared device, as every policy loaded with
/// default options uses, so each kernel compiles once per test binary.
pub fn context() -> std::sync::Arc<GpuContext> {
    GpuContext::shared(&GpuOptions::default()).expect("a wgpu adapter")
}

/// A device of its own, for tests that count what a context allocates (other tests running
/// alongside would disturb the shared one's counts).
pub fn own_context() -> GpuContext {
    GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter")
}

/// A repository file (fixtures and the tiny tokenizer live at the workspace root).
pub fn repo_path(rel: &str) -> String {
    format!("{}/../../{rel}", env!("CARGO_MANIFEST_DIR"))
}

/// A safetensors file's tensors and metadata, owned, to write modified copies of fixtures.
pub struct Tensors {
    pub tensors: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>,
    pub metadata: std::collections::HashMap<String, String>,
}

impl Tensors {
    pub fn read(rel: &str) -> Self {
        Self::parse(&std::fs::read(repo_path(rel)).unwrap())
    }

    pub fn parse(bytes: &[u8]) -> Self {
        let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
        let mut tensors: Vec<_> = st.tensors().into_iter().map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec())).collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Self { tensors, metadata: meta.metadata().clone().unwrap_or_default() }
    }

    pub fn get_mut(&mut self, name: &str) -> &mut (String, safetensors::Dtype, Vec<usize>, Vec<u8>) {
        self.tensors.iter_mut().find(|t| t.0 == name).unwrap_or_else(|| panic!("no tensor {name}"))
    }

    /// Every f32 value of `name` set to `v`.
    pub fn fill_f32(&mut self, name: &str, v: f32) {
        let t = self.get_mut(name);
        assert_eq!(t.1, safetensors::Dtype::F32);
        for c in t.3.chunks_exact_mut(4) {
            c.copy_from_slice(&v.to_le_bytes());
        }
    }

    /// The configuration JSON with `section.field` set to `value` (a JSON literal).
    pub fn set_config(&mut self, section: &str, field: &str, value: &str) {
        let mut cfg: serde_json::Value = serde_json::from_str(&self.metadata["robouniview.config"]).unwrap();
        cfg[section][field] = serde_json::from_str(value).unwrap();
        self.metadata.insert("robouniview.config".into(), cfg.to_string());
    }

    pub fn bytes(&self) -> Vec<u8> {
        let views: Vec<(String, safetensors::tensor::TensorView)> =
            self.tensors.iter().map(|(n, d, s, b)| (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap())).collect();
        safetensors::serialize(views, Some(self.metadata.clone())).unwrap()
    }

    /// Written to a fresh file in this test process's temporary folder.
    pub fn write(&self, name: &str) -> String {
        let dir = std::env::temp_dir().join(format!("robouniview-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, self.bytes()).unwrap();
        path.display().to_string()
    }
}
