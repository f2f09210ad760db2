//! Ctrl-C (SIGINT) and SIGTERM for the commands that run episodes (`rollout`, `eval`, `run`):
//! the first signal asks the loops to stop at the next step, so the command reports (and writes
//! `--json` for) what it finished, marked as interrupted, and exits 130; a second one exits 130
//! at once, for a loop that does not stop. `datagen`, whose work keeps nothing until it ends (its
//! dataset is written whole), says so and exits 130 at the first ([`exit_on_signal`]).
//!
//! `serve` has its own handling (it answers what was sent, then closes its sockets); it does
//! not call [`watch`].

use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use signal_hook::consts::{SIGINT, SIGTERM};

/// Set by the first SIGINT or SIGTERM after [`watch`].
static REQUESTED: AtomicBool = AtomicBool::new(false);

/// The exit status of a command ended by a signal, as a shell reports Ctrl-C (128 + SIGINT).
pub const EXIT_STATUS: u8 = 130;

/// Catch SIGINT and SIGTERM from here on (once per process; a second call adds nothing).
pub fn watch() -> Result<()> {
    static WATCHING: AtomicBool = AtomicBool::new(false);
    if WATCHING.swap(true, Ordering::SeqCst) {
        return Ok(());
    }
    for sig in [SIGINT, SIGTERM] {
        // the shutdown first: it fires only once the flag is set, by an earlier signal
        signal_hook::flag::register_conditional_shutdown(sig, EXIT_STATUS.into(), &REQUESTED)
            .and_then(|_| signal_hook::flag::register(sig, &REQUESTED))
            .with_context(|| format!("installing the handler of signal {sig}"))?;
    }
    Ok(())
}

/// For work that keeps nothing until it ends: a thread that, at the first signal, prints `what`
/// on stderr and ends the process with [`EXIT_STATUS`].
pub fn exit_on_signal(what: String) -> Result<()> {
    watch()?;
    std::thread::Builder::new()
        .name("cedm-interrupt".into())
        .spawn(move || {
            loop {
                if requested() {
                    eprintln!("{what}");
                    std::process::exit(EXIT_STATUS.into());
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        })
        .context("starting the signal watcher")?;
    Ok(())
}

/// Whether a signal asked the command to stop.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// What a command returns after it reported the episodes it finished before a signal: `main`
/// prints it and exits with [`EXIT_STATUS`].
#[derive(Debug)]
pub struct Interrupted {
    pub finished: usize,
    pub asked: usize,
    pub what: &'static str,
    /// What became of the work: "the report above covers those", "nothing was written".
    pub reported: &'static str,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "interrupted (SIGINT or SIGTERM) after {} of {} {}; {}",
            self.finished, self.asked, self.what, self.reported
        )
    }
}

impl std::error::Error for Interrupted {}
