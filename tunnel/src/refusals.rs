//! Peers a tunnel turned away, named in its log.
//!
//! - **Connections** that failed TLS's mutual authentication (no certificate, one from
//!   another CA, plaintext on a TLS port, a handshake that timed out) are refused inside
//!   Zenoh's QUIC and TLS links, which report each as a warning with a misleading hint
//!   about open files. [`refusal_layer`] catches those warnings and logs each as a refusal, with
//!   rustls's reason, and counts them ([`refused_connections`]).
//! - **Peers of another run** (another run id or schema fingerprint) that did
//!   authenticate are seen through a Zenoh liveliness token every tunnel declares,
//!   `hvacrl/tunnel/<fingerprint>/<run id, hex>`; the tunnel's filter never bridges
//!   their services, and [`crate::run`] names them in the log.

use std::sync::atomic::{AtomicU64, Ordering};

use tracing::field::{Field, Visit};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::Layer;

static REFUSED: AtomicU64 = AtomicU64::new(0);

/// Connections refused by TLS in this process so far.
pub fn refused_connections() -> u64 {
    REFUSED.load(Ordering::Relaxed)
}

/// Zenoh's TLS and QUIC listeners log a failed handshake as `"{error}. Hint: increase the
/// system open file limit."` (zenoh-link-tls 1.10, `accept_task`) and `"{error} Hint: …"`
/// (zenoh-link-commons 1.10, `quic::unicast`).
const ZENOH_ACCEPT_HINT: &str = " Hint: increase the system open file limit.";

/// The reason of a refused connection, from a warning of Zenoh's TLS or QUIC link.
fn refusal(message: &str) -> Option<&str> {
    let why = message.strip_suffix(ZENOH_ACCEPT_HINT)?;
    let why = why.strip_suffix('.').unwrap_or(why);
    // Zenoh's errors end with the source file and line they were made at; not the peer's.
    Some(match why.rfind(" at /") {
        Some(i) if why[i..].contains(".rs:") => &why[..i],
        _ => why,
    })
}

struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0 = value.to_string();
        }
    }
}

struct Refusals;

impl<S: tracing::Subscriber> Layer<S> for Refusals {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let mut m = Message(String::new());
        event.record(&mut m);
        if let Some(why) = refusal(&m.0) {
            let n = REFUSED.fetch_add(1, Ordering::Relaxed) + 1;
            eprintln!(
                "tunnel: refused a connection: the TLS handshake failed ({why}); a peer joins only with a certificate of this run's CA, and nothing of a refused one reaches this host's services ({n} refused so far)"
            );
        }
    }
}

/// The layer that logs refused TLS connections; it sees Zenoh's TLS link's warnings only,
/// whatever the log filter of the rest. Add it to the process's subscriber.
pub fn refusal_layer<S>() -> impl Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    Refusals.with_filter(
        Targets::new()
            .with_target("zenoh_link_tls", tracing::Level::WARN)
            .with_target("zenoh_link_commons::quic", tracing::Level::WARN),
    )
}

/// The key of a tunnel's liveliness token.
pub(crate) fn token_key(run: &str, fingerprint: u64) -> String {
    let hex: String = run.bytes().map(|b| format!("{b:02x}")).collect();
    format!("{TOKENS}/{fingerprint:016x}/{hex}")
}

/// Where every tunnel's token lives.
pub(crate) const TOKENS: &str = "hvacrl/tunnel";

/// The run id and schema fingerprint of a token's key.
pub(crate) fn parse_token(key: &str) -> Option<(String, u64)> {
    let rest = key.strip_prefix(TOKENS)?.strip_prefix('/')?;
    let (fp, hex) = rest.split_once('/')?;
    let fingerprint = u64::from_str_radix(fp, 16).ok()?;
    if hex.len() % 2 != 0 {
        return None;
    }
    let bytes: Option<Vec<u8>> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(hex.get(i..i + 2)?, 16).ok())
        .collect();
    Some((String::from_utf8(bytes?).ok()?, fingerprint))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_carry_the_run_and_its_schema() {
        let k = token_key("big-masked-dqn-s0", 0xabc);
        assert!(k.starts_with("hvacrl/tunnel/0000000000000abc/"), "{k}");
        assert_eq!(
            parse_token(&k),
            Some(("big-masked-dqn-s0".to_string(), 0xabc))
        );
        assert_eq!(parse_token("hvacrl/tunnel/zz/00"), None);
        assert_eq!(parse_token("other/key"), None);
    }

    #[test]
    fn zenohs_handshake_warnings_read_as_refusals() {
        assert_eq!(
            refusal("peer sent no certificates. Hint: increase the system open file limit."),
            Some("peer sent no certificates")
        );
        assert_eq!(
            refusal("QUIC acceptor failed: ConnectionLost(x) Hint: increase the system open file limit."),
            Some("QUIC acceptor failed: ConnectionLost(x)")
        );
        assert_eq!(
            refusal("QUIC acceptor failed: TransportError(Error { reason: \"peer sent no certificates\" }) at /root/.cargo/registry/src/x/zenoh-link-commons-1.10.2/src/quic/unicast.rs:686 Hint: increase the system open file limit."),
            Some("QUIC acceptor failed: TransportError(Error { reason: \"peer sent no certificates\" })")
        );
        assert_eq!(refusal("Error getting client cert common name: x"), None);
    }
}
