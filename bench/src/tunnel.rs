//! `hvacrl bench tunnel`: what the tunnel (iceoryx2's link tunnel over Zenoh) adds over
//! local shared memory.
//!
//! Two iceoryx2 domains in this process play two hosts (`hvacrl_ipc::in_domain`): host B's
//! publishers send through B's tunnel, Zenoh over TCP on the loopback interface, A's
//! tunnel, to A's subscriber. The same code measures the same thing inside one domain,
//! without a tunnel.
//!
//! - Throughput: the pipeline's own remote sender (with its window of receipts) and the
//!   learner's remote receiver, as in `hvacrl bench pipeline`'s transport part.
//! - Round trip: a mask-sized request (`MaskRequest`, 552 bytes) or a batch of them, answered
//!   by an echo on the other host, one at a time; the latency a worker would see per mask
//!   if its requests crossed the network (iceoryx2 0.10's link does not carry the mask
//!   service's request/response, so the benchmark uses two publish/subscribe services).
//!
//! The loopback has no wire latency or bandwidth limit: the figures are the tunnel's own
//! cost (copies, Zenoh's protocol, TCP through the kernel); a real network adds to them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hvacrl_ipc::{in_domain, names, node, remove_domain};
use hvacrl_pipeline::ipc::{
    tunnelled_services, IpcLimits, IpcTransitionReceiver, IpcTransitionSender, TunnelledServices,
};
use hvacrl_pipeline::transport::TransitionReceiver;
use hvacrl_schema::MaskRequest;
use hvacrl_tunnel::TunnelSpec;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;

use crate::pipeline::{point, publisher_loop, shared, subscriber_loop, unique, TransportPoint};

/// Round trips of one size.
#[derive(Clone, Debug, Serialize)]
pub struct RoundTrip {
    /// `tunnel` or `shared-memory`.
    pub path: String,
    /// Mask requests per message.
    pub requests: usize,
    pub bytes: usize,
    pub round_trips: usize,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub mean_us: f64,
}

/// A free TCP port on the loopback.
/// A loopback port free for both TCP and UDP (QUIC, what `--tls` uses, listens on UDP).
pub fn free_port() -> Result<u16, String> {
    for _ in 0..100 {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .map_err(|e| format!("no free loopback port: {e}"))?;
        if std::net::UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    Err("no loopback port free for both TCP and UDP".into())
}

/// How the two tunnels of a benchmark meet, on the loopback.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Link {
    /// Plaintext TCP.
    Tcp,
    /// QUIC (TLS 1.3 over UDP) with mutual authentication, what `--tls` uses: certificates
    /// made for the run (`hvacrl_tunnel::make_certs`) as `hvacrl tunnel certs` makes them.
    Quic,
    /// Zenoh's TLS-over-TCP link, the same certificates.
    TlsTcp,
}

impl Link {
    fn protocol(self) -> &'static str {
        match self {
            Link::Tcp => "tcp",
            Link::Quic => "quic",
            Link::TlsTcp => "tls",
        }
    }

    pub const ALL: [Link; 3] = [Link::Tcp, Link::Quic, Link::TlsTcp];
}

/// A run's TLS files for the two hosts of a benchmark (`127.0.0.1` listens, `localhost`
/// connects), removed on drop.
struct Certs {
    root: std::path::PathBuf,
}

impl Certs {
    fn new() -> Result<Certs, String> {
        let root = std::env::temp_dir().join(unique("certs"));
        hvacrl_tunnel::make_certs(&root, &["127.0.0.1".into(), "localhost".into()], 1)
            .map_err(|e| e.to_string())?;
        Ok(Certs { root })
    }
}

impl Drop for Certs {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.root);
    }
}

/// Two tunnels, in domains `a` (listening) and `b` (connecting), carrying the services
/// `admit` accepts, until `stop`; over `link`.
#[allow(clippy::too_many_arguments)]
fn tunnels<'s>(
    scope: &'s std::thread::Scope<'s, '_>,
    a: &'s str,
    b: &'s str,
    run: &'s str,
    lim: &'s IpcLimits,
    admit: fn(&str, &str) -> bool,
    stop: &'s AtomicBool,
    link: Link,
    certs: Option<&Certs>,
) -> Result<(), String> {
    let port = free_port()?;
    let addr = format!("{}/127.0.0.1:{port}", link.protocol());
    let tls = |host: &str| certs.map(|c| c.root.join(host));
    for (domain, spec) in [
        (
            a,
            TunnelSpec {
                listen: vec![addr.clone()],
                tls: tls("127.0.0.1"),
                ..TunnelSpec::default()
            },
        ),
        (
            b,
            TunnelSpec {
                connect: vec![addr.clone()],
                tls: tls("localhost"),
                ..TunnelSpec::default()
            },
        ),
    ] {
        scope.spawn(move || {
            in_domain(domain, || {
                let r = TunnelledServices::open(run, lim)
                    .map_err(|e| e.to_string())
                    .and_then(|held| {
                        let n = node("tunnel", run, false).map_err(|e| e.to_string())?;
                        let identity = hvacrl_tunnel::RunIdentity {
                            run: run.to_string(),
                            fingerprint: hvacrl_schema::schema_fingerprint(),
                        };
                        let run = run.to_string();
                        hvacrl_tunnel::run(
                            n,
                            &spec,
                            &identity,
                            move |s| admit(&run, s),
                            stop,
                            |_| {},
                        )
                        .map_err(|e| e.to_string())?;
                        drop(held);
                        Ok(())
                    });
                if let Err(e) = r {
                    eprintln!("tunnel in domain {domain}: {e}");
                }
            })
        });
    }
    Ok(())
}

