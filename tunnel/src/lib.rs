//! A run's iceoryx2 services on other hosts: iceoryx2's link tunnel
//! (`iceoryx2-link`, `iceoryx2-link-tunnel`) over its Zenoh carrier.
//!
//! A tunnel on each host exports the local services its filter admits and mirrors those
//! the peers export; samples cross both ways. The filter is the caller's (for the
//! pipeline: a run's policy, remote transitions and receipts), so nothing else leaves the
//! host. iceoryx2 0.10's link carries publish/subscribe and event services only, not
//! request/response: a remote host runs its own mask service.
//!
//! Who may join: with a host's TLS files ([`tls`], `--tls DIR`) Zenoh's TLS link runs with
//! mutual authentication, so only peers holding a certificate of the run's CA connect;
//! plaintext endpoints off the loopback are refused unless the caller says `insecure`
//! ([`tls::check_endpoints`]). Peers of another run id or schema that did connect are
//! named in the log and their services never bridged ([`refusals`]).
//!
//! Zenoh is configured from the endpoints given (`listen`, `connect`; nothing else is
//! listened on, where Zenoh's default would open a TCP port on every interface), with
//! multicast scouting off (peers are named, never searched for on the network) and blocking
//! congestion control on the tunnel's channels, so a slow network holds the publishers
//! back instead of dropping samples. A lost connection is re-established by Zenoh; the
//! link's bridges stay open meanwhile, so neither side restarts.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::service::service_name::ServiceName;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;

pub mod refusals;
pub mod tls;

pub use refusals::{refusal_layer, refused_connections};
pub use tls::{make_certs, TlsFiles};

/// Why a tunnel could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum TunnelError {
    #[error("{0}")]
    Config(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

/// Where a tunnel meets its peers.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TunnelSpec {
    /// Zenoh endpoints to listen on (`tcp/0.0.0.0:7447`; `host:port` means TCP).
    pub listen: Vec<String>,
    /// Zenoh endpoints of peers to connect to.
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from; the endpoints above are added.
    pub zenoh_config: Option<PathBuf>,
    /// This host's TLS directory (`hvacrl tunnel certs`: `ca.pem`, `cert.pem`, `key.pem`):
    /// TLS with mutual authentication, `HOST:PORT` endpoints meaning `quic/HOST:PORT`.
    pub tls: Option<PathBuf>,
    /// Allow plaintext endpoints off the loopback (warned about on every start).
    pub insecure: bool,
}

impl TunnelSpec {
    /// Whether it names a way to meet a peer at all.
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty() && self.zenoh_config.is_none()
    }
}

/// A Zenoh endpoint from what a user typed: `PROTO/HOST:PORT` as is; `HOST:PORT` as QUIC
/// (TLS 1.3 over UDP, [`tls::SECURE_PROTOCOL`]) with TLS files (`tls`), as TCP without.
pub fn endpoint(text: &str, tls: bool) -> Result<String, TunnelError> {
    let t = text.trim();
    let e = if t.contains('/') {
        t.to_string()
    } else if tls {
        format!("{}/{t}", tls::SECURE_PROTOCOL)
    } else {
        format!("tcp/{t}")
    };
    e.parse::<zenoh::config::EndPoint>().map_err(|err| {
        TunnelError::Config(format!(
            "{text:?} is not a Zenoh endpoint ({err}); expected e.g. quic/10.0.0.2:7447 or 10.0.0.2:7447"
        ))
    })?;
    Ok(e)
}

/// Every endpoint string in a Zenoh setting's JSON (a list, or lists per mode).
fn endpoints_in(key: &str, json: &str) -> Result<Vec<String>, TunnelError> {
    fn walk(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            serde_json::Value::Object(o) => o.values().for_each(|x| walk(x, out)),
            _ => {}
        }
    }
    let v = serde_json::from_str::<serde_json::Value>(json).map_err(|e| {
        TunnelError::Config(format!(
            "cannot read the Zenoh setting {key} ({e}) to check its endpoints: {json}"
        ))
    })?;
    let mut out = Vec::new();
    walk(&v, &mut out);
    Ok(out)
}

