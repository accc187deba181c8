//! How a run reports what it is doing: an [`Observer`] the caller passes in. The binary's
//! implementation draws progress bars on a terminal and prints plain lines into logs;
//! [`Silent`] shows nothing (tests, benchmarks, library callers).

/// Whoever watches a run.
pub trait Observer: Sync {
    /// Work of `len` units named `what` ("tuning the rule", "masked-dqn seed 0") starts.
    fn progress(&self, what: &str, len: u64) -> Box<dyn Progress>;
    /// A line for the user (the binary prints it on stderr).
    fn say(&self, line: &str);
    /// A result for the user's record, e.g. a table (the binary prints it on stdout).
    fn result(&self, text: &str);
}

/// One piece of work under way; dropped or [`Progress::finish`]ed when it is over.
pub trait Progress: Send + Sync {
    /// Units done so far.
    fn set(&self, pos: u64);
    /// `n` more units done.
    fn inc(&self, n: u64);
    /// What it is doing now (beside the bar).
    fn message(&self, msg: String);
    /// An event: above the bar where there is one, else on a line of its own; always shown.
    fn event(&self, line: &str);
    /// A status line for a display without a live bar (a log file, CI); a live bar shows
    /// the same through [`Progress::set`] and [`Progress::message`] and ignores it.
    fn status(&self, line: &str);
    /// The work is over: the bar goes away.
    fn finish(&self);
}

/// Shows nothing.
#[derive(Clone, Copy, Debug, Default)]
pub struct Silent;

impl Observer for Silent {
    fn progress(&self, _: &str, _: u64) -> Box<dyn Progress> {
        Box::new(Silent)
    }
    fn say(&self, _: &str) {}
    fn result(&self, _: &str) {}
}

impl Progress for Silent {
    fn set(&self, _: u64) {}
    fn inc(&self, _: u64) {}
    fn message(&self, _: String) {}
    fn event(&self, _: &str) {}
    fn status(&self, _: &str) {}
    fn finish(&self) {}
}
