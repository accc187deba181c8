//! Process supervision: the child `hvacrl` processes of a run (simulator workers, the mask
//! service, the tunnel, per-seed trainers), their parent-death signal, restarts, stopping
//! and CPU accounting.
//!
//! This module and [`crate::interrupt`] are the one home of the process-control `unsafe`
//! (signals, `prctl`, `sysconf`); every site says why it is sound.

use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use hvacrl_tunnel::TunnelSpec;

use crate::context::Context;
use crate::launch::layout::Layout;

/// What every `hvacrl` process sets up before anything else: the default SIGPIPE (die
/// quietly when stdout goes away, `hvacrl data report | head`, like other Unix tools),
/// except in a process that holds network connections (`networked`: a tunnel), where a
/// peer that closes its end while Zenoh writes to it (`writev`, which has no
/// `MSG_NOSIGNAL`) would otherwise kill the process instead of failing that write; and
/// glibc's allocator thresholds. Call it first thing in `main`, before any thread starts.
pub fn prepare_process(networked: bool) {
    #[cfg(unix)]
    // SAFETY: setting the SIGPIPE disposition before any thread starts or any output is
    // written; no Rust state depends on the handler.
    unsafe {
        libc::signal(
            libc::SIGPIPE,
            if networked {
                libc::SIG_IGN
            } else {
                libc::SIG_DFL
            },
        );
    }
    // Keep freed memory in the heap: candle allocates and frees tensors of several MB per
    // op, and glibc's default (mmap above 128 KiB, trim on free) turned every one into
    // page faults, 30 % of the language model's training time.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only tunes glibc's allocator; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// `hvacrl` itself, for child processes.
fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("locating the hvacrl executable")
}

/// A child `hvacrl` command with this process's `--config`, `--data`, `--task-preset` and
/// `--mask-source`, which dies with this process.
pub fn child_command(ctx: &Context) -> Result<Command> {
    let mut c = Command::new(exe()?);
    if let Some(f) = ctx.config_file() {
        c.arg("--config").arg(f);
    }
    if let Some(d) = ctx.data_dir() {
        c.arg("--data").arg(d);
    }
    if let Some(t) = ctx.task() {
        c.arg("--task-preset").arg(t);
    }
    if let Some(s) = ctx.mask_source() {
        c.arg("--mask-source").arg(s.name());
    }
    // SAFETY: prctl only sets this child's parent-death signal; it allocates nothing and
    // is async-signal-safe, as pre_exec requires.
    unsafe {
        c.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong);
            Ok(())
        });
    }
    Ok(c)
}

/// Send `sig` to process `pid`.
pub fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill(2) has no memory-safety preconditions; callers signal processes they
    // started (a child, or one named by a child's own progress log).
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Whether process `pid` runs (or sleeps): a zombie has exited and does not count.
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            !s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
        .unwrap_or(false)
}

/// CPU time of a process, seconds (user + system), from `/proc/<pid>/stat`.
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    cpu_seconds_of(&text, clock_ticks())
}

/// The kernel's clock ticks per second (`/proc` times are in ticks).
fn clock_ticks() -> f64 {
    // SAFETY: sysconf has no preconditions.
    unsafe { libc::sysconf(libc::_SC_CLK_TCK) as f64 }
}

/// User + system time of a `/proc/<pid>/stat` line, seconds.
fn cpu_seconds_of(stat: &str, ticks_per_s: f64) -> Option<f64> {
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let rest = stat.get(stat.rfind(')')? + 2..)?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / ticks_per_s.max(1.0))
}

/// The last non-empty line of a log file.
pub fn last_line(path: &Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(str::to_string)
}

/// One simulator worker child.
pub(crate) struct WorkerProc {
    pub(crate) child: Child,
    pub(crate) generation: u32,
    pub(crate) restarts: u32,
    /// Exited by itself with success (the learner's done flag, or a SIGTERM).
    pub(crate) finished: bool,
}

/// What sim-worker children of a run on this host are started with.
pub(crate) struct Launch<'a> {
    pub(crate) ctx: &'a Context,
    pub(crate) run_id: &'a str,
    pub(crate) dir: &'a Path,
    /// Workers of the whole run (sizes the services).
    pub(crate) workers: u32,
    pub(crate) envs: u32,
    pub(crate) seed: u64,
    pub(crate) steps: u64,
    pub(crate) full_masks: bool,
    /// Workers whose learner is on another host: their window.
    pub(crate) remote_window: Option<u64>,
    /// Cores per worker.
    pub(crate) threads: usize,
    /// Generation of the first start (restarts count on from it).
    pub(crate) first_generation: u32,
}