/// The TLS settings a Zenoh configuration file could give inline, replacing `--tls`'s
/// files.
const INLINE_TLS: [&str; 5] = [
    "root_ca_certificate_base64",
    "listen_private_key_base64",
    "listen_certificate_base64",
    "connect_private_key_base64",
    "connect_certificate_base64",
];

/// A tunnel's Zenoh configuration, checked.
pub struct Plan {
    pub zenoh: zenoh::Config,
    /// Plaintext endpoints off the loopback that `insecure` let through.
    pub exposed: Vec<String>,
}

/// Key expressions of the Zenoh carrier's sample channels.
const CHANNELS: &str = "iox2/v1/channel/**";

/// The Zenoh configuration of a tunnel, refused when it would listen on or connect to a
/// plaintext endpoint off the loopback without `insecure`, or name TLS files that are not
/// there.
pub fn plan(spec: &TunnelSpec) -> Result<Plan, TunnelError> {
    if spec.is_empty() {
        return Err(TunnelError::Config(
            "a tunnel needs --listen ADDR or --connect ADDR (or [tunnel] listen / connect, or a zenoh_config file)"
                .into(),
        ));
    }
    let mut c = match &spec.zenoh_config {
        Some(f) => zenoh::Config::from_file(f).map_err(|e| {
            TunnelError::Config(format!(
                "reading the Zenoh configuration {}: {e}",
                f.display()
            ))
        })?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| TunnelError::Config(format!("Zenoh setting {key} = {value}: {e}")))
    };
    let tls = spec.tls.as_deref().map(TlsFiles::in_dir);
    let list = |v: &[String]| -> Result<String, TunnelError> {
        let quoted: Result<Vec<String>, TunnelError> = v
            .iter()
            .map(|e| Ok(format!("{:?}", endpoint(e, tls.is_some())?)))
            .collect();
        Ok(format!("[{}]", quoted?.join(",")))
    };
    if spec.zenoh_config.is_none() {
        set(&mut c, "mode", "\"peer\"".into())?;
        // Peers are named, not searched for: nothing goes to the network's multicast group,
        // and no peer connects to addresses another peer told it of (gossip), which no
        // check here would have seen.
        set(&mut c, "scouting/multicast/enabled", "false".into())?;
        set(&mut c, "scouting/gossip/enabled", "false".into())?;
    }
    // Only what was asked for is listened on: Zenoh's own default (a peer listens on
    // tcp/[::]:0, every interface) would open a plaintext port even on a host that only
    // connects. A file that leaves the setting at Zenoh's default gets the same.
    let zenoh_default = zenoh::Config::default().get_json("listen/endpoints").ok();
    if !spec.listen.is_empty()
        || spec.zenoh_config.is_none()
        || c.get_json("listen/endpoints").ok() == zenoh_default
    {
        set(&mut c, "listen/endpoints", list(&spec.listen)?)?;
    }
    if !spec.connect.is_empty() {
        set(&mut c, "connect/endpoints", list(&spec.connect)?)?;
    }
    if let Some(f) = &tls {
        f.check()?;
        let path = |p: &std::path::Path| format!("{:?}", p.display().to_string());
        let link = "transport/link/tls";
        set(&mut c, &format!("{link}/root_ca_certificate"), path(&f.ca))?;
        for side in ["listen", "connect"] {
            set(&mut c, &format!("{link}/{side}_certificate"), path(&f.cert))?;
            set(&mut c, &format!("{link}/{side}_private_key"), path(&f.key))?;
        }
        // Both ends show a certificate of the run's CA, and the one connecting checks that
        // the listener's names the host it meant to reach.
        set(&mut c, &format!("{link}/enable_mtls"), "true".into())?;
        set(
            &mut c,
            &format!("{link}/verify_name_on_connect"),
            "true".into(),
        )?;
    }
    let mut endpoints = Vec::new();
    for key in ["listen/endpoints", "connect/endpoints"] {
        let j = c
            .get_json(key)
            .map_err(|e| TunnelError::Config(format!("Zenoh setting {key}: {e}")))?;
        endpoints.extend(endpoints_in(key, &j)?);
    }
    let exposed = tls::check_endpoints(&endpoints, tls.as_ref(), spec.insecure)?;
    if let Some(file) = &spec.zenoh_config {
        let on = |key: &str| c.get_json(key).is_ok_and(|v| v.contains("true"));
        if !spec.insecure && (on("scouting/multicast/enabled") || on("scouting/gossip/enabled")) {
            return Err(TunnelError::Config(format!(
                "{}: set scouting/multicast/enabled and scouting/gossip/enabled to false: a tunnel meets only the peers it names (or add --insecure)",
                file.display()
            )));
        }
        if tls.is_some() {
            for k in INLINE_TLS {
                let key = format!("transport/link/tls/{k}");
                if c.get_json(&key).is_ok_and(|v| v != "null") {
                    return Err(TunnelError::Config(format!(
                        "{}: {key} would replace the files of --tls; remove it",
                        file.display()
                    )));
                }
            }
        }
    }
    // A full network holds the sender back rather than dropping samples.
    set(
        &mut c,
        "qos/publication",
        format!(r#"[{{ key_exprs: ["{CHANNELS}"], config: {{ congestion_control: "block" }} }}]"#),
    )?;
    Ok(Plan { zenoh: c, exposed })
}

