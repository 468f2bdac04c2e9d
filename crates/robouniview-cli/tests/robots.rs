//! Several robots on one policy (`PolicyOptions::max_robots`): the committed tiny episode
//! replayed by three robots at once, interleaved and offset, gives each robot exactly the actions
//! it gets alone. Tolerance: bit-identical (the same kernels on the same inputs, and a parked
//! history is copied byte for byte; tests/policy_api.rs asserts two runs bit-identical). One
//! robot's bad input in a batch is that robot's error only and leaves its history as it was.
mod common;

use common::repo_path;
use robouniview::policy::{Policy, PolicyOptions};
use robouniview_cli::episode::Episode;

fn load(max_robots: usize) -> Policy {
    let options = PolicyOptions { max_robots, ..Default::default() };
    Policy::load(&repo_path("tests/fixtures/policy_tiny.safetensors"), None, &options).expect("tiny policy loads")
}

fn episode() -> Episode {
    Episode::open(&repo_path("tests/fixtures/episode_tiny.safetensors")).expect("episode opens")
}

/// The episode through `Policy::step` on a one-robot policy: (arm + gripper, gripper_prob).
fn alone(ep: &Episode) -> Vec<([f32; 7], f32)> {
    let mut p = load(1);
    (0..ep.steps)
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
    let want = alone(&ep);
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
    let want = alone(&ep);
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
