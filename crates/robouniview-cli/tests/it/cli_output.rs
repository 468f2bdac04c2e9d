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

/// A weight file with one tensor no stage reads, as `name` (one per test: they run in parallel).
fn stray_weights(name: &str) -> String {
    let mut t = Tensors::read("tests/fixtures/policy_tiny.safetensors");
    t.tensors.push(("stray.tensor".into(), safetensors::Dtype::F32, vec![1], vec![0; 4]));
    t.write(name)
}

const STRAY_WARNING: &str = "warning: weight file has an unused tensor `stray.tensor`";

#[test]
fn a_closed_pipe_ends_quietly_and_a_full_disk_is_an_error() {
    let weights = stray_weights("stray_run.safetensors");
    // The commands that load the whole model run with `--kernels gpu`: on the software adapter
    // its kernels compile in a third of the default tier's time (each command is a process of
    // its own, which compiles them again), and how a command writes its output does not depend
    // on the kernels. `verify` and `bench` run on the default tier.
    let commands: &[&[&str]] = &[
        &["info"],
        &["verify", "tests/fixtures/vit_tiny.safetensors"],
        &["soak", "--steps", "2", "--every", "1", "--kernels", "gpu"],
        // The weight file with an unused tensor: `run` says so on standard error however its
        // output ends.
        &["run", "--weights", &weights, "--episode", "tests/fixtures/episode_tiny.safetensors", "--kernels", "gpu"],
        &["bench", "--matmul", "16x16x16", "--steps", "1", "--warmup", "0"],
    ];
    for args in commands {
        let said_unused = |e: &str| args[0] != "run" || e.contains(STRAY_WARNING);
        let o = run(args, closed_pipe());
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{args:?} into a closed pipe: {e}");
        assert!(!e.contains("panicked") && !e.contains("error"), "{args:?} into a closed pipe said: {e}");
        assert!(said_unused(&e), "{args:?}: {e}");

        let o = run(args, dev_full());
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?} into /dev/full: {e}");
        assert!(e.contains("error: writing standard output: No space left on device"), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        assert!(said_unused(&e), "{args:?}: {e}");
    }
}

/// `run`'s warning for the unused tensor is checked above, on its closed-pipe run (exit 0).
#[test]
fn unused_tensors_and_empty_stage_lists_are_said() {
    let weights = stray_weights("stray.safetensors");

    // `--kernels gpu`, as above (bench_counts runs this stage on the default tier).
    let o = run(&["bench", "--model", &weights, "--stage", "vit", "--steps", "1", "--warmup", "0", "--kernels", "gpu"], Stdio::null());
    assert!(o.status.success() && stderr(&o).contains(STRAY_WARNING), "bench: {}", stderr(&o));

    let o = run(&["verify", &weights], Stdio::piped());
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && out.contains(&format!("  {STRAY_WARNING}")) && out.contains("ok   weights (177 tensors)"),
        "verify: {out}"
    );

    let o = run(&["bench", "--model", "tiny", "--stage", ","], Stdio::null());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("error: --stage: names no stage"), "{}", stderr(&o));
}
