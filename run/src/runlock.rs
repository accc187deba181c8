//! Run locks: at most one live holder per run directory and algorithm/seed, per pipeline
//! run id and per service name.
//!
//! A lock is an OS file lock (`flock`, through [`std::fs::File::try_lock`]) on a small file
//! that names its holder (pid, command line, start time). The kernel releases it when the
//! holder's last descriptor closes, which includes every way a process can die, so a crashed
//! run never blocks the next one and there is nothing to clean up by hand.
//!
//! A lock held by this process's parent counts as held by this process: `hvacrl train`
//! takes the locks of every seed it trains and then starts one `hvacrl train --seeds S`
//! child per seed (seeds side by side), which may go on under its parent's lock.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// One held lock; released when dropped (or when the process ends, however it ends).
#[derive(Debug)]
pub struct RunLock {
    /// The open, locked file (`None` when the parent holds the lock for us).
    _file: Option<File>,
}

impl RunLock {
    /// Take the lock at `path` (created if missing; its directory too), or fail with the
    /// holder's pid and command. `what` names the locked thing in the message ("run
    /// runs/main, masked-dqn seed 0").
    pub fn acquire(path: &Path, what: &str) -> Result<RunLock> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating {} (for the lock of {what})", dir.display()))?;
        }
        // Not truncated on open: the file holds the current holder's name until we own it.
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .with_context(|| format!("opening the lock file {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = Holder::read(&mut file);
                if holder.pid == Some(std::os::unix::process::parent_id()) {
                    return Ok(RunLock { _file: None });
                }
                bail!(
                    "{what} is in use by {}; wait for it to finish or stop it (or choose another --run). Nothing was touched. Lock file: {}",
                    holder.describe(),
                    path.display()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()))
            }
        }
        let me = Holder::this_process();
        file.set_len(0)
            .and_then(|_| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(me.encode().as_bytes()))
            .and_then(|_| file.flush())
            .with_context(|| format!("writing the lock file {}", path.display()))?;
        Ok(RunLock { _file: Some(file) })
    }
}

/// The lock of one algorithm and seed in run directory `run_dir`.
pub fn algo_seed(run_dir: &Path, algo: &str, seed: u64) -> Result<RunLock> {
    RunLock::acquire(
        &run_dir.join(format!("{algo}-s{seed}.lock")),
        &format!("run {}, {algo} seed {seed}", run_dir.display()),
    )
}

/// The lock of a machine-wide name (a pipeline run id, a service): iceoryx2's services
/// are seen by every process of the machine and its domain, whatever directory a run
/// writes to. `kind` is "pipeline", "mask-service", "tunnel", "workers".
pub fn named(kind: &str, name: &str) -> Result<RunLock> {
    let domain = std::env::var(hvacrl_ipc::DOMAIN_ENV)
        .ok()
        .filter(|d| !d.is_empty())
        .unwrap_or_else(|| "default".into());
    let file = format!("{}-{kind}-{}.lock", safe(&domain), safe(name));
    RunLock::acquire(
        &lock_dir().join(file),
        &format!("{kind} {name:?} (iceoryx2 domain {domain})"),
    )
}

/// Where machine-wide locks live: `$TMPDIR/hvacrl-locks/`.
pub fn lock_dir() -> PathBuf {
    std::env::temp_dir().join("hvacrl-locks")
}

fn safe(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            'a'..='z' | 'A'..='Z' | '0'..='9' | '-' | '_' | '.' => c,
            _ => '_',
        })
        .collect()
}

/// Who holds a lock, as its file says.
#[derive(Debug, Default, PartialEq)]
struct Holder {
    pid: Option<u32>,
    command: String,
    since: String,
}

impl Holder {
    fn this_process() -> Holder {
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        Holder {
            pid: Some(std::process::id()),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            since: since.to_string(),
        }
    }

    fn encode(&self) -> String {
        format!(
            "pid {}\ncommand {}\nsince {}\n",
            self.pid.unwrap_or(0),
            self.command.replace('\n', " "),
            self.since
        )
    }

    fn decode(text: &str) -> Holder {
        let mut h = Holder::default();
        for line in text.lines() {
            if let Some(p) = line.strip_prefix("pid ") {
                h.pid = p.trim().parse().ok();
            } else if let Some(c) = line.strip_prefix("command ") {
                h.command = c.to_string();
            } else if let Some(s) = line.strip_prefix("since ") {
                h.since = s.to_string();
            }
        }
        h
    }

    fn read(file: &mut File) -> Holder {
        let mut text = String::new();
        let _ = file.seek(SeekFrom::Start(0));
        let _ = file.read_to_string(&mut text);
        Holder::decode(&text)
    }

    fn describe(&self) -> String {
        match self.pid {
            // The holder writes its name right after locking: a reader can come between.
            None => "another process (it has not written its pid yet)".to_string(),
            Some(pid) => {
                let age = self
                    .since
                    .parse::<u64>()
                    .ok()
                    .and_then(|s| {
                        let now = std::time::SystemTime::now()
                            .duration_since(std::time::UNIX_EPOCH)
                            .ok()?
                            .as_secs();
                        Some(now.saturating_sub(s))
                    })
                    .map(|s| format!(", started {} s ago", s))
                    .unwrap_or_default();
                format!("pid {pid} (`{}`{age})", self.command)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "hvacrl-runlock-{name}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_and_the_lock_frees_on_drop() {
        let dir = scratch("second");
        let first = algo_seed(&dir, "masked-dqn", 0).expect("first");
        // Another open file description of the same file (as another process would have).
        let err = algo_seed(&dir, "masked-dqn", 0).expect_err("second must be refused");
        let msg = format!("{err:#}");
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains("masked-dqn seed 0"), "{msg}");
        assert!(msg.contains("Nothing was touched"), "{msg}");
        // Other seeds and algorithms are free.
        let other = algo_seed(&dir, "masked-dqn", 1).expect("another seed");
        let dqn = algo_seed(&dir, "dqn", 0).expect("another algorithm");
        drop(first);
        let again = algo_seed(&dir, "masked-dqn", 0).expect("free again after drop");
        drop((again, other, dqn));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_holder_record_round_trips_and_a_half_written_one_is_described() {
        let h = Holder {
            pid: Some(42),
            command: "hvacrl train --run x".into(),
            since: "1".into(),
        };
        assert_eq!(Holder::decode(&h.encode()), h);
        let empty = Holder::decode("");
        assert_eq!(empty.pid, None);
        assert!(empty.describe().contains("has not written its pid"));
    }

    #[test]
    fn names_are_made_safe_for_file_names() {
        assert_eq!(safe("run/../x y"), "run_.._x_y");
        assert_eq!(safe("main-masked-dqn-s0"), "main-masked-dqn-s0");
    }
}
