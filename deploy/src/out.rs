//! What every command prints through: stdout, and the wording of counts.
//!
//! The rule for an output that cannot be written: a reader that went away (`EPIPE`, as
//! `cedm ... | head` closes its end once it has its lines) had what it wanted, so that is no
//! error and nothing is said; a stdout that was never open (`cedm ... >&-`, `EBADF`) received
//! nothing of the output, so the command fails, saying so. Rust's runtime hides the second case
//! (before `main` it opens /dev/null on a closed stdout, and its stdout ignores `EBADF`), so
//! whether fd 1 was open is recorded before Rust's runtime starts, by a function in
//! `.init_array` (Linux; elsewhere stdout is taken to be open).

use std::io::Write as _;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Result, bail};

/// Whether fd 1 was closed when the process started.
static STDOUT_CLOSED_AT_START: AtomicBool = AtomicBool::new(false);

/// Run by the C runtime before `main`, so before Rust's runtime reopens a closed stdout.
#[cfg(target_os = "linux")]
#[used]
#[unsafe(link_section = ".init_array")]
static RECORD_STDOUT: extern "C" fn() = record_stdout;

#[cfg(target_os = "linux")]
extern "C" fn record_stdout() {
    // SAFETY: F_GETFD reads the flags of a descriptor number; it touches no memory, and fails
    // (-1, EBADF) only where fd 1 is not open
    let closed = unsafe { libc::fcntl(1, libc::F_GETFD) } == -1;
    STDOUT_CLOSED_AT_START.store(closed, Ordering::Relaxed);
}

/// An error where stdout was closed at start (`>&-`): a command whose output is its result
/// calls this before its work where it can (`serve --stdio`), and [`emit`] calls it always.
pub fn stdout_is_open() -> Result<()> {
    if STDOUT_CLOSED_AT_START.load(Ordering::Relaxed) {
        bail!(
            "stdout is closed (the command was started with >&-), so its output cannot be \
             written; give it an open stdout (> FILE, or > /dev/null to discard the output)"
        );
    }
    Ok(())
}

/// Write to stdout (a newline added if `text` lacks one). A closed pipe (`| head`) is not an
/// error; a closed stdout (`>&-`) is (the module's rule).
pub fn emit(text: &str) -> Result<()> {
    stdout_is_open()?;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| {
        if text.ends_with('\n') {
            Ok(())
        } else {
            out.write_all(b"\n")
        }
    }) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

/// `value` as pretty JSON on stdout.
pub fn emit_json(value: &impl serde::Serialize) -> Result<()> {
    emit(&serde_json::to_string_pretty(value)?)
}

/// `n` and its noun, singular for one: "1 episode", "3 episodes".
pub fn count(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}
