//! Who may join a run's tunnel (TLS 1.3 with mutual authentication over QUIC, plaintext
//! only on the loopback), on this machine: two iceoryx2 domains play two hosts (`HVACRL_IPC_DOMAIN`),
//! so their processes meet only through `hvacrl tunnel` children over the loopback. This
//! test process plays the learner's receiver on host A and the remote workers' publishers
//! on host B, with the pipeline's own remote transport (its window of receipts).
//! Needs no root.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hvacrl_config::Config;
use hvacrl_ipc::{in_domain, remove_domain};
use hvacrl_pipeline::ipc::{IpcLimits, IpcTransitionReceiver, IpcTransitionSender};
use hvacrl_pipeline::transport::{Delivery, TransitionReceiver, TransitionSender};
use hvacrl_run::launch::{limits_for, Layout};
use hvacrl_schema::{Transition, TransitionBatchHeader};

use crate::util::{assert_fails_naming, hvacrl, stderr, unique, Background, Scratch};

/// Workers and environments the tunnels and this test size the services for.
const WORKERS: u32 = 2;
const ENVS: u32 = 4;

fn limits() -> IpcLimits {
    limits_for(
        &Config::defaults(),
        &Layout {
            workers: WORKERS,
            remote: 0,
            envs: ENVS,
            processes: true,
        },
    )
}

/// A loopback port free for TCP and UDP (the benchmark's, which meets the same way).
fn free_port() -> u16 {
    hvacrl_bench::tunnel::free_port().expect("a free loopback port")
}