impl Launch<'_> {
    fn log(&self, w: u32) -> PathBuf {
        self.dir.join(format!("worker-{w}.log"))
    }

    fn spawn(&self, w: u32, generation: u32) -> Result<Child> {
        let log_path = self.log(w);
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let mut c = child_command(self.ctx)?;
        c.args(["sim-worker", "--run", self.run_id])
            .arg("--worker")
            .arg(w.to_string())
            .arg("--workers")
            .arg(self.workers.to_string())
            .arg("--generation")
            .arg(generation.to_string())
            .arg("--seed")
            .arg(self.seed.to_string())
            .arg("--envs")
            .arg(self.envs.to_string())
            .arg("--total")
            .arg(self.steps.to_string())
            .arg("--report")
            .arg(self.dir.join(format!("worker-{w}.json")))
            .env("RAYON_NUM_THREADS", self.threads.to_string())
            .stdout(Stdio::null())
            .stderr(log);
        if self.full_masks {
            c.arg("--full-masks");
        }
        if let Some(n) = self.remote_window {
            c.arg("--remote-window").arg(n.to_string());
        }
        c.spawn().context("starting a sim-worker process")
    }

    pub(crate) fn start(&self, w: u32) -> Result<WorkerProc> {
        Ok(WorkerProc {
            child: self.spawn(w, self.first_generation)?,
            generation: self.first_generation,
            restarts: 0,
            finished: false,
        })
    }

    /// Look after worker `w`: an exit with success means it was told the run is over (or
    /// to stop); a failure is logged and the worker restarted with a new generation, up
    /// to `max_restarts` times.
    pub(crate) fn tend(
        &self,
        p: &mut WorkerProc,
        w: u32,
        max_restarts: u32,
        log: &mut dyn FnMut(&str),
    ) -> Result<()> {
        if p.finished {
            return Ok(());
        }
        let Ok(Some(status)) = p.child.try_wait() else {
            return Ok(());
        };
        if status.success() {
            p.finished = true;
            return Ok(());
        }
        if p.restarts >= max_restarts {
            bail!(
                "worker {w} exited ({status}) after {} restarts ([pipeline] max_restarts = {max_restarts}); see {}",
                p.restarts,
                self.log(w).display()
            );
        }
        p.restarts += 1;
        p.generation += 1;
        let last = last_line(&self.log(w));
        log(&format!(
            "worker {w} (pid {}) exited ({status}){}; restarting it (start {})",
            p.child.id(),
            last.map(|l| format!(": {l}")).unwrap_or_default(),
            p.generation
        ));
        p.child = self.spawn(w, p.generation)?;
        Ok(())
    }
}

/// A child `hvacrl mask-service` for pipeline run `run_id`, logging and writing its
/// statistics under `dir`.
pub(crate) fn spawn_mask_service(
    ctx: &Context,
    run_id: &str,
    dir: &Path,
) -> Result<ServiceProcess> {
    let mut c = child_command(ctx)?;
    let stats = dir.join("mask-service.json");
    c.args(["mask-service", "--run", run_id])
        .arg("--stats")
        .arg(&stats);
    ServiceProcess::spawn(
        c,
        run_id,
        &dir.join("mask-service.log"),
        Some(stats),
        Duration::from_secs(300),
    )
    .map_err(|e| anyhow::anyhow!("starting the mask service: {e}"))
}

/// The command-line flags of a child `hvacrl tunnel` that meets its peers where `spec` says.
pub fn tunnel_args(spec: &TunnelSpec) -> Vec<String> {
    let mut v = Vec::new();
    for e in &spec.listen {
        v.extend(["--listen".to_string(), e.clone()]);
    }
    for e in &spec.connect {
        v.extend(["--connect".to_string(), e.clone()]);
    }
    if let Some(f) = &spec.zenoh_config {
        v.extend(["--zenoh-config".to_string(), f.display().to_string()]);
    }
    if let Some(d) = &spec.tls {
        v.extend(["--tls".to_string(), d.display().to_string()]);
    }
    if spec.insecure {
        v.push("--insecure".to_string());
    }
    v
}

