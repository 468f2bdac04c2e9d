//! Several robots on one policy (`PolicyOptions::max_robots`): the committed tiny episode
//! replayed by three robots at once, interleaved and offset, gives each robot exactly the actions
//! it gets alone. Tolerance: bit-identical (the same kernels on the same inputs, and a parked
//! history is copied byte for byte; tests/it/policy_api.rs asserts two runs bit-identical). One
//! robot's bad input in a batch is that robot's error only and leaves its history as it was.
//!
//! Batched (`PolicyOptions::max_batch`): 1 to 4 robots with different instructions (prompts of
//! different lengths, so the decoder pads) and calibrations, in one submission per round, get
//! the actions each gets alone within [`BATCH_REL_TOL`], with identical gripper decisions.
use crate::common;

use common::repo_path;
use robouniview::error::Error;
use robouniview::policy::{Policy, PolicyOptions};
use robouniview_cli::episode::{Episode, RecordedStep};

fn load(max_robots: usize) -> Policy {
    load_batched(max_robots, 1)
}

fn load_batched(max_robots: usize, max_batch: usize) -> Policy {
    let options = PolicyOptions { max_robots, max_batch, ..Default::default() };
    Policy::load(&repo_path("tests/fixtures/policy_tiny.safetensors"), None, &options).expect("tiny policy loads")
}

fn episode() -> Episode {
    Episode::open(&repo_path("tests/fixtures/episode_tiny.safetensors")).expect("episode opens")
}

/// The episode's first `steps` steps through `Policy::step` on a one-robot policy: (arm +
/// gripper, gripper_prob).
fn alone(ep: &Episode, steps: usize) -> Vec<([f32; 7], f32)> {
    let mut p = load(1);
    (0..steps)
        .map(|s| {
            let st = ep.step(s).unwrap();
            if st.reset {
                p.reset();
            }
            let a = p.step(&st.observation().unwrap()).unwrap();
            (a.as_array(), a.gripper_prob)
        })
        .collect()
}

#[test]
fn interleaved_robots_get_their_actions_alone() {
    let ep = episode();
    assert!(ep.steps > 12, "the episode must pass the 12-step window to test the shifted history");
    let want = alone(&ep, ep.steps);
    let steps: Vec<_> = (0..ep.steps).map(|s| ep.step(s).unwrap()).collect();
    let mut p = load(3);
    assert_eq!(p.max_robots(), 3);
    // Robot 2 starts 7 steps after robots 0 and 1; every round is one batch, in an order that
    // changes each round, with robot 1 stepped on its own (step_robot) every third round.
    let offset = [0usize, 0, 7];
    let mut got: Vec<Vec<([f32; 7], f32)>> = vec![Vec::new(); 3];
    for round in 0..ep.steps + offset[2] {
        let order: Vec<usize> = if round % 2 == 0 { vec![0, 1, 2] } else { vec![2, 0, 1] };
        let mut batch = Vec::new();
        for &r in &order {
            let Some(s) = round.checked_sub(offset[r]).filter(|&s| s < ep.steps) else { continue };
            if steps[s].reset {
                p.reset_robot(r).unwrap();
            }
            if r == 1 && round % 3 == 0 {
                let a = p.step_robot(1, &steps[s].observation().unwrap()).unwrap();
                got[1].push((a.as_array(), a.gripper_prob));
            } else {
                batch.push((r, steps[s].observation().unwrap()));
            }
        }
        let robots: Vec<usize> = batch.iter().map(|(r, _)| *r).collect();
        for (r, result) in robots.into_iter().zip(p.step_batch(&batch)) {
            let a = result.unwrap_or_else(|e| panic!("robot {r}, round {round}: {e}"));
            got[r].push((a.as_array(), a.gripper_prob));
        }
    }
    for (r, actions) in got.iter().enumerate() {
        assert_eq!(actions.len(), ep.steps, "robot {r}");
        for (s, (g, w)) in actions.iter().zip(&want).enumerate() {
            assert_eq!(g, w, "robot {r}, step {s}: interleaved {g:?}, alone {w:?}");
        }
    }
}