/// Who a tunnel is: the pipeline run it carries and the schema of its build. Peers that
/// say otherwise are named in the log and their services never bridged.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunIdentity {
    pub run: String,
    pub fingerprint: u64,
}

/// What a running tunnel reports, about once a second.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TunnelStatus {
    /// Discovery cycles and propagation rounds so far.
    pub discoveries: u64,
    pub rounds: u64,
    /// Whether any service is bridged now.
    pub bridged: bool,
    /// Cycles that failed (each is retried; the link stays usable).
    pub discovery_errors: u64,
    pub propagation_errors: u64,
    /// Zenoh peers this tunnel is connected to now.
    pub peers: usize,
    /// Connections TLS refused, and authenticated peers of another run or schema seen.
    pub refused_connections: u64,
    pub foreign_peers: u64,
}

/// Set (with `IOX2_LOG_LEVEL=Trace`) to log what every bridge moved in each round.
pub const TRACE_ENV: &str = "HVACRL_TUNNEL_TRACE";

/// How often the tunnel looks for services that came or went on either side.
const DISCOVERY: Duration = Duration::from_millis(100);
/// Longest and shortest nap between propagation rounds.
const POLL: Duration = Duration::from_millis(1);
const MIN_NAP: Duration = Duration::from_micros(50);