/// A child `hvacrl tunnel` for pipeline run `run_id`, logging to `log`.
pub fn spawn_tunnel(
    ctx: &Context,
    run_id: &str,
    layout: &Layout,
    spec: &TunnelSpec,
    log: &Path,
) -> Result<Child> {
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let mut c = child_command(ctx)?;
    c.args(["tunnel", "--run", run_id])
        .arg("--workers")
        .arg((layout.workers + layout.remote).max(1).to_string())
        .arg("--envs")
        .arg(layout.envs.to_string())
        .args(tunnel_args(spec))
        .stdout(Stdio::null())
        .stderr(out);
    c.spawn().context("starting the tunnel process")
}

/// Stop a child: SIGTERM, then SIGKILL after `grace`.
pub fn stop_child(child: &mut Child, grace: Duration) {
    if matches!(child.try_wait(), Ok(None)) {
        signal(child.id(), libc::SIGTERM);
    }
    let t = Instant::now();
    while t.elapsed() < grace {
        if !matches!(child.try_wait(), Ok(None)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// A child process that is restarted when it dies (the mask service, a tunnel).
pub(crate) trait Restartable {
    fn exited(&mut self) -> Option<ExitStatus>;
}

impl Restartable for ServiceProcess {
    fn exited(&mut self) -> Option<ExitStatus> {
        ServiceProcess::exited(self)
    }
}

impl Restartable for Child {
    fn exited(&mut self) -> Option<ExitStatus> {
        self.try_wait().ok().flatten()
    }
}

/// A service child of the supervisor, restarted when it dies.
pub(crate) struct Tended<C> {
    pub(crate) child: C,
    pub(crate) restarts: u32,
    /// Names it in the log, says what its absence means, and where it logs.
    pub(crate) what: &'static str,
    pub(crate) meanwhile: String,
    pub(crate) log_file: PathBuf,
}

impl<C: Restartable> Tended<C> {
    /// Restart it with `start` when it has exited, up to `max_restarts` times in all.
    pub(crate) fn tend(
        &mut self,
        max_restarts: u32,
        log: &mut dyn FnMut(&str),
        start: impl FnOnce() -> Result<C>,
    ) -> Result<()> {
        let Some(status) = self.child.exited() else {
            return Ok(());
        };
        self.restarts += 1;
        log(&format!(
            "{} exited ({status}){}; {}; restarting it",
            self.what,
            last_line(&self.log_file)
                .map(|l| format!(": {l}"))
                .unwrap_or_default(),
            self.meanwhile
        ));
        if self.restarts > max_restarts {
            bail!(
                "{} exited {} times; see {}",
                self.what,
                self.restarts,
                self.log_file.display()
            );
        }
        self.child = start()?;
        Ok(())
    }
}

/// Restarts of the workers and two service children, all together.
pub(crate) fn restarts_of<A, B>(
    procs: &[WorkerProc],
    a: &Option<Tended<A>>,
    b: &Option<Tended<B>>,
) -> u32 {
    procs.iter().map(|p| p.restarts).sum::<u32>()
        + a.as_ref().map_or(0, |t| t.restarts)
        + b.as_ref().map_or(0, |t| t.restarts)
}

/// Wait up to `grace` for the workers to finish, then SIGTERM, then SIGKILL.
pub(crate) fn stop_children(procs: &mut [WorkerProc], grace: Duration) {
    let t = Instant::now();
    while t.elapsed() < grace {
        if procs
            .iter_mut()
            .all(|p| matches!(p.child.try_wait(), Ok(Some(_))))
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for p in procs.iter_mut() {
        if matches!(p.child.try_wait(), Ok(None)) {
            signal(p.child.id(), libc::SIGTERM);
        }
    }
    let t = Instant::now();
    for p in procs.iter_mut() {
        while t.elapsed() < Duration::from_secs(3) {
            if !matches!(p.child.try_wait(), Ok(None)) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if matches!(p.child.try_wait(), Ok(None)) {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
    }
}

/// A running `hvacrl mask-service` child, stopped (SIGINT, then SIGKILL) when dropped so
/// that no caller, a failing test included, leaves one behind.
pub struct ServiceProcess {
    child: Option<Child>,
    /// Its run id.
    pub run: String,
    /// Where it writes its statistics (when the command line says so).
    pub stats: Option<PathBuf>,
}

impl ServiceProcess {
    /// Spawn `cmd` (an `hvacrl … mask-service --run RUN …` command line) with its stderr in
    /// `log`, and wait up to `start_timeout` for its banner.
    pub fn spawn(
        mut cmd: Command,
        run: &str,
        log: &Path,
        stats: Option<PathBuf>,
        start_timeout: Duration,
    ) -> Result<ServiceProcess, String> {
        let err = std::fs::File::create(log).map_err(|e| format!("{}: {e}", log.display()))?;
        let mut child = cmd
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .map_err(|e| format!("starting {:?}: {e}", cmd.get_program()))?;
        let t = Instant::now();
        loop {
            let text = std::fs::read_to_string(log).unwrap_or_default();
            if text.contains("Ctrl-C stops") {
                return Ok(ServiceProcess {
                    child: Some(child),
                    run: run.to_string(),
                    stats,
                });
            }
            if let Ok(Some(status)) = child.try_wait() {
                return Err(format!("mask-service exited with {status}: {text}"));
            }
            if t.elapsed() > start_timeout {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "mask-service did not start in {start_timeout:?}: {text}"
                ));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Its process id, while it runs.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Its exit status, once it has exited (the supervisor's liveness check).
    pub fn exited(&mut self) -> Option<ExitStatus> {
        let status = self.child.as_mut()?.try_wait().ok().flatten()?;
        self.child = None;
        Some(status)
    }

    /// `kill -9` it: no cleanup at all (what a crash leaves behind).
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    fn interrupt(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        signal(child.id(), libc::SIGINT);
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(30) {
            if let Ok(Some(_)) = child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
    }

    /// Stop it with SIGINT (it answers what is queued and writes its statistics), wait, and
    /// read the statistics.
    pub fn stop(mut self) -> Option<serde_json::Value> {
        self.interrupt();
        std::fs::read_to_string(self.stats.as_ref()?)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        self.interrupt();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_is_read_past_a_command_name_with_spaces_and_parens() {
        // pid (comm) state ppid ... utime(14) stime(15): 11th and 12th after the state.
        let stat = "4242 (my (odd) prog) S 1 1 1 0 -1 0 0 0 0 0 250 50 0 0 20 0 1 0 0";
        assert_eq!(cpu_seconds_of(stat, 100.0), Some(3.0));
        assert_eq!(cpu_seconds_of("garbage", 100.0), None);
        assert_eq!(cpu_seconds_of("1 (x)", 100.0), None);
    }

    #[test]
    fn this_process_is_alive_and_spends_cpu_and_a_dead_child_is_not_alive() {
        assert!(alive(std::process::id()));
        assert!(cpu_seconds(std::process::id()).is_some());
        let mut c = Command::new("true").spawn().expect("spawn true");
        let pid = c.id();
        let _ = c.wait();
        assert!(!alive(pid));
    }

    #[test]
    fn the_last_line_skips_trailing_blank_lines() {
        let p = std::env::temp_dir().join(format!("hvacrl-last-line-{}", std::process::id()));
        std::fs::write(&p, "first\nsecond\n\n  \n").expect("write");
        assert_eq!(last_line(&p).as_deref(), Some("second"));
        std::fs::remove_file(&p).ok();
        assert_eq!(last_line(&p), None);
    }

    #[test]
    fn a_tended_child_is_restarted_until_its_budget_is_spent() {
        let log = std::env::temp_dir().join(format!("hvacrl-tended-{}", std::process::id()));
        std::fs::write(&log, "it said goodbye\n").expect("write");
        let start = || -> Result<Child> { Ok(Command::new("true").spawn()?) };
        let mut t = Tended {
            child: start().expect("spawn"),
            restarts: 0,
            what: "the test child",
            meanwhile: "nothing waits".into(),
            log_file: log.clone(),
        };
        let mut lines = Vec::new();
        let mut failed = None;
        for _ in 0..200 {
            std::thread::sleep(Duration::from_millis(10));
            if let Err(e) = t.tend(2, &mut |m| lines.push(m.to_string()), start) {
                failed = Some(e.to_string());
                break;
            }
        }
        let failed = failed.expect("the third exit ends it");
        assert!(failed.contains("the test child exited 3 times"), "{failed}");
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert!(lines[0].contains(": it said goodbye; nothing waits; restarting it"));
        std::fs::remove_file(&log).ok();
    }

    #[test]
    fn a_stopped_child_is_reaped() {
        let mut c = Command::new("sleep")
            .arg("30")
            .spawn()
            .expect("spawn sleep");
        let t = Instant::now();
        stop_child(&mut c, Duration::from_secs(2));
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "SIGTERM ends sleep at once"
        );
        assert!(matches!(c.try_wait(), Ok(Some(_))));
    }
}