#[test]
fn a_bad_robot_in_a_batch_fails_alone() {
    let ep = episode();
    // The two steps compared below.
    let want = alone(&ep, 2);
    let st = [ep.step(0).unwrap(), ep.step(1).unwrap()];
    let mut p = load(2);
    let good = st[0].observation().unwrap();
    let mut bad = st[0].observation().unwrap();
    let short = [0f32; 7];
    bad.robot_obs = &short;
    let results = p.step_batch(&[(0, good), (1, bad), (5, st[0].observation().unwrap())]);
    assert_eq!((results[0].as_ref().unwrap().as_array(), results[0].as_ref().unwrap().gripper_prob), want[0]);
    let e = results[1].as_ref().unwrap_err().to_string();
    assert!(e.contains("robot state"), "{e}");
    let e = results[2].as_ref().unwrap_err().to_string();
    assert!(e.contains("robot") && e.contains('5'), "{e}");
    // The failed robot's history is as it was: its next step is its first.
    assert_eq!((p.robot_steps(0), p.robot_steps(1)), (1, 0));
    let results = p.step_batch(&[(1, st[0].observation().unwrap()), (0, st[1].observation().unwrap())]);
    let a: Vec<_> = results.into_iter().map(|r| r.unwrap()).map(|a| (a.as_array(), a.gripper_prob)).collect();
    assert_eq!(a, vec![want[0], want[1]]);
    // A reset clears that robot only.
    p.reset_robot(1).unwrap();
    assert_eq!((p.robot_steps(0), p.robot_steps(1)), (2, 0));
    assert!(p.reset_robot(2).unwrap_err().to_string().contains("robot"));
}

/// Batched against alone: the decoder's matmuls run over every robot's rows at once (another M,
/// so other row tiles of the matmul kernels, whose code the compiler may contract differently),
/// f32 rounding of order 1e-7 per value, which the decoder, the 12-step LSTM and the heads carry
/// into the action; a robot reading another's media, rows or history is off by order 1.
/// Relative to the action: the largest difference over its 6 arm values and the gripper
/// probability, divided by the largest of those values alone (an arm value near 0 carries the
/// absolute rounding of its tanh input, so per value it can be 1e-5 of itself and more).
const BATCH_REL_TOL: f32 = 1e-5;

fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    let diff = got.iter().zip(want).map(|(g, w)| (g - w).abs()).fold(0.0, f32::max);
    diff / want.iter().map(|w| w.abs()).fold(f32::MIN_POSITIVE, f32::max)
}

/// (arm values, gripper probability) of an action as one vector.
fn values(a: &([f32; 7], f32)) -> Vec<f32> {
    let mut v = a.0[..6].to_vec();
    v.push(a.1);
    v
}

/// Robot `r`'s version of a recorded step: its own instruction (r extra words: a longer prompt)
/// and its static camera moved `r` centimetres along x, its gripper camera `r` millimetres
/// along y (each robot's UVFormer reads its own calibrations and its own cameras' ViT tokens).
fn variant(mut st: RecordedStep, r: usize) -> RecordedStep {
    let words = ["slowly", "and", "then", "carefully"];
    for w in &words[..r] {
        st.instruction.push(' ');
        st.instruction.push_str(w);
    }
    st.calib_static.extrinsic[0][3] += 0.01 * r as f64;
    st.calib_gripper.extrinsic[1][3] += 0.001 * r as f64;
    st
}

/// Robot `r`'s episode through `Policy::step` alone, on `p` (a one-robot policy, reset first):
/// (arm + gripper, gripper_prob) per step, skipping the steps in `fail` (errors when batched,
/// which do not advance the history; a reset at such a step still happens).
fn alone_variant(p: &mut Policy, ep: &Episode, r: usize, fail: &[usize]) -> Vec<([f32; 7], f32)> {
    p.reset();
    let mut out = Vec::new();
    for s in 0..ep.steps {
        let st = variant(ep.step(s).unwrap(), r);
        if st.reset {
            p.reset();
        }
        if !fail.contains(&s) {
            let a = p.step(&st.observation().unwrap()).unwrap();
            out.push((a.as_array(), a.gripper_prob));
        }
    }
    out
}

