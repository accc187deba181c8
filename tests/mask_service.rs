//! The mask service's failure behaviour (issue #6), each with real processes or threads
//! over real iceoryx2 shared memory: many clients, fingerprint refusal, timeouts with each
//! fallback, a service restarted under running clients, clients killed mid-request.
//!
//! Every test uses its own run id (so its own iceoryx2 service), and the services clean the
//! nodes that killed processes leave behind.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hvacrl_bench::mask_service::ServiceProcess;
use hvacrl_config::{Config, FallbackPolicy};
use hvacrl_mask::client::{Fallback, FallbackReason, MaskClient, MaskClientError, MaskQuery};
use hvacrl_mask::service::ipc::{IpcClient, IpcServer};
use hvacrl_mask::service::{Service, ServiceSettings};
use hvacrl_mask::source::{FixedSource, MaskSource, MaskSourceError};
use hvacrl_schema::layout::{ObsWindow, OBS_DIM};
use hvacrl_schema::{Mask, MaskSourceKind};

use crate::util::{unique, Scratch};

pub(crate) fn run_id(name: &str) -> String {
    unique(&format!("test-{name}"))
}

fn settings(cfg_text: &str) -> ServiceSettings {
    let cfg = Config::from_toml_str(cfg_text).expect("config");
    ServiceSettings::from_config(&cfg.mask_service)
}

fn obs(seed: f32) -> ObsWindow {
    let mut o = [0f32; OBS_DIM];
    for (i, v) in o.iter_mut().enumerate() {
        *v = seed + i as f32 * 0.01;
    }
    o
}

fn query(env_id: u32, o: &ObsWindow) -> MaskQuery<'_> {
    MaskQuery {
        env_id,
        day_of_year: 213,
        minute_of_day: 600,
        obs: o,
    }
}

fn narrow() -> Mask {
    Mask::from_zone_sets([0b0011, 0b0110, 0b1100, 0b0001, 0b0010, 0b0100, 0b1000]).expect("mask")
}

/// A source that sleeps for a settable time per call.
struct SlowSource {
    mask: Mask,
    delay_ms: AtomicU64,
}

impl MaskSource for SlowSource {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Knn
    }
    fn mask(&self, _: &ObsWindow) -> Result<Mask, MaskSourceError> {
        std::thread::sleep(Duration::from_millis(self.delay_ms.load(Ordering::Relaxed)));
        Ok(self.mask)
    }
}