fn pipeline_services(run: &str, name: &str) -> bool {
    tunnelled_services(run).iter().any(|s| s == name)
}

/// Transitions/s from `publishers` workers on host B to the learner's receiver on A,
/// over `link`.
pub fn throughput(
    publishers: usize,
    batch: usize,
    window: u64,
    seconds: f64,
    link: Link,
) -> Result<TransportPoint, String> {
    let certs = match link {
        Link::Quic | Link::TlsTcp => Some(Certs::new()?),
        Link::Tcp => None,
    };
    let (run, a, b) = (unique("tun"), unique("a"), unique("b"));
    let lim = IpcLimits {
        max_workers: publishers + 2,
        queue_batches: 4 * publishers,
        max_batch: batch,
        snapshot_bytes: 1,
        window_batches: window as usize,
    };
    let s = shared();
    let stop = AtomicBool::new(false);
    let mut rx = in_domain(&a, || {
        IpcTransitionReceiver::connect(&run, &lim).and_then(|r| r.with_remote(&run, &lim))
    })
    .map_err(|e| e.to_string())?;
    let out = std::thread::scope(|scope| -> Result<_, String> {
        tunnels(
            scope,
            &a,
            &b,
            &run,
            &lim,
            pipeline_services,
            &stop,
            link,
            certs.as_ref(),
        )?;
        for w in 0..publishers {
            let (s, run, b, lim) = (&s, &run, &b, &lim);
            scope.spawn(move || {
                let tx = in_domain(b, || {
                    IpcTransitionSender::connect_remote(run, &format!("bench-{w}"), lim, window)
                });
                match tx {
                    Ok(mut tx) => publisher_loop(&mut tx, s, run, w as u32, batch),
                    Err(e) => eprintln!("publisher {w}: {e}"),
                }
            });
        }
        // Wait for the link to carry the first batch, then measure.
        let t = Instant::now();
        let mut first = false;
        while !first {
            if t.elapsed() > Duration::from_secs(30) {
                s.stop.store(true, Ordering::Relaxed);
                stop.store(true, Ordering::Relaxed);
                return Err("no batch crossed the tunnel within 30 s".into());
            }
            match rx.receive(&mut |_, _| first = true) {
                Ok(true) => {}
                Ok(false) => std::thread::sleep(Duration::from_millis(1)),
                Err(e) => {
                    s.stop.store(true, Ordering::Relaxed);
                    stop.store(true, Ordering::Relaxed);
                    return Err(e.to_string());
                }
            }
        }
        let r = subscriber_loop(&mut rx, &s, Duration::from_millis(500), seconds);
        stop.store(true, Ordering::Relaxed);
        Ok(r)
    })?;
    drop(rx);
    remove_domain(&a);
    remove_domain(&b);
    Ok(point(
        &format!("tunnel {} (window {window})", link.protocol()),
        publishers,
        batch,
        &s,
        out,
    ))
}

fn ping_pong_services(run: &str, name: &str) -> bool {
    name == names::bench_ping(run) || name == names::bench_pong(run)
}

type Bytes =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;

/// Service `name` ([`names::bench_ping`] or [`names::bench_pong`]).
fn open(n: &Node<ipc::Service>, name: &str) -> Result<Bytes, String> {
    let sn: iceoryx2::service::service_name::ServiceName =
        name.try_into().map_err(|e| format!("{name}: {e:?}"))?;
    n.service_builder(&sn)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(16)
        .history_size(0)
        .max_publishers(4)
        .max_subscribers(4)
        .max_nodes(8)
        .open_or_create()
        .map_err(|e| format!("{name}: {e:?}"))
}

/// A subscriber and a publisher on the ping-pong services.
type PingPongPorts = (
    Subscriber<ipc::Service, [u8], ()>,
    Publisher<ipc::Service, [u8], ()>,
);

/// On `n`, a subscriber and a publisher (of messages up to `bytes` long) on the ping-pong
/// services: the echo (`echo` true) listens on ping and answers on pong, the requester
/// the other way round.
fn ping_pong_ports(
    n: &Node<ipc::Service>,
    run: &str,
    echo: bool,
    bytes: usize,
) -> Result<PingPongPorts, String> {
    let (ping, pong) = (
        open(n, &names::bench_ping(run))?,
        open(n, &names::bench_pong(run))?,
    );
    let (listen, answer) = if echo { (ping, pong) } else { (pong, ping) };
    let sub = listen
        .subscriber_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let publ = answer
        .publisher_builder()
        .initial_max_slice_len(bytes)
        .create()
        .map_err(|e| format!("{e:?}"))?;
    Ok((sub, publ))
}

