//! Helpers: run the binary in a scratch directory of its own.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};

static NEXT: AtomicU32 = AtomicU32::new(0);

/// A scratch directory, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Scratch {
        let n = NEXT.fetch_add(1, Ordering::SeqCst);
        let dir =
            std::env::temp_dir().join(format!("hvacrl-test-{}-{name}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create scratch dir");
        Scratch(dir)
    }

    pub fn path(&self, rel: &str) -> PathBuf {
        self.0.join(rel)
    }

    pub fn write(&self, rel: &str, text: &str) -> PathBuf {
        let p = self.path(rel);
        std::fs::write(&p, text).expect("write scratch file");
        p
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Held by the chaos soak, and by tests that load the machine with processes of their own
/// (the tunnel's TLS tests), so that they do not run beside it. The soak kills its mask
/// service at random moments; in 2 of 3 full test runs with the TLS tests beside it, it
/// found the mask service's event service left behind after its 10 s of clean-up (never
/// when run alone). That leftover is iceoryx2's, not understood yet; keeping the machine
/// quiet makes the soak test its kills, not the load around it.
pub fn apart() -> std::sync::MutexGuard<'static, ()> {
    static APART: std::sync::Mutex<()> = std::sync::Mutex::new(());
    APART
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A name no other test, process or earlier run uses: `<name>-<pid>-<nanoseconds>` (run
/// ids, so every test gets its own iceoryx2 services).
pub fn unique(name: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("{name}-{}-{nanos}", std::process::id())
}

/// Run `hvacrl args…` with `dir` as working directory.
pub fn hvacrl(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hvacrl"))
        .args(args)
        .current_dir(dir)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run hvacrl")
}

/// `line` split at white space: a command line as a test writes it (no quoting).
pub fn words(line: &str) -> Vec<&str> {
    line.split_whitespace().collect()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts that `o` succeeded (its stderr shows where not).
pub fn assert_ok(o: &Output) {
    assert!(o.status.success(), "{}", stderr(o));
}

/// Asserts that `o` failed, naming each of `what` on its stderr.
pub fn assert_fails_naming(o: &Output, what: &[&str]) {
    assert!(!o.status.success(), "succeeded: {}", stdout(o));
    let err = stderr(o);
    assert!(what.iter().all(|w| err.contains(w)), "{err}");
}

/// The stdout of `o` as JSON, asserting that `o` succeeded.
pub fn json(o: &Output) -> serde_json::Value {
    assert_ok(o);
    serde_json::from_str(&stdout(o)).unwrap_or_else(|e| panic!("not JSON ({e}): {}", stdout(o)))
}

/// The JSON file at `path`.
pub fn json_file(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A process started in the background, its stderr in a file of `dir`; killed on drop.
pub struct Background {
    child: Option<Child>,
    err: PathBuf,
}

impl Background {
    pub fn start(mut c: Command, dir: &Path) -> Background {
        let err = dir.join(format!("{}.stderr", unique("proc")));
        let child = c
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&err).expect("stderr file"))
            .spawn()
            .expect("start a background process");
        Background {
            child: Some(child),
            err,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// Wait for it to end: its exit status and stderr. Killed, and the test failed, when
    /// it runs past `timeout`.
    pub fn wait(&mut self, timeout: std::time::Duration) -> (ExitStatus, String) {
        let mut child = self.child.take().expect("running");
        let t = std::time::Instant::now();
        loop {
            if let Ok(Some(s)) = child.try_wait() {
                return (s, self.stderr());
            }
            if t.elapsed() > timeout {
                let _ = child.kill();
                let _ = child.wait();
                panic!("did not end in {timeout:?}: {}", self.stderr());
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    /// Wait until `ok` holds, trying every `poll`; the test fails, naming `what` and this
    /// process's stderr, after `timeout`. How long it took.
    pub fn wait_for(
        &self,
        what: &str,
        timeout: std::time::Duration,
        poll: std::time::Duration,
        mut ok: impl FnMut() -> bool,
    ) -> std::time::Duration {
        let t = std::time::Instant::now();
        while !ok() {
            assert!(
                t.elapsed() < timeout,
                "{what}: not within {timeout:?}; stderr: {}",
                self.stderr()
            );
            std::thread::sleep(poll);
        }
        t.elapsed()
    }

    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Background {
    fn drop(&mut self) {
        self.kill9();
    }
}