/// Wait until `b`'s log holds `what` (30 s at most).
fn logged(b: &Background, what: &str) {
    let t = Instant::now();
    while !b.stderr().contains(what) {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "no {what:?} within 30 s: {}",
            b.stderr()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `hvacrl tunnel --run RUN …` in domain `domain`.
fn tunnel(dir: &Path, domain: &str, run: &str, flags: &[&str]) -> Background {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hvacrl"));
    c.args(["tunnel", "--run", run, "--workers", &WORKERS.to_string()])
        .args(["--envs", &ENVS.to_string()])
        .args(flags)
        .current_dir(dir)
        .env("RAYON_NUM_THREADS", "1")
        .env("HVACRL_IPC_DOMAIN", domain);
    Background::start(c, dir)
}

/// A run's TLS files for `hosts`, as a user makes them.
fn certs(dir: &Path, name: &str, hosts: &str) -> PathBuf {
    let out = dir.join(name);
    let o = hvacrl(
        dir,
        &[
            "tunnel",
            "certs",
            "--out",
            out.to_str().expect("utf-8"),
            "--hosts",
            hosts,
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

/// The transitions worker `w` sends as batch `seq` (16, all different, all valid).
fn batch(w: u32, seq: u64) -> Vec<Transition> {
    (0..16)
        .map(|i| {
            let mut t = Transition::zeroed();
            t.obs[0] = w as f32;
            t.obs[1] = seq as f32;
            t.obs[2] = i as f32;
            t.reward = -(((seq * 16 + i) % 97) as f32);
            t.env_id = w * ENVS + (i as u32 % ENVS);
            t.step = 480 + i as u32;
            t
        })
        .collect()
}

/// What identifies a transition's content.
fn digest(t: &Transition) -> [u32; 4] {
    [
        t.obs[0].to_bits(),
        t.obs[1].to_bits(),
        t.obs[2].to_bits(),
        t.reward.to_bits(),
    ]
}

/// Publish `batches` batches of each of `WORKERS` workers from domain `domain` for run
/// `run`, as remote workers do, until all went or `stop`.
fn publish(domain: &str, run: &str, batches: u64, stop: &AtomicBool) {
    std::thread::scope(|s| {
        for w in 0..WORKERS {
            s.spawn(move || {
                let lim = limits();
                let mut tx = in_domain(domain, || {
                    IpcTransitionSender::connect_remote(run, &format!("w{w}"), &lim, 8)
                })
                .expect("a remote worker's sender");
                let mut h = TransitionBatchHeader {
                    schema_fingerprint: hvacrl_schema::schema_fingerprint(),
                    run_tag: hvacrl_schema::run_tag(run),
                    worker_id: w,
                    count: 16,
                    ..TransitionBatchHeader::default()
                };
                while h.seq < batches && !stop.load(Ordering::Relaxed) {
                    match tx.send(&h, &batch(w, h.seq)) {
                        Ok(Delivery::Delivered) => h.seq += 1,
                        Ok(_) => std::thread::sleep(Duration::from_millis(1)),
                        Err(e) => panic!("worker {w}: {e}"),
                    }
                }
            });
        }
    });
}

/// The learner's receiver of run `run` in domain `domain`.
fn receiver(domain: &str, run: &str) -> IpcTransitionReceiver {
    let lim = limits();
    in_domain(domain, || {
        IpcTransitionReceiver::connect(run, &lim).and_then(|r| r.with_remote(run, &lim))
    })
    .expect("the learner's receiver")
}

/// Wait until every tunnel says its peer is connected and the services bridged, and the
/// bridges' subscriptions had a moment to reach the other side.
fn linked(tunnels: &[&Background]) {
    let t = Instant::now();
    while !tunnels
        .iter()
        .all(|b| b.stderr().contains("1 peer(s) connected, services bridged"))
    {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the tunnels did not meet: {}",
            tunnels
                .iter()
                .map(|b| b.stderr())
                .collect::<Vec<_>>()
                .join(" / ")
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(1));
}

/// A batch as it arrived: (worker, batch number) and its transitions' digests.
type Arrived = ((u32, u64), Vec<[u32; 4]>);

/// Take what arrives for `for_`, or until `done` says enough: (worker, batch number) of
/// each batch and the digests of its transitions.
fn take(
    rx: &mut IpcTransitionReceiver,
    for_: Duration,
    mut done: impl FnMut(usize) -> bool,
) -> Vec<Arrived> {
    let mut got = Vec::new();
    let t = Instant::now();
    while t.elapsed() < for_ && !done(got.len()) {
        let more = rx
            .receive(&mut |h, b| got.push(((h.worker_id, h.seq), b.iter().map(digest).collect())))
            .expect("receive");
        if !more {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    got
}

/// Peers without a certificate, with one of another CA, speaking plaintext TCP to the
/// secure port, or of another run, get nothing into the learner's queue, and the listening
/// tunnel's log names the refusals; a peer with the run's certificate then delivers.
#[test]
fn only_peers_with_a_certificate_of_the_runs_ca_join() {
    let _apart = crate::util::apart();
    let s = Scratch::new("tls-join");
    let run = unique("tls");
    let ours = certs(&s.0, "certs", "127.0.0.1,localhost");
    let theirs = certs(&s.0, "other-ca", "localhost");
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let dom_a = unique("a");
    let mut rx = receiver(&dom_a, &run);
    let a = tunnel(
        &s.0,
        &dom_a,
        &run,
        &[
            "--listen",
            &addr,
            "--tls",
            ours.join("127.0.0.1").to_str().expect("utf-8"),
        ],
    );
    // Its session is open (and listening) once it reports its peers.
    logged(&a, "peer(s) connected");
    // Three hvacrl peers that must not join, each a host with its remote workers.
    let other_run = unique("tls-other");
    let plain = format!("tcp/{addr}");
    let bad: Vec<(String, &str, Vec<String>)> = vec![
        (
            unique("plain"),
            run.as_str(),
            vec!["--connect".into(), plain],
        ),
        (
            unique("other-ca"),
            run.as_str(),
            vec![
                "--connect".into(),
                addr.clone(),
                "--tls".into(),
                theirs.join("localhost").display().to_string(),
            ],
        ),
        (
            unique("other-run"),
            other_run.as_str(),
            vec![
                "--connect".into(),
                addr.clone(),
                "--tls".into(),
                ours.join("localhost").display().to_string(),
            ],
        ),
    ];
    let stop = AtomicBool::new(false);
    let got = std::thread::scope(|scope| {
        let mut peers = Vec::new();
        for (dom, r, flags) in &bad {
            let f: Vec<&str> = flags.iter().map(String::as_str).collect();
            peers.push(tunnel(&s.0, dom, r, &f));
            let (dom, r, stop) = (dom.as_str(), *r, &stop);
            scope.spawn(move || publish(dom, r, 1_000, stop));
        }
        // And a peer that is not hvacrl at all: Zenoh with TLS but no certificate.
        let mut zc = zenoh::Config::default();
        let ca = ours.join("localhost").join("ca.pem");
        for (k, v) in [
            ("mode", "\"peer\"".to_string()),
            ("scouting/multicast/enabled", "false".into()),
            ("listen/endpoints", "[]".into()),
            ("connect/endpoints", format!("[\"quic/{addr}\"]")),
            (
                "transport/link/tls/root_ca_certificate",
                format!("{:?}", ca.display().to_string()),
            ),
        ] {
            zc.insert_json5(k, &v).expect("zenoh setting");
        }
        let stranger = {
            use zenoh::Wait;
            zenoh::open(zc).wait().expect("a Zenoh session")
        };
        // Until every refusal is in the log (Zenoh retries a failed connection after 1, 2,
        // 4 s), then 2 s more: whatever they sent had time to arrive.
        let t = Instant::now();
        let mut got = Vec::new();
        let named = |log: &str| {
            log.contains("peer sent no certificates")
                && log.contains("invalid peer certificate")
                && log.contains("refused a peer of run")
        };
        while t.elapsed() < Duration::from_secs(40) && !named(&a.stderr()) {
            got.extend(take(&mut rx, Duration::from_millis(200), |_| false));
        }
        got.extend(take(&mut rx, Duration::from_secs(2), |_| false));
        let stranger_peers = {
            use zenoh::Wait;
            stranger.info().peers_zid().wait().count()
        };
        stop.store(true, Ordering::Relaxed);
        drop(peers);
        (got, stranger_peers)
    });
    let (got, stranger_peers) = got;
    assert!(
        got.is_empty(),
        "{} batches from peers that must not join",
        got.len()
    );
    assert_eq!(stranger_peers, 0, "a peer without a certificate connected");
    let log = a.stderr();
    // The plaintext peer finds no TCP port to connect to (QUIC listens on UDP); the other
    // two reach the handshake and are turned away there.
    let refused = log.matches("tunnel: refused a connection").count();
    assert!(
        refused >= 2,
        "the other-CA and certificate-less peers are named: {log}"
    );
    assert!(
        log.contains("peer sent no certificates"),
        "the certificate-less peer's reason: {log}"
    );
    assert!(
        log.contains("invalid peer certificate"),
        "the other CA's certificate's reason: {log}"
    );
    assert!(
        log.contains(&format!("refused a peer of run {other_run:?}")),
        "the peer of another run is named: {log}"
    );

    // The run's own certificate joins, and its batches arrive.
    let dom_b = unique("b");
    let b = tunnel(
        &s.0,
        &dom_b,
        &run,
        &[
            "--connect",
            &addr,
            "--tls",
            ours.join("localhost").to_str().expect("utf-8"),
        ],
    );
    // As a remote worker, which acts only once the learner's policy came through.
    linked(&[&b]);
    let stop = AtomicBool::new(false);
    let got = std::thread::scope(|scope| {
        scope.spawn(|| publish(&dom_b, &run, 20, &stop));
        let got = take(&mut rx, Duration::from_secs(60), |n| n >= 40);
        stop.store(true, Ordering::Relaxed);
        got
    });
    assert_eq!(
        got.len(),
        40,
        "the run's own host delivers; tunnel: {}",
        b.stderr()
    );
    drop((a, b, rx));
    for (dom, _, _) in &bad {
        remove_domain(dom);
    }
    remove_domain(&dom_a);
    remove_domain(&dom_b);
}

/// Two remote workers' batches over TLS (QUIC, what `--tls` gives) are exactly those over
/// plaintext TCP on the loopback: every batch once, in each worker's order, the same
/// transitions (0 lost).
#[test]
fn a_tls_link_delivers_what_a_plaintext_one_does() {
    let _apart = crate::util::apart();
    let s = Scratch::new("tls-same");
    let ours = certs(&s.0, "certs", "127.0.0.1,localhost");
    const BATCHES: u64 = 40;
    let mut runs = Vec::new();
    for tls in [false, true] {
        let run = unique(if tls { "tls" } else { "tcp" });
        let (dom_a, dom_b) = (unique("a"), unique("b"));
        let port = free_port();
        let (listen, connect, a_tls, b_tls) = if tls {
            (
                format!("127.0.0.1:{port}"),
                format!("127.0.0.1:{port}"),
                vec![
                    "--tls".to_string(),
                    ours.join("127.0.0.1").display().to_string(),
                ],
                vec![
                    "--tls".to_string(),
                    ours.join("localhost").display().to_string(),
                ],
            )
        } else {
            (
                format!("tcp/127.0.0.1:{port}"),
                format!("tcp/127.0.0.1:{port}"),
                vec![],
                vec![],
            )
        };
        let mut rx = receiver(&dom_a, &run);
        let fa: Vec<&str> = ["--listen", listen.as_str()]
            .into_iter()
            .chain(a_tls.iter().map(String::as_str))
            .collect();
        let fb: Vec<&str> = ["--connect", connect.as_str()]
            .into_iter()
            .chain(b_tls.iter().map(String::as_str))
            .collect();
        let a = tunnel(&s.0, &dom_a, &run, &fa);
        let b = tunnel(&s.0, &dom_b, &run, &fb);
        // As a remote worker, which acts only once the learner's policy came through: the
        // link is up before anything is sent (a sample published before the peers meet has
        // no one to go to).
        linked(&[&a, &b]);
        let stop = AtomicBool::new(false);
        let t = Instant::now();
        let got = std::thread::scope(|scope| {
            scope.spawn(|| publish(&dom_b, &run, BATCHES, &stop));
            let got = take(&mut rx, Duration::from_secs(120), |n| {
                n >= (BATCHES * WORKERS as u64) as usize
            });
            stop.store(true, Ordering::Relaxed);
            got
        });
        let secs = t.elapsed().as_secs_f64();
        assert_eq!(
            got.len() as u64,
            BATCHES * WORKERS as u64,
            "tls {tls}: got {:?}; tunnels: {} / {}",
            got.iter().map(|(k, _)| *k).collect::<Vec<_>>(),
            a.stderr(),
            b.stderr()
        );
        eprintln!(
            "{}: {} transitions from 2 remote workers in {secs:.1} s, the link's start included",
            if tls { "TLS" } else { "TCP" },
            got.len() * 16
        );
        // Each worker's batches in order, none twice, none missing.
        for w in 0..WORKERS {
            let seqs: Vec<u64> = got
                .iter()
                .filter(|((gw, _), _)| *gw == w)
                .map(|((_, q), _)| *q)
                .collect();
            assert_eq!(
                seqs,
                (0..BATCHES).collect::<Vec<_>>(),
                "worker {w}, tls {tls}"
            );
        }
        let mut content: Vec<Arrived> = got;
        content.sort();
        runs.push(content);
        drop((a, b, rx));
        remove_domain(&dom_a);
        remove_domain(&dom_b);
    }
    assert_eq!(runs[0], runs[1], "TLS delivers the same transitions as TCP");
    let expected: Vec<Vec<[u32; 4]>> = (0..WORKERS)
        .flat_map(|w| (0..BATCHES).map(move |q| batch(w, q).iter().map(digest).collect()))
        .collect();
    let sent: Vec<Vec<[u32; 4]>> = runs[1].iter().map(|(_, d)| d.clone()).collect();
    assert_eq!(sent, expected, "and they are the ones sent");
}

/// Plaintext off the loopback is refused before anything starts, with how to set up TLS
/// and how to opt out; `--insecure` runs, warning on every start.
#[test]
fn plaintext_off_the_loopback_needs_insecure() {
    let _apart = crate::util::apart();
    let s = Scratch::new("tls-refuse");
    let port = free_port();
    let open = format!("tcp/0.0.0.0:{port}");
    let run = unique("plain");
    for args in [
        vec![
            "train",
            "--run",
            &run,
            "--algos",
            "masked-dqn",
            "--steps",
            "100",
            "--workers",
            "0",
            "--remote-workers",
            "1",
            "--listen",
            &open,
        ],
        vec![
            "workers",
            "--run",
            &run,
            "--first",
            "0",
            "--connect",
            "10.9.9.9:7447",
        ],
        vec!["tunnel", "--run", &run, "--listen", &open],
    ] {
        let t = Instant::now();
        let o = hvacrl(&s.0, &args);
        let plaintext = [
            "refusing plaintext endpoint",
            "hvacrl tunnel certs",
            "--insecure",
        ];
        assert_fails_naming(&o, &plaintext);
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "{args:?} refused only after {:?}",
            t.elapsed()
        );
    }
    let dom = unique("insecure");
    let mut t = tunnel(&s.0, &dom, &run, &["--listen", &open, "--insecure"]);
    let started = Instant::now();
    while !t.stderr().contains("WARNING: --insecure") {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "no warning: {}",
            t.stderr()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(t.stderr().contains(&open), "{}", t.stderr());
    t.kill9();
    remove_domain(&dom);
}