/// Round trips of `requests` mask requests per message, for about `seconds`; through the
/// tunnel, or (`tunnel` false) within one domain.
pub fn round_trip(requests: usize, seconds: f64, tunnel: bool) -> Result<RoundTrip, String> {
    let (run, a, b) = (unique("rtt"), unique("a"), unique("b"));
    let bytes = requests.max(1) * std::mem::size_of::<MaskRequest>();
    let far = if tunnel { b.clone() } else { a.clone() };
    let stop = AtomicBool::new(false);
    let lim = IpcLimits {
        max_workers: 1,
        queue_batches: 1,
        max_batch: 1,
        snapshot_bytes: 1,
        window_batches: 16,
    };
    // Both hosts' services first, with their settings (a tunnel that finds a service only
    // on the far side mirrors it with iceoryx2's defaults).
    let mut held = Vec::new();
    for d in [&a, &b] {
        in_domain(d, || -> Result<(), String> {
            let n = node("hold", &run, false).map_err(|e| e.to_string())?;
            held.push((
                open(&n, &names::bench_ping(&run))?,
                open(&n, &names::bench_pong(&run))?,
                n,
            ));
            Ok(())
        })?;
    }
    let ready = AtomicBool::new(false);
    let mut times = std::thread::scope(|scope| -> Result<Vec<f64>, String> {
        if tunnel {
            tunnels(
                scope,
                &a,
                &b,
                &run,
                &lim,
                ping_pong_services,
                &stop,
                Link::Tcp,
                None,
            )?;
        }
        // The echo on host A.
        let (run_e, a_e, stop_e) = (&run, &a, &stop);
        let ready_e = &ready;
        scope.spawn(move || {
            let r = in_domain(a_e, || -> Result<(), String> {
                let n = node("echo", run_e, false).map_err(|e| e.to_string())?;
                let (sub, publ) = ping_pong_ports(&n, run_e, true, bytes)?;
                ready_e.store(true, Ordering::Release);
                while !stop_e.load(Ordering::Relaxed) {
                    match sub.receive() {
                        Ok(Some(s)) => {
                            let out = publ
                                .loan_slice_uninit(s.payload().len())
                                .map_err(|e| format!("{e:?}"))?;
                            out.write_from_slice(s.payload())
                                .send()
                                .map_err(|e| format!("{e:?}"))?;
                        }
                        Ok(None) => std::hint::spin_loop(),
                        Err(e) => return Err(format!("{e:?}")),
                    }
                }
                Ok(())
            });
            if let Err(e) = r {
                eprintln!("echo: {e}");
            }
        });
        while !ready.load(Ordering::Acquire) {
            std::thread::sleep(Duration::from_millis(5));
        }
        // The requester on host B (or A).
        let r = in_domain(&far, || -> Result<Vec<f64>, String> {
            let n = node("ask", &run, false).map_err(|e| e.to_string())?;
            let (sub, publ) = ping_pong_ports(&n, &run, false, bytes)?;
            let mut msg = vec![0u8; bytes];
            let mut times = Vec::new();
            let started = Instant::now();
            let mut seq = 0u64;
            // Until the link carries the first answer, ask again every 100 ms.
            while started.elapsed().as_secs_f64() < seconds + 30.0 {
                if times.len() > 50 && started.elapsed().as_secs_f64() > seconds {
                    break;
                }
                seq += 1;
                msg[..8].copy_from_slice(&seq.to_le_bytes());
                let t = Instant::now();
                let out = publ
                    .loan_slice_uninit(bytes)
                    .map_err(|e| format!("{e:?}"))?;
                out.write_from_slice(&msg)
                    .send()
                    .map_err(|e| format!("{e:?}"))?;
                let answered = loop {
                    match sub.receive() {
                        Ok(Some(s)) if s.payload()[..8] == seq.to_le_bytes() => break true,
                        Ok(_) if t.elapsed() > Duration::from_millis(100) => break false,
                        Ok(_) => std::hint::spin_loop(),
                        Err(e) => return Err(format!("{e:?}")),
                    }
                };
                if answered {
                    times.push(t.elapsed().as_secs_f64() * 1e6);
                }
            }
            Ok(times)
        });
        stop.store(true, Ordering::Relaxed);
        r
    })?;
    drop(held);
    remove_domain(&a);
    remove_domain(&b);
    if times.len() < 10 {
        return Err(format!("only {} round trips were answered", times.len()));
    }
    // The first answers include the link's start.
    times.drain(..times.len() / 20);
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    times.sort_by(f64::total_cmp);
    let q = |p: f64| times[((times.len() - 1) as f64 * p) as usize];
    Ok(RoundTrip {
        path: if tunnel { "tunnel" } else { "shared-memory" }.into(),
        requests,
        bytes,
        round_trips: times.len(),
        p50_us: q(0.5),
        p90_us: q(0.9),
        p99_us: q(0.99),
        mean_us: mean,
    })
}