#[test]
fn batched_robots_get_their_actions_alone() {
    let ep = episode();
    let mut one = load(1);
    let prompts: Vec<usize> = (0..4).map(|r| one.tokenize(&variant(ep.step(0).unwrap(), r).instruction).unwrap().len()).collect();
    assert!(prompts.windows(2).all(|w| w[0] < w[1]), "prompt lengths {prompts:?} must differ");
    let want: Vec<_> = (0..4).map(|r| alone_variant(&mut one, &ep, r, &[])).collect();
    let steps: Vec<Vec<RecordedStep>> = (0..4).map(|r| (0..ep.steps).map(|s| variant(ep.step(s).unwrap(), r)).collect()).collect();
    let mut p = load_batched(4, 4);
    assert_eq!(p.max_batch(), 4);
    let mut worst = 0f32;
    for robots in 1..=4 {
        for r in 0..4 {
            p.reset_robot(r).unwrap();
        }
        // Robot r starts 3r steps late: batches of every size from 1 to `robots`, resets of one
        // robot while the others go on, and histories past the 12-step window.
        let offset = |r: usize| 3 * r;
        let mut got: Vec<Vec<([f32; 7], f32)>> = vec![Vec::new(); robots];
        for round in 0..ep.steps + offset(robots - 1) {
            let mut batch = Vec::new();
            for (r, episode) in steps.iter().enumerate().take(robots) {
                let Some(s) = round.checked_sub(offset(r)).filter(|&s| s < ep.steps) else { continue };
                if episode[s].reset {
                    p.reset_robot(r).unwrap();
                    assert_eq!(p.robot_steps(r), 0);
                }
                batch.push((r, episode[s].observation().unwrap()));
            }
            let ids: Vec<usize> = batch.iter().map(|(r, _)| *r).collect();
            for (r, result) in ids.into_iter().zip(p.step_batch(&batch)) {
                let a = result.unwrap_or_else(|e| panic!("{robots} robots, robot {r}, round {round}: {e}"));
                got[r].push((a.as_array(), a.gripper_prob));
                let s = round - offset(r);
                let since_reset = s - (0..=s).rev().find(|&k| steps[r][k].reset).unwrap_or(0);
                assert_eq!(p.robot_steps(r), since_reset + 1, "{robots} robots, robot {r}, step {s}: history length");
            }
        }
        for (r, actions) in got.iter().enumerate() {
            assert_eq!(actions.len(), ep.steps, "robot {r}");
            for (s, (g, w)) in actions.iter().zip(&want[r]).enumerate() {
                let e = rel_err(&values(g), &values(w));
                worst = worst.max(e);
                assert!(e <= BATCH_REL_TOL, "{robots} robots, robot {r}, step {s}: batched {g:?}, alone {w:?} (rel {e:e})");
                assert_eq!(g.0[6], w.0[6], "{robots} robots, robot {r}, step {s}: gripper decision");
            }
        }
    }
    eprintln!("batched vs alone: largest relative difference {worst:e}");
}

#[test]
fn a_bad_or_non_finite_robot_in_a_batch_fails_alone() {
    let ep = episode();
    let fail = [4usize, 14];
    let mut one = load(1);
    let want: Vec<_> = (0..2).map(|r| alone_variant(&mut one, &ep, r, if r == 1 { &fail } else { &[] })).collect();
    let mut p = load_batched(3, 3);
    let mut got: Vec<Vec<([f32; 7], f32)>> = vec![Vec::new(); 2];
    let short = [0f32; 7];
    // A finite but absurd arm state overflows the state embedding: robot 1's LSTM input.
    let mut absurd = [0f32; 15];
    absurd[..6].fill(3e38);
    for s in 0..ep.steps {
        let st: Vec<RecordedStep> = (0..2).map(|r| variant(ep.step(s).unwrap(), r)).collect();
        for (r, st) in st.iter().enumerate() {
            if st.reset {
                p.reset_robot(r).unwrap();
            }
        }
        let mut one = st[1].observation().unwrap();
        if fail.contains(&s) {
            one.robot_obs = &absurd;
        }
        let mut bad = st[0].observation().unwrap();
        bad.robot_obs = &short;
        let before = p.robot_steps(1);
        let results = p.step_batch(&[(0, st[0].observation().unwrap()), (2, bad), (1, one), (7, st[0].observation().unwrap())]);
        let e = results[1].as_ref().unwrap_err().to_string();
        assert!(e.contains("robot state"), "{e}");
        let e = results[3].as_ref().unwrap_err().to_string();
        assert!(e.contains("robot") && e.contains('7'), "{e}");
        assert_eq!(p.robot_steps(2), 0, "a rejected robot's history advanced");
        let a = results[0].as_ref().unwrap_or_else(|e| panic!("robot 0, step {s}: {e}"));
        got[0].push((a.as_array(), a.gripper_prob));
        if fail.contains(&s) {
            match &results[2] {
                Err(Error::NonFiniteStep { stage, .. }) => assert!(stage.starts_with("LSTM input"), "{stage}"),
                other => panic!("robot 1, step {s}: {other:?}"),
            }
            assert_eq!(p.robot_steps(1), before, "a failed step advanced robot 1's history");
        } else {
            let a = results[2].as_ref().unwrap_or_else(|e| panic!("robot 1, step {s}: {e}"));
            got[1].push((a.as_array(), a.gripper_prob));
        }
    }
    for r in 0..2 {
        assert_eq!(got[r].len(), want[r].len(), "robot {r}");
        for (s, (g, w)) in got[r].iter().zip(&want[r]).enumerate() {
            let e = rel_err(&values(g), &values(w));
            assert!(e <= BATCH_REL_TOL, "robot {r}, step {s}: batched {g:?}, alone {w:?} (rel {e:e})");
            assert_eq!(g.0[6], w.0[6], "robot {r}, step {s}: gripper decision");
        }
    }
}
