//! The command's output when standard output goes away: a closed pipe (`robouniview info |
//! head -1`) ends each command quietly with exit 0, a full disk (`/dev/full`) is reported as
//! `error: writing standard output: ...` with exit 1, and nothing panics. Also what the command
//! says on standard error: unused tensors of a weight file (`run`, `bench`; `verify` says it on
//! standard output), and a `--stage` that names no stage.
use crate::common;

use std::process::{Command, Output, Stdio};

use common::{repo_path, Tensors};

const BIN: &str = env!("CARGO_BIN_EXE_robouniview");

/// The write end of a pipe whose read end is already closed.
fn closed_pipe() -> Stdio {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    Stdio::from(writer)
}

fn dev_full() -> Stdio {
    Stdio::from(std::fs::File::options().write(true).open("/dev/full").expect("/dev/full"))
}

fn run(args: &[&str], stdout: Stdio) -> Output {
    Command::new(BIN).args(args).current_dir(repo_path("")).stdout(stdout).stderr(Stdio::piped()).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_closed_pipe_ends_quietly_and_a_full_disk_is_an_error() {
    let commands: &[&[&str]] = &[
        &["info"],
        &["verify", "tests/fixtures/vit_tiny.safetensors"],
        &["soak", "--steps", "2", "--every", "1"],
        &["run", "--weights", "tests/fixtures/policy_tiny.safetensors", "--episode", "tests/fixtures/episode_tiny.safetensors"],
        &["bench", "--matmul", "16x16x16", "--steps", "1", "--warmup", "0"],
    ];
    for args in commands {
        let o = run(args, closed_pipe());
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{args:?} into a closed pipe: {e}");
        assert!(!e.contains("panicked") && !e.contains("error"), "{args:?} into a closed pipe said: {e}");

        let o = run(args, dev_full());
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?} into /dev/full: {e}");
        assert!(e.contains("error: writing standard output: No space left on device"), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{args:?}: {e}");
    }
}

#[test]
fn unused_tensors_and_empty_stage_lists_are_said() {
    let mut t = Tensors::read("tests/fixtures/policy_tiny.safetensors");
    t.tensors.push(("stray.tensor".into(), safetensors::Dtype::F32, vec![1], vec![0; 4]));
    let weights = t.write("stray.safetensors");
    let warning = "warning: weight file has an unused tensor `stray.tensor`";

    let o = run(&["run", "--weights", &weights, "--episode", "tests/fixtures/episode_tiny.safetensors"], Stdio::null());
    assert!(o.status.success() && stderr(&o).contains(warning), "run: {}", stderr(&o));

    let o = run(&["bench", "--model", &weights, "--stage", "vit", "--steps", "1", "--warmup", "0"], Stdio::null());
    assert!(o.status.success() && stderr(&o).contains(warning), "bench: {}", stderr(&o));

    let o = run(&["verify", &weights], Stdio::piped());
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains(&format!("  {warning}")) && out.contains("ok   weights (177 tensors)"), "verify: {out}");

    let o = run(&["bench", "--model", "tiny", "--stage", ","], Stdio::null());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("error: --stage: names no stage"), "{}", stderr(&o));
}
