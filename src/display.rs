//! The terminal display: progress bars on a terminal, plain lines in a log (CI, files),
//! nothing but results and notes with `--quiet`. It is the binary's [`Observer`].

use std::io::IsTerminal;

use hvacrl_run::observe::{Observer, Progress};
use indicatif::{ProgressBar, ProgressStyle};

/// A progress bar (hidden when `quiet`).
pub fn bar(quiet: bool, len: u64, prefix: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(
            "{prefix:>18} [{elapsed_precise}] {bar:30} {pos}/{len} (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_prefix(prefix.to_string());
    b
}

/// The terminal: bars on stderr when it is one, status lines when it is not; notes on
/// stderr and results on stdout always.
#[derive(Clone, Copy, Debug)]
pub struct Terminal {
    /// No bars and no status lines.
    pub quiet: bool,
}

impl Observer for Terminal {
    fn progress(&self, what: &str, len: u64) -> Box<dyn Progress> {
        Box::new(Bar {
            bar: bar(self.quiet, len, what),
            tty: std::io::stderr().is_terminal(),
            quiet: self.quiet,
        })
    }

    fn say(&self, line: &str) {
        eprintln!("{line}");
    }

    fn result(&self, text: &str) {
        println!("{text}");
    }
}

struct Bar {
    bar: ProgressBar,
    tty: bool,
    quiet: bool,
}

impl Progress for Bar {
    fn set(&self, pos: u64) {
        self.bar.set_position(pos);
    }

    fn inc(&self, n: u64) {
        self.bar.inc(n);
    }

    fn message(&self, msg: String) {
        self.bar.set_message(msg);
    }

    fn event(&self, line: &str) {
        self.bar.println(line);
        if !self.tty || self.quiet {
            eprintln!("{line}");
        }
    }

    fn status(&self, line: &str) {
        if !self.tty && !self.quiet {
            eprintln!("{line}");
        }
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
