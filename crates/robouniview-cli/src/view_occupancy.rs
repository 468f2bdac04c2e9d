//! The occupancy decoder's prediction for one recorded step (`robouniview view` with weights):
//! the step runs through the policy, then the decoder runs on that step's unified view (the
//! UVFormer output before the alignment layer).

use std::time::Instant;

use robouniview::error::{Error, Result};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::occupancy::{Occupancy, OccupancyConfig};
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::{Policy, PolicyOptions};

use crate::episode::Episode;

/// Where the decoder's tensors are and which step to run.
pub struct OccupancyRequest<'a> {
    pub weights: &'a str,
    /// A file holding the decoder when `weights` does not (a converted pre-training checkpoint).
    pub occupancy_weights: Option<&'a str>,
    pub tokenizer: Option<&'a str>,
    pub episode: &'a str,
    pub step: usize,
    pub options: &'a PolicyOptions,
}

/// The prediction and a line saying what ran, or None and why not.
pub fn predict(req: &OccupancyRequest) -> Result<(Option<Occupancy>, String)> {
    let occ_path = req.occupancy_weights.unwrap_or(req.weights);
    let occ_file = SafetensorsFile::open(occ_path)?;
    let cfg = ModelConfig::from_file(&SafetensorsFile::open(req.weights)?)?;
    let (Some(uv), width) = (cfg.uvformer.as_ref(), cfg.vision.width) else {
        return Err(Error::Config(format!("{}: the configuration has no uvformer section", req.weights)));
    };
    let Some(occ_cfg) = OccupancyConfig::from_file(&occ_file, &uv.grid_config())? else {
        return Ok((
            None,
            format!(
                "{occ_path} holds no occupancy decoder (Upsample2d_3d.*, occ_decoder.*): convert the pre-training checkpoint \
                 with it, or pass --occupancy-weights"
            ),
        ));
    };
    if occ_cfg.in_channels != width {
        return Err(Error::Config(format!(
            "{occ_path}: the occupancy decoder takes {}-wide tokens but the model's unified view is {width} wide",
            occ_cfg.in_channels
        )));
    }
    let ep = Episode::open(req.episode)?;
    let st = ep.step(req.step)?;
    let mut policy = Policy::load(req.weights, req.tokenizer, req.options)?;
    policy.step(&st.observation()?)?;
    policy.attach_occupancy(&occ_file, &occ_cfg)?;
    let t = Instant::now();
    let occ = policy.occupancy()?.ok_or_else(|| Error::Config("the occupancy decoder did not load".into()))?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let occupied = occ.data[..occ.z * occ.x * occ.y].iter().filter(|v| **v > 0.0).count();
    Ok((Some(occ), format!("decoder from {occ_path}: {occupied} voxels occupied, {ms:.0} ms (first run compiles its kernels)")))
}
