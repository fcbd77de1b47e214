//! Terminal output that meets a closed pipe quietly.
//!
//! `println!` panics when stdout is a pipe whose reader has gone (`husky run | head -1`,
//! `x=$(husky status | true)`): Rust ignores SIGPIPE, so the write fails with EPIPE and the
//! macro turns that into a panic, and the panic message then fails on a closed stderr too (an
//! abort, exit 134). Every line the `husky` binary prints goes through [`outln!`](crate::outln),
//! [`out!`](crate::out), [`errln!`](crate::errln) or [`err!`](crate::err) instead: a failed write
//! marks that stream closed, later writes to it are dropped, and the command carries on:
//! one-shot commands finish and exit with their usual code; `husky top` stops at once (exit 0,
//! nobody is reading); `husky run` finishes its scenario, recording and summary.json (the run
//! is the product, the terminal only shows it; Ctrl-C is how to stop it early). The tracing
//! layer already ignores write errors.
//!
//! Output whose loss is an error (`husky check-config --print > file` on a full disk) uses
//! [`write_stdout`], which reports the error and treats EPIPE as "nobody wants the rest".

use std::fmt;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

static STDOUT_CLOSED: AtomicBool = AtomicBool::new(false);
static STDERR_CLOSED: AtomicBool = AtomicBool::new(false);

/// True once a write to stdout has failed (the reader has gone).
pub fn stdout_closed() -> bool {
    STDOUT_CLOSED.load(Ordering::Relaxed)
}

/// Writes to stdout and flushes; false (and every later call a no-op) once it has failed.
pub fn print_stdout(args: fmt::Arguments<'_>) -> bool {
    if stdout_closed() {
        return false;
    }
    if write_stdout(args).is_err() {
        STDOUT_CLOSED.store(true, Ordering::Relaxed);
        return false;
    }
    true
}

/// Writes to stderr; false (and every later call a no-op) once it has failed.
pub fn print_stderr(args: fmt::Arguments<'_>) -> bool {
    if STDERR_CLOSED.load(Ordering::Relaxed) {
        return false;
    }
    let mut e = std::io::stderr().lock();
    if e.write_fmt(args).and_then(|()| e.flush()).is_err() {
        STDERR_CLOSED.store(true, Ordering::Relaxed);
        return false;
    }
    true
}

/// Writes to stdout and flushes, returning the error (EPIPE included) for the caller to judge.
pub fn write_stdout(args: fmt::Arguments<'_>) -> std::io::Result<()> {
    let mut o = std::io::stdout().lock();
    o.write_fmt(args).and_then(|()| o.flush())
}

/// True for the error a write gets when the reader of a pipe has gone.
pub fn is_broken_pipe(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::BrokenPipe
}

/// `println!` that never panics (see the module docs).
#[macro_export]
macro_rules! outln {
    () => {
        {
            let _ = $crate::out::print_stdout(format_args!("\n"));
        }
    };
    ($($arg:tt)*) => {
        {
            let _ = $crate::out::print_stdout(format_args!("{}\n", format_args!($($arg)*)));
        }
    };
}

/// `print!` that never panics (see the module docs).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {
        {
            let _ = $crate::out::print_stdout(format_args!($($arg)*));
        }
    };
}

/// `eprintln!` that never panics (see the module docs).
#[macro_export]
macro_rules! errln {
    () => {
        {
            let _ = $crate::out::print_stderr(format_args!("\n"));
        }
    };
    ($($arg:tt)*) => {
        {
            let _ = $crate::out::print_stderr(format_args!("{}\n", format_args!($($arg)*)));
        }
    };
}

/// `eprint!` that never panics (see the module docs).
#[macro_export]
macro_rules! err {
    ($($arg:tt)*) => {
        {
            let _ = $crate::out::print_stderr(format_args!($($arg)*));
        }
    };
}
