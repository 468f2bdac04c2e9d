//! The command's standard output and standard error, written without panicking.
//!
//! [`outln!`](crate::outln) writes a line to standard output and returns the error from the
//! enclosing function when the write fails; [`exit_for`] turns that error into the exit: a
//! closed pipe (`robouniview info | head -1`) ends the command quietly with exit 0, any other
//! write error (a full disk) is reported with exit 1. [`errln!`](crate::errln) writes to
//! standard error and ignores failures: there is nowhere left to report them.

use std::fmt;
use std::io::Write;
use std::process::ExitCode;

use robouniview::error::{Error, Result};

/// What a failed write to standard output is reported as.
pub const STDOUT: &str = "writing standard output";

/// Write `args` and a newline to standard output, flushed, so a failure surfaces at this line.
pub fn line(args: fmt::Arguments) -> Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(args).and_then(|()| out.write_all(b"\n")).and_then(|()| out.flush()).map_err(stdout_error)
}

/// Write `text` as it is (no newline added) to standard output, flushed.
pub fn text(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes()).and_then(|()| out.flush()).map_err(stdout_error)
}

fn stdout_error(source: std::io::Error) -> Error {
    Error::Io { path: STDOUT.into(), source }
}

/// Write `args` and a newline to standard error; a failure is ignored.
pub fn eline(args: fmt::Arguments) {
    let mut err = std::io::stderr().lock();
    let _ = err.write_fmt(args).and_then(|()| err.write_all(b"\n"));
}

/// The exit of a command that failed with `e`: 0, silently, when standard output was closed
/// (the reader has all it wanted); 1 for any other failed write to standard output; 2 for every
/// other error. Errors other than a closed pipe are reported on standard error.
pub fn exit_for(e: &Error) -> ExitCode {
    match e {
        Error::Io { path, source } if path == STDOUT && source.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
        Error::Io { path, .. } if path == STDOUT => {
            eline(format_args!("error: {e}"));
            ExitCode::from(1)
        }
        _ => {
            eline(format_args!("error: {e}"));
            ExitCode::from(2)
        }
    }
}

/// `println!` that returns the write error from the enclosing function (see the module docs).
#[macro_export]
macro_rules! outln {
    () => {
        $crate::output::line(format_args!(""))?
    };
    ($($arg:tt)*) => {
        $crate::output::line(format_args!($($arg)*))?
    };
}

/// `eprintln!` that never panics.
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {
        $crate::output::eline(format_args!($($arg)*))
    };
}