/// Run a tunnel for the services `admit` accepts by name until `stop` is set. `node` is
/// this host's iceoryx2 node for the tunnel (its domain is the host's).
pub fn run(
    node: Node<ipc::Service>,
    spec: &TunnelSpec,
    identity: &RunIdentity,
    admit: impl Fn(&str) -> bool + 'static,
    stop: &AtomicBool,
    mut status: impl FnMut(&TunnelStatus),
) -> Result<(), TunnelError> {
    use zenoh::Wait;
    let plan = plan(spec)?;
    if !plan.exposed.is_empty() {
        // Printed whatever the log filter: it is said on every start.
        eprintln!("{}", tls::insecure_warning(&plan.exposed));
    }
    let session = zenoh::open(plan.zenoh)
        .wait()
        .map_err(|e| TunnelError::Zenoh(format!("cannot open a session: {e}")))?;
    // Who this tunnel is, for its peers; and who they are.
    let own = refusals::token_key(&identity.run, identity.fingerprint);
    let _token = session
        .liveliness()
        .declare_token(own.as_str())
        .wait()
        .map_err(|e| TunnelError::Zenoh(format!("cannot declare the run's token {own}: {e}")))?;
    let (seen_tx, seen_rx) = std::sync::mpsc::channel::<String>();
    let _peers = session
        .liveliness()
        .declare_subscriber(format!("{}/**", refusals::TOKENS))
        .history(true)
        .callback(move |sample| {
            if sample.kind() == zenoh::sample::SampleKind::Put {
                let _ = seen_tx.send(sample.key_expr().as_str().to_string());
            }
        })
        .wait()
        .map_err(|e| TunnelError::Zenoh(format!("cannot watch the peers' tokens: {e}")))?;
    let mut named = std::collections::HashSet::new();
    let carrier = ZenohCarrier::open(session.clone())
        .map_err(|e| TunnelError::Zenoh(format!("cannot start the carrier: {e}")))?;
    let config = node.config().clone();
    let tunnel = Tunnel::new(carrier, &config);
    let mut link =
        Link::new(node, tunnel).with_filter(move |name: &ServiceName| admit(name.as_str()));
    if std::env::var_os(TRACE_ENV).is_some() {
        // What every bridge moved, each round, at iceoryx2's trace level.
        link = link.with_monitoring();
    }
    let listener = link
        .listener()
        .map_err(|e| TunnelError::Ipc(format!("cannot create the tunnel's wake-up: {e:?}")))?;
    let mut s = TunnelStatus::default();
    let mut last_discovery: Option<Instant> = None;
    let mut last_status = Instant::now();
    let mut nap = MIN_NAP;
    while !stop.load(Ordering::Relaxed) {
        if last_discovery.is_none_or(|t| t.elapsed() >= DISCOVERY) {
            if link.discover().is_err() {
                s.discovery_errors += 1;
            }
            s.discoveries += 1;
            last_discovery = Some(Instant::now());
        }
        if link.propagate().is_err() {
            s.propagation_errors += 1;
        }
        s.rounds += 1;
        while let Ok(key) = seen_rx.try_recv() {
            if key == own || !named.insert(key.clone()) {
                continue;
            }
            s.foreign_peers += 1;
            let (who, what) = match refusals::parse_token(&key) {
                Some((run, fp)) if run == identity.run => (
                    format!("run {run:?} (schema fingerprint {fp:#018x})"),
                    "the learner refuses its batches (another build's schema)",
                ),
                Some((run, fp)) => (
                    format!("run {run:?} (schema fingerprint {fp:#018x})"),
                    "none of its services are bridged",
                ),
                None => (
                    format!("an unreadable identity {key:?}"),
                    "only this run's services are bridged",
                ),
            };
            let m = format!(
                "tunnel: refused a peer of {who}: this tunnel carries run {:?} (schema fingerprint {:#018x}); {what}. Start every host with the same --run and the same hvacrl build",
                identity.run, identity.fingerprint
            );
            eprintln!("{m}");
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            s.bridged = !link.bridges().empty();
            s.peers = session.info().peers_zid().wait().count();
            s.refused_connections = refused_connections();
            status(&s);
            last_status = Instant::now();
        }
        // The listener's timed wait sleeps ~10 ms whatever the timeout: ask it without
        // waiting, and nap. An arrival from Zenoh brings the nap back to its shortest;
        // otherwise it doubles up to POLL, the most a local sample waits.
        let mut woken = false;
        let _ = listener.try_wait(|_| woken = true);
        nap = if woken { MIN_NAP } else { (nap * 2).min(POLL) };
        std::thread::sleep(nap);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_take_tcp_by_default_and_bad_ones_are_named() {
        assert_eq!(
            endpoint("10.0.0.2:7447", false).unwrap(),
            "tcp/10.0.0.2:7447"
        );
        assert_eq!(
            endpoint("10.0.0.2:7447", true).unwrap(),
            "quic/10.0.0.2:7447"
        );
        assert_eq!(
            endpoint("tls/10.0.0.2:7447", true).unwrap(),
            "tls/10.0.0.2:7447"
        );
        assert_eq!(endpoint("udp/[::1]:7447", true).unwrap(), "udp/[::1]:7447");
        let e = endpoint("nonsense/", false).unwrap_err().to_string();
        assert!(e.contains("\"nonsense/\"") && e.contains("expected"), "{e}");
    }

    #[test]
    fn a_tunnel_without_endpoints_is_refused() {
        let e = plan(&TunnelSpec::default()).err().unwrap().to_string();
        assert!(e.contains("--listen") && e.contains("--connect"), "{e}");
    }

    #[test]
    fn the_configuration_names_its_peers_and_never_scouts() {
        let spec = TunnelSpec {
            listen: vec!["127.0.0.1:17447".into()],
            connect: vec!["tcp/127.0.0.1:17448".into()],
            ..TunnelSpec::default()
        };
        let c = plan(&spec).ok().unwrap().zenoh;
        let get = |k: &str| c.get_json(k).unwrap();
        assert_eq!(get("scouting/multicast/enabled"), "false");
        assert_eq!(get("scouting/gossip/enabled"), "false");
        assert!(get("listen/endpoints").contains("tcp/127.0.0.1:17447"));
        assert!(get("connect/endpoints").contains("tcp/127.0.0.1:17448"));
        assert!(
            get("qos/publication").contains("block"),
            "{}",
            get("qos/publication")
        );
    }

    /// A tunnel that only connects listens on nothing (Zenoh's default would listen on
    /// tcp/[::]:0), and plaintext off the loopback is refused unless asked for.
    #[test]
    fn nothing_is_listened_on_unasked_and_plaintext_stays_on_the_loopback() {
        let connect_only = TunnelSpec {
            connect: vec!["127.0.0.1:17448".into()],
            ..TunnelSpec::default()
        };
        let c = plan(&connect_only).ok().unwrap().zenoh;
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        let open = TunnelSpec {
            listen: vec!["0.0.0.0:17447".into()],
            ..TunnelSpec::default()
        };
        let e = plan(&open).err().unwrap().to_string();
        assert!(
            e.contains("tcp/0.0.0.0:17447") && e.contains("--insecure"),
            "{e}"
        );
        let p = plan(&TunnelSpec {
            insecure: true,
            ..open
        })
        .ok()
        .unwrap();
        assert_eq!(p.exposed, vec!["tcp/0.0.0.0:17447".to_string()]);
    }

    /// With a host's TLS files, HOST:PORT means QUIC (TLS 1.3) with mutual authentication.
    #[test]
    fn tls_files_turn_on_mutual_authentication() {
        let out = std::env::temp_dir().join(format!("hvacrl-tunnel-tls-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let dirs = make_certs(&out, &["10.0.0.1".into()], 1).unwrap();
        let spec = TunnelSpec {
            listen: vec!["0.0.0.0:17447".into()],
            tls: Some(dirs[0].clone()),
            ..TunnelSpec::default()
        };
        let p = plan(&spec).ok().unwrap();
        assert!(p.exposed.is_empty());
        let get = |k: &str| p.zenoh.get_json(k).unwrap();
        assert!(get("listen/endpoints").contains("quic/0.0.0.0:17447"));
        assert_eq!(get("transport/link/tls/enable_mtls"), "true");
        assert!(get("transport/link/tls/root_ca_certificate").contains("ca.pem"));
        assert!(get("transport/link/tls/connect_private_key").contains("key.pem"));
        let _ = std::fs::remove_dir_all(&out);
    }
}
