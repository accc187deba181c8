//! A clean stop on SIGINT / SIGTERM: the first signal sets a flag that the training loops
//! read (they finish the current update, commit the replay and write a checkpoint); a
//! second one ends the process at once (exit status 130).

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    if REQUESTED.swap(true, Ordering::SeqCst) {
        // SAFETY: `_exit` is async-signal-safe; nothing is unwound or flushed.
        unsafe { libc::_exit(130) }
    }
}

/// From now on SIGINT and SIGTERM set the returned flag (a second one exits with 130).
pub fn catch() -> &'static AtomicBool {
    // SAFETY: the handler only touches an atomic and calls `_exit`, both async-signal-safe.
    unsafe {
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
    }
    &REQUESTED
}

/// Back to the default (a signal ends the process): for work after training, where
/// nothing is lost by stopping at once.
pub fn release() {
    // SAFETY: restoring the default dispositions; no Rust state depends on the handler.
    unsafe {
        libc::signal(libc::SIGTERM, libc::SIG_DFL);
        libc::signal(libc::SIGINT, libc::SIG_DFL);
    }
}

/// Whether a stop was asked for.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// A training run stopped by a signal after writing its checkpoint. `main` prints it and
/// exits with 130 (128 + SIGINT), as shells expect of an interrupted command.
#[derive(Debug)]
pub struct Interrupted {
    /// What was being trained ("masked-dqn seed 0").
    pub what: String,
    /// Its environment steps when it stopped (the checkpoint's), where known.
    pub env_steps: Option<u64>,
    /// The run's budget.
    pub total: u64,
    /// What the user can do next.
    pub next: Next,
}

/// What follows an interrupted run.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// `--resume` continues it (DQN).
    Resume,
    /// It starts over (PPO/A2C): the checkpoint is for evaluation.
    StartsOver,
    /// Training had finished: evaluate the run (its name).
    Evaluate(String),
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.env_steps {
            Some(n) => write!(
                f,
                "interrupted at step {n} of {} ({})",
                self.total, self.what
            )?,
            None => write!(f, "interrupted ({}, {} steps each)", self.what, self.total)?,
        }
        write!(f, "; the replay is committed and the checkpoint written")?;
        match &self.next {
            Next::Resume => write!(f, "; continue with `{}`", resume_command()),
            Next::StartsOver => write!(
                f,
                "; PPO and A2C do not resume (the checkpoint can be evaluated with `hvacrl eval`)"
            ),
            Next::Evaluate(run) => write!(f, "; evaluate with `hvacrl eval --run {run}`"),
        }
    }
}

impl std::error::Error for Interrupted {}

/// This process's command line with `--resume` (once).
pub fn resume_command() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        // The program as the user would type it.
        if let Some(name) = std::path::Path::new(first.as_str()).file_name() {
            *first = name.to_string_lossy().into_owned();
        }
    }
    if !args.iter().any(|a| a == "--resume") {
        args.push("--resume".into());
    }
    args.iter()
        .map(|a| {
            if a.is_empty()
                || a.contains(|c: char| c.is_whitespace() || "'\"$`\\|&;<>()*?".contains(c))
            {
                format!("'{}'", a.replace('\'', r"'\''"))
            } else {
                a.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_says_where_it_stopped_and_how_to_go_on() {
        let i = Interrupted {
            what: "masked-dqn seed 0".into(),
            env_steps: Some(1234),
            total: 100_000,
            next: Next::Resume,
        };
        let m = i.to_string();
        assert!(m.starts_with("interrupted at step 1234 of 100000"), "{m}");
        assert!(m.contains("--resume`"), "{m}");
        let pg = Interrupted {
            next: Next::StartsOver,
            ..i
        };
        assert!(pg.to_string().contains("do not resume"));
        assert_eq!(resume_command().matches("--resume").count(), 1);
    }
}
