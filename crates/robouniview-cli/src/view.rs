//! `robouniview view`: the picture of one recorded step (`robouniview::view`), written as PNG.
//! With `--calib-only` (or without weights) only the calibrations and images are read, so a new
//! camera can be checked before any model exists; with weights that hold the occupancy
//! decoder, the step runs through the policy and the decoder's prediction is drawn too.

use std::path::Path;

use robouniview::error::{Error, Result};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::occupancy::Occupancy;
use robouniview::internals::model::reference_points::GridConfig;
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::PolicyOptions;
use robouniview::preprocess::RgbImage;
use robouniview::view::{self, Canvas, ViewCamera, ViewInput};

use crate::episode::Episode;

pub struct ViewRequest<'a> {
    pub episode: &'a str,
    pub step: usize,
    pub weights: Option<&'a str>,
    /// The occupancy decoder's file when `weights` does not hold it.
    pub occupancy_weights: Option<&'a str>,
    pub tokenizer: Option<&'a str>,
    /// Calibrations and images only: no model is loaded, even when `weights` is given (its
    /// configuration still chooses the grid).
    pub calib_only: bool,
    pub options: PolicyOptions,
}

/// What was drawn, for the command's summary.
pub struct ViewReport {
    pub canvas: Canvas,
    pub coverage: Vec<(String, view::CameraCoverage)>,
    pub occupancy: Option<Occupancy>,
    pub note: String,
}

fn file_name(p: &str) -> String {
    Path::new(p).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| p.to_string())
}

/// The workspace grid: from the weights' configuration when given, else the paper's.
fn grid(weights: Option<&str>) -> Result<GridConfig> {
    match weights {
        Some(w) => {
            let cfg = ModelConfig::from_file(&SafetensorsFile::open(w)?)?;
            let u = cfg.uvformer.ok_or_else(|| Error::Config(format!("{w}: the configuration has no uvformer section (no grid)")))?;
            Ok(u.grid_config())
        }
        None => Ok(GridConfig::default()),
    }
}

/// The occupancy decoder's prediction for the step, or why there is none.
fn occupancy(req: &ViewRequest) -> Result<(Option<Occupancy>, String)> {
    let Some(w) = req.weights else {
        return Ok((None, "no weights given: pass --weights with the occupancy decoder to see its prediction".into()));
    };
    if req.calib_only {
        return Ok((None, "--calib-only: no model was loaded (calibrations and images only)".into()));
    }
    crate::view_occupancy::predict(&crate::view_occupancy::OccupancyRequest {
        weights: w,
        occupancy_weights: req.occupancy_weights,
        tokenizer: req.tokenizer,
        episode: req.episode,
        step: req.step,
        options: &req.options,
    })
}

pub fn render(req: &ViewRequest) -> Result<ViewReport> {
    let ep = Episode::open(req.episode)?;
    if req.step >= ep.steps {
        return Err(Error::BadInput {
            what: "--step".into(),
            message: format!("{} is past the episode's last step ({} steps: 0..={})", req.step, ep.steps, ep.steps.saturating_sub(1)),
        });
    }
    let st = ep.step(req.step)?;
    let g = grid(req.weights)?;
    if req.occupancy_weights.is_some() && req.weights.is_none() {
        return Err(Error::BadInput {
            what: "--occupancy-weights".into(),
            message: "needs --weights (the model whose unified view it decodes)".into(),
        });
    }
    let (occ, note) = occupancy(req)?;
    let weights = match (req.weights, req.calib_only) {
        (None, _) => "no weights".to_string(),
        (Some(_), true) => "calibration only".to_string(),
        (Some(w), false) => match req.occupancy_weights {
            Some(o) => format!("weights {}, occupancy {}", file_name(w), file_name(o)),
            None => format!("weights {}", file_name(w)),
        },
    };
    let title = format!("robouniview view: {}, step {} of {}; {weights}", file_name(req.episode), req.step, ep.steps);
    let cams = [
        ViewCamera {
            role: "static",
            camera: &st.calib_static,
            image: RgbImage::new("static camera image", st.rgb_static.0, st.rgb_static.1, &st.rgb_static.2)?,
        },
        ViewCamera {
            role: "gripper",
            camera: &st.calib_gripper,
            image: RgbImage::new("gripper camera image", st.rgb_gripper.0, st.rgb_gripper.1, &st.rgb_gripper.2)?,
        },
    ];
    let input = ViewInput { title: &title, grid: &g, cameras: cams, occupancy: occ.as_ref(), occupancy_note: &note };
    let canvas = view::render(&input)?;
    let coverage = view::coverage(&g, &[&st.calib_static, &st.calib_gripper]);
    Ok(ViewReport { canvas, coverage: ["static", "gripper"].iter().map(|s| s.to_string()).zip(coverage).collect(), occupancy: occ, note })
}

/// Encode an RGB8 canvas as PNG (written under a temporary name, then renamed).
pub fn write_png(path: &str, c: &Canvas) -> Result<()> {
    let io = |source| Error::Io { path: path.to_string(), source };
    let tmp = format!("{path}.partial");
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), c.width as u32, c.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let fail = |e: png::EncodingError| Error::Format { path: path.to_string(), message: format!("PNG encoding: {e}") };
    let mut w = enc.write_header().map_err(fail)?;
    w.write_image_data(&c.rgb).map_err(fail)?;
    w.finish().map_err(fail)?;
    std::fs::rename(&tmp, path).map_err(io)
}
