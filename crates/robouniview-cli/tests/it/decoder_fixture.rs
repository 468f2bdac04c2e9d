//! Decoder (MPT + gated cross-attention), max-pool, state embedding, LSTM window and heads over
//! a 20-step episode with a reset, against the PyTorch reference (`reference/make_decoder_fixtures.py`):
//! token ids exact, gripper decisions identical, floats at relative error <= 1e-4. Both hidden-state
//! variants (docs/model.md §6) are checked.
use crate::common;

use robouniview_cli::verify::verify_file;

#[test]
fn decoder_and_policy_head_match_pytorch_over_an_episode() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/decoder_tiny.safetensors");
    let ctx = common::context();
    let reports = verify_file(&ctx, path).expect("fixture runs");
    let stages: Vec<String> = reports.iter().map(|r| r.stage.split(' ').next().unwrap_or("").to_string()).collect();
    for want in
        ["token_ids", "hidden", "pooled", "feature", "lstm_out", "action.arm", "action.gripper", "gripper_prob", "hidden_final_norm"]
    {
        assert!(stages.iter().any(|s| s == want), "stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
    }
}

#[test]
fn tokenizer_prompt_is_not_padded_and_truncates_at_32() {
    let json = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../weights/tokenizer_tiny.json")).unwrap();
    let mut tok = robouniview::internals::tokenizer::PromptTokenizer::from_json(&json).unwrap();
    let short = tok.encode("  open the drawer\n").unwrap();
    assert_eq!(short.ids[0], tok.token_id("<image>").unwrap());
    assert_eq!(*short.ids.last().unwrap(), tok.token_id("<|endoftext|>").unwrap());
    assert!(short.truncated_from.is_none() && short.ids.len() < 32);
    let long = tok.encode(&"push the pink block to the left and then ".repeat(6)).unwrap();
    assert_eq!(long.ids.len(), 32);
    assert!(long.truncated_from.unwrap() > 32);
    // Whitespace only: the authors' code runs `<image><|endofchunk|><|endoftext|>`, and says so.
    let empty = tok.encode(" \t\n").unwrap();
    let special: Vec<u32> = ["<image>", "<|endofchunk|>", "<|endoftext|>"].iter().map(|t| tok.token_id(t).unwrap()).collect();
    assert_eq!(empty.ids, special);
    assert!(empty.empty_instruction && empty.truncated_from.is_none());
    let warnings = empty.warnings();
    assert!(
        warnings.len() == 1 && warnings[0].contains("instruction is empty") && warnings[0].contains("<image><|endofchunk|><|endoftext|>"),
        "{warnings:?}"
    );
    assert!(short.warnings().is_empty() && long.warnings().iter().any(|w| w.contains("truncated to 32")));
    assert_eq!(robouniview::internals::tokenizer::python_strip("\u{1c} a b \u{1f}"), "a b");
}
