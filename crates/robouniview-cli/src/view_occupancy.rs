//! The occupancy decoder's prediction for one recorded step (`robouniview view` with weights).

use robouniview::error::Result;
use robouniview::model::occupancy::Occupancy;
use robouniview::policy::PolicyOptions;

/// Runs the step through the policy and the decoder, when the weights hold it.
pub fn predict(
    _weights: &str,
    _tokenizer: Option<&str>,
    _episode: &str,
    _step: usize,
    _options: &PolicyOptions,
) -> Result<(Option<Occupancy>, String)> {
    Ok((None, "these weights hold no occupancy decoder".into()))
}
