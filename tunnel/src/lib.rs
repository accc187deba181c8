//! A run's iceoryx2 services on other hosts: iceoryx2's link tunnel
//! (`iceoryx2-link`, `iceoryx2-link-tunnel`) over its Zenoh carrier.
//!
//! A tunnel on each host exports the local services its filter admits and mirrors those
//! the peers export; samples cross both ways. The filter is the caller's (for the
//! pipeline: a run's policy, remote transitions and receipts), so nothing else leaves the
//! host. iceoryx2 0.10's link carries publish/subscribe and event services only, not
//! request/response: a remote host runs its own mask service.
//!
//! Zenoh is configured from the endpoints given (`listen`, `connect`), with multicast
//! scouting off (peers are named, never searched for on the network) and blocking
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
}

impl TunnelSpec {
    /// Whether it names a way to meet a peer at all.
    pub fn is_empty(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty() && self.zenoh_config.is_none()
    }
}

/// A Zenoh endpoint from what a user typed: `tcp/HOST:PORT` as is, `HOST:PORT` as TCP.
pub fn endpoint(text: &str) -> Result<String, TunnelError> {
    let t = text.trim();
    let e = if t.contains('/') {
        t.to_string()
    } else {
        format!("tcp/{t}")
    };
    e.parse::<zenoh::config::EndPoint>().map_err(|err| {
        TunnelError::Config(format!(
            "{text:?} is not a Zenoh endpoint ({err}); expected e.g. tcp/10.0.0.2:7447 or 10.0.0.2:7447"
        ))
    })?;
    Ok(e)
}

/// Key expressions of the Zenoh carrier's sample channels.
const CHANNELS: &str = "iox2/v1/channel/**";

/// The Zenoh configuration of a tunnel.
pub fn zenoh_config(spec: &TunnelSpec) -> Result<zenoh::Config, TunnelError> {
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
    let list = |v: &[String]| -> Result<String, TunnelError> {
        let quoted: Result<Vec<String>, TunnelError> = v
            .iter()
            .map(|e| Ok(format!("{:?}", endpoint(e)?)))
            .collect();
        Ok(format!("[{}]", quoted?.join(",")))
    };
    if spec.zenoh_config.is_none() {
        set(&mut c, "mode", "\"peer\"".into())?;
        // Peers are named, not searched for: nothing goes to the network's multicast group.
        set(&mut c, "scouting/multicast/enabled", "false".into())?;
    }
    if !spec.listen.is_empty() {
        set(&mut c, "listen/endpoints", list(&spec.listen)?)?;
    }
    if !spec.connect.is_empty() {
        set(&mut c, "connect/endpoints", list(&spec.connect)?)?;
    }
    // A full network holds the sender back rather than dropping samples.
    set(
        &mut c,
        "qos/publication",
        format!(r#"[{{ key_exprs: ["{CHANNELS}"], config: {{ congestion_control: "block" }} }}]"#),
    )?;
    Ok(c)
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
    admit: impl Fn(&str) -> bool + 'static,
    stop: &AtomicBool,
    mut status: impl FnMut(&TunnelStatus),
) -> Result<(), TunnelError> {
    let zcfg = zenoh_config(spec)?;
    let session = {
        use zenoh::Wait;
        zenoh::open(zcfg)
            .wait()
            .map_err(|e| TunnelError::Zenoh(format!("cannot open a session: {e}")))?
    };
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
        if last_status.elapsed() >= Duration::from_secs(1) {
            s.bridged = !link.bridges().empty();
            s.peers = {
                use zenoh::Wait;
                session.info().peers_zid().wait().count()
            };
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
        assert_eq!(endpoint("10.0.0.2:7447").unwrap(), "tcp/10.0.0.2:7447");
        assert_eq!(endpoint("udp/[::1]:7447").unwrap(), "udp/[::1]:7447");
        let e = endpoint("nonsense/").unwrap_err().to_string();
        assert!(e.contains("\"nonsense/\"") && e.contains("expected"), "{e}");
    }

    #[test]
    fn a_tunnel_without_endpoints_is_refused() {
        let e = zenoh_config(&TunnelSpec::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("--listen") && e.contains("--connect"), "{e}");
    }

    #[test]
    fn the_configuration_names_its_peers_and_never_scouts() {
        let spec = TunnelSpec {
            listen: vec!["127.0.0.1:17447".into()],
            connect: vec!["tcp/127.0.0.1:17448".into()],
            zenoh_config: None,
        };
        let c = zenoh_config(&spec).unwrap();
        let get = |k: &str| c.get_json(k).unwrap();
        assert_eq!(get("scouting/multicast/enabled"), "false");
        assert!(get("listen/endpoints").contains("tcp/127.0.0.1:17447"));
        assert!(get("connect/endpoints").contains("tcp/127.0.0.1:17448"));
        assert!(
            get("qos/publication").contains("block"),
            "{}",
            get("qos/publication")
        );
    }
}