/// An iceoryx2 server on a thread of the test process.
struct ServerThread {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl ServerThread {
    fn start(run: &str, s: &ServiceSettings, service: Service) -> ServerThread {
        let stop = Arc::new(AtomicBool::new(false));
        let (st, run, s) = (stop.clone(), run.to_string(), s.clone());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let handle = std::thread::spawn(move || {
            let mut port = IpcServer::create(&run, &s, false).expect("server");
            ready_tx.send(()).expect("ready");
            service.run(&mut port, &st).expect("service loop");
        });
        ready_rx
            .recv_timeout(Duration::from_secs(20))
            .expect("server came up");
        ServerThread {
            stop,
            handle: Some(handle),
        }
    }
}

impl Drop for ServerThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn client(run: &str, s: &ServiceSettings, fallback: Fallback) -> MaskClient {
    MaskClient::new(
        Box::new(IpcClient::connect(run, s).expect("client")),
        s,
        fallback,
    )
}

#[test]
fn ipc_serves_64_concurrent_clients_and_refuses_another_fingerprint() {
    let run = run_id("many");
    let s = settings("[mask_service]\nmax_clients = 72\n");
    let service = Service::new(Arc::new(FixedSource(narrow())), "fixed", None, s.clone());
    let stats = service.stats();
    let _server = ServerThread::start(&run, &s, service);

    let threads: Vec<_> = (0..64u32)
        .map(|t| {
            let (run, s) = (run.clone(), s.clone());
            std::thread::spawn(move || {
                let mut c = client(&run, &s, Fallback::Full).with_timeout(Duration::from_secs(20));
                let windows: Vec<ObsWindow> = (0..4).map(|k| obs((t * 4 + k) as f32)).collect();
                let qs: Vec<MaskQuery<'_>> = windows
                    .iter()
                    .enumerate()
                    .map(|(k, o)| query(k as u32, o))
                    .collect();
                for _ in 0..5 {
                    for a in c.request_many(&qs).expect("answers") {
                        assert_eq!(a.mask, narrow());
                        assert_eq!(a.fallback, None, "{a:?}");
                    }
                }
                c.stats().answered.get()
            })
        })
        .collect();
    let answered: u64 = threads.into_iter().map(|t| t.join().expect("client")).sum();
    assert_eq!(answered, 64 * 4 * 5);
    assert_eq!(stats.answered.get(), 64 * 4 * 5);

    // Another build's fingerprint: refused, with both named, and counted by the service.
    let mut bad = client(&run, &s, Fallback::Full).with_fingerprint(0x1234);
    let o = obs(1.0);
    let err = bad.request(query(0, &o)).expect_err("refused");
    let ours = hvacrl_schema::schema_fingerprint();
    assert_eq!(
        err,
        MaskClientError::FingerprintMismatch {
            ours: 0x1234,
            theirs: ours
        }
    );
    let msg = err.to_string();
    assert!(
        msg.contains("0x0000000000001234") && msg.contains(&format!("{ours:#018x}")),
        "{msg}"
    );
    assert_eq!(stats.refused.get(), 1);
}

#[test]
fn a_request_not_answered_in_time_gets_each_configured_fallback() {
    let run = run_id("timeout");
    let s = settings("[mask_service]\nrequest_timeout_ms = 40\n");
    let slow = Arc::new(SlowSource {
        mask: narrow(),
        delay_ms: AtomicU64::new(0),
    });
    let service = Service::new(slow.clone(), "knn", None, s.clone());
    let stats = service.stats();
    let _server = ServerThread::start(&run, &s, service);
    let (o1, o2) = (obs(1.0), obs(2.0));

    // `last`: one answer in time, then the service stalls.
    let mut last = client(&run, &s, Fallback::Last).with_timeout(Duration::from_secs(5));
    assert_eq!(last.request(query(3, &o1)).expect("answer").mask, narrow());
    slow.delay_ms.store(400, Ordering::Relaxed);
    let mut last = last.with_timeout(Duration::from_millis(40));
    let a = last.request(query(3, &o1)).expect("fallback");
    assert_eq!(
        (a.mask, a.source, a.fallback),
        (
            narrow(),
            MaskSourceKind::Fallback,
            Some(FallbackReason::Timeout)
        )
    );
    assert!(
        a.round_trip < Duration::from_millis(300),
        "{:?}",
        a.round_trip
    );
    // An environment never served falls back to the full mask.
    assert_eq!(
        last.request(query(4, &o2)).expect("fallback").mask,
        Mask::FULL
    );
    assert_eq!(last.stats().timeouts.get(), 2);

    // `full`.
    let mut full = client(&run, &s, Fallback::Full);
    let a = full.request(query(0, &o1)).expect("fallback");
    assert_eq!(
        (a.mask, a.fallback),
        (Mask::FULL, Some(FallbackReason::Timeout))
    );

    // `knn`: the client's own source (a fixed stand-in for the kNN index here).
    let other = Mask::from_zone_sets([0b1111, 0b0001, 0b0001, 0b0001, 0b0001, 0b0001, 0b0001])
        .expect("mask");
    let knn: Arc<dyn MaskSource> = Arc::new(FixedSource(other));
    let mut local = client(
        &run,
        &s,
        Fallback::from_policy(FallbackPolicy::Knn, Some(knn)).expect("knn"),
    );
    let a = local.request(query(0, &o1)).expect("fallback");
    assert_eq!((a.mask, a.fallback), (other, Some(FallbackReason::Timeout)));
    assert!(Fallback::from_policy(FallbackPolicy::Knn, None)
        .expect_err("knn needs an index")
        .to_string()
        .contains("fallback = \"knn\""));

    // The abandoned requests' answers are dropped (the service sees their clients gave up),
    // never mistaken for later requests'.
    slow.delay_ms.store(0, Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(1500));
    let mut full = full.with_timeout(Duration::from_secs(5));
    let a = full.request(query(0, &o2)).expect("answer");
    assert_eq!((a.mask, a.fallback), (narrow(), None));
    assert_eq!(full.stats().answered.get(), 1);
    assert!(stats.undeliverable.get() >= 3, "{:?}", stats);
}

#[test]
fn a_client_without_a_service_falls_back_at_once() {
    let run = run_id("none");
    let s = settings("");
    let mut c = client(&run, &s, Fallback::Full).with_timeout(Duration::from_secs(10));
    let o = obs(0.0);
    let t = Instant::now();
    let a = c.request(query(0, &o)).expect("fallback");
    assert_eq!(
        (a.mask, a.fallback),
        (Mask::FULL, Some(FallbackReason::NoService))
    );
    assert!(
        t.elapsed() < Duration::from_secs(1),
        "waited {:?}",
        t.elapsed()
    );
}

/// `hvacrl mask-service` as a child process, up once it printed its banner; stopped when
/// dropped (the benchmark's [`ServiceProcess`]), so a failing test leaves no service behind.
pub(crate) fn spawn_service(
    dir: &Scratch,
    config: &str,
    run: &str,
    extra: &[&str],
) -> ServiceProcess {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let log = dir.path(&format!(
        "service-{}.log",
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hvacrl"));
    cmd.args(["--config", config, "mask-service", "--run", run])
        .args(extra)
        .current_dir(&dir.0)
        .env("RAYON_NUM_THREADS", "1");
    ServiceProcess::spawn(cmd, run, &log, None, Duration::from_secs(60)).expect("mask-service")
}

#[test]
fn a_restarted_service_is_picked_up_by_running_clients() {
    let dir = Scratch::new("mask-restart");
    let cfg_text = "[mask_service]\nsource = \"fixed\"\nfixed_zone_sets = [3, 6, 12, 1, 2, 4, 8]\nrequest_timeout_ms = 200\n";
    dir.write("c.toml", cfg_text);
    let s = settings(cfg_text);
    let run = run_id("restart");
    let first = spawn_service(&dir, "c.toml", &run, &[]);

    let mut c = client(&run, &s, Fallback::Full);
    let o = obs(0.5);
    assert_eq!(c.request(query(0, &o)).expect("answer").mask, narrow());

    // kill -9: no cleanup at all; the client falls back.
    let mut first = first;
    first.kill9();
    let a = c.request(query(0, &o)).expect("fallback");
    assert_eq!(a.mask, Mask::FULL);
    assert!(a.fallback.is_some());

    // A new service process: the same client is answered again, not restarted.
    let second = spawn_service(&dir, "c.toml", &run, &[]);
    let t = Instant::now();
    let mut back = None;
    while t.elapsed() < Duration::from_secs(20) {
        let a = c.request(query(0, &o)).expect("answer or fallback");
        if a.fallback.is_none() {
            back = Some(a);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let a = back.expect("the restarted service answered the running client");
    assert_eq!(a.mask, narrow());
    let rep = c.stats().report();
    assert!(rep.timeouts + rep.no_service >= 1, "{rep:?}");
    drop(second);
}

#[test]
fn clients_killed_mid_request_neither_block_nor_leak_the_service() {
    let dir = Scratch::new("mask-dead");
    // The language model waits up to 60 s to fill a batch of 7: every victim's request is
    // still pending when its client is killed. Only 3 clients fit; 6 die, then a 7th must
    // still connect, and its request, completing the batch, is answered at once.
    let cfg_text = "[mask_service]\nsource = \"llm\"\nmax_clients = 3\nmax_batch = 7\nmax_wait_us = 60000000\nrequest_timeout_ms = 60000\n";
    dir.write("c.toml", cfg_text);
    let run = run_id("dead");
    let stats = dir.path("stats.json");
    let stats_arg = stats.display().to_string();
    let service = spawn_service(&dir, "c.toml", &run, &["--stats", &stats_arg]);
    for k in 0..6 {
        let log = dir.path(&format!("victim-{k}.log"));
        let mut victim = Command::new(env!("CARGO_BIN_EXE_hvacrl"))
            .args([
                "--config", "c.toml", "mask", "request", "--run", &run, "--count", "1",
            ])
            .current_dir(&dir.0)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("spawn client");
        let t = Instant::now();
        while !std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("asking")
        {
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "the client never asked"
            );
            assert!(
                victim.try_wait().expect("poll").is_none(),
                "the client exited early"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(300));
        assert!(
            victim.try_wait().expect("poll").is_none(),
            "the client should still be waiting for its answer"
        );
        victim.kill().expect("kill -9");
        victim.wait().expect("reap");
    }
    // A fresh client connects (the dead ones' slots were freed) and is answered.
    let s = settings(cfg_text);
    let mut c = client(&run, &s, Fallback::Full);
    let o = obs(0.0);
    let t = Instant::now();
    let a = c.request(query(0, &o)).expect("answer");
    assert_eq!(a.fallback, None, "{a:?}");
    assert_eq!(a.source, MaskSourceKind::Llm);
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "blocked for {:?}",
        t.elapsed()
    );
    drop(c);
    drop(service);
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats written"))
            .expect("json");
    assert_eq!(rep["answered"], 7, "{rep}");
    assert_eq!(rep["batches"], 1, "{rep}");
    assert_eq!(rep["undeliverable"], 6, "{rep}");
}

/// The stderr of `hvacrl --config <config> mask-service` (a run of its own named after
/// `run`) in `dir`, which must refuse to start.
fn refused_at_start(dir: &Scratch, config: &str, run: &str) -> String {
    let run = run_id(run);
    let out = crate::util::hvacrl(&dir.0, &["--config", config, "mask-service", "--run", &run]);
    assert!(!out.status.success(), "{config}: the service started");
    crate::util::stderr(&out)
}

#[test]
fn a_warmed_cache_file_is_loaded_at_start_and_answers_hits() {
    let dir = Scratch::new("mask-warm");
    let out = crate::util::hvacrl(
        &dir.0,
        &["mask", "warm-cache", "--limit", "40", "--out", "warm.bin"],
    );
    assert!(out.status.success(), "{}", crate::util::stderr(&out));
    let text = crate::util::stdout(&out);
    assert!(text.contains("entries from 40 states"), "{text}");

    dir.write(
        "c.toml",
        "[mask_service]\nsource = \"cache+llm\"\ncache_file = \"warm.bin\"\n",
    );
    let run = run_id("warm");
    let service = spawn_service(&dir, "c.toml", &run, &[]);
    // The same first 40 recorded states: every answer comes from the cache.
    let out = crate::util::hvacrl(
        &dir.0,
        &[
            "--config", "c.toml", "mask", "request", "--run", &run, "--count", "40", "--batch",
            "8", "--json",
        ],
    );
    drop(service);
    assert!(out.status.success(), "{}", crate::util::stderr(&out));
    let rep: serde_json::Value = serde_json::from_str(&crate::util::stdout(&out)).expect("json");
    assert_eq!(rep["sources"]["cache"], 40, "{rep}");
    assert_eq!(rep["client"]["cache_hits"], 40, "{rep}");

    // A cache file from another quantisation is refused at start, naming both.
    dir.write(
        "other.toml",
        "[mask_service]\nsource = \"cache+llm\"\ncache_file = \"warm.bin\"\ncache_temp_step_c = 0.25\n",
    );
    let err = refused_at_start(&dir, "other.toml", "warm2");
    assert!(
        err.contains("temp 0.25") && err.contains("temp 0.5") && err.contains("warm-cache"),
        "{err}"
    );
}

#[test]
fn limits_the_machine_cannot_provide_are_refused_at_start_by_name() {
    let dir = Scratch::new("mask-limits");
    dir.write(
        "big.toml",
        "[mask_service]\nsource = \"full\"\nmax_clients = 65536\nmax_requests_per_client = 4096\n",
    );
    let err = refused_at_start(&dir, "big.toml", "big");
    assert!(
        err.contains("max_clients") && (err.contains("open files") || err.contains("/dev/shm")),
        "{err}"
    );
}
