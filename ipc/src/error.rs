//! Why an iceoryx2 operation failed.

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::update_connections::ConnectionFailure;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::SemanticStringError;
use iceoryx2::service::service_name::ServiceNameError;

use crate::domain::DOMAIN_ENV;

/// iceoryx2's error behind an [`IpcError::OpenService`] or [`IpcError::CreatePort`]: the
/// builders of each messaging pattern and port have an error type of their own
/// (`PublishSubscribeOpenOrCreateError`, `ServerCreateError`, …).
pub type BoxedSource = Box<dyn std::error::Error + Send + Sync + 'static>;

/// An iceoryx2 operation that failed: one variant per kind of failure, each naming what it
/// was about (the domain, node or service) and, where iceoryx2 reported one (all but
/// [`IpcError::InvalidDomain`]), carrying iceoryx2's error as its
/// [`source`](std::error::Error::source).
///
/// The message also ends with iceoryx2's error (as the project's other errors do with
/// theirs), so that a message printed on its own names the cause. `hint`s are a caller's
/// advice on the likely cause, in words of its configuration (`""` for none); the message
/// shows one in parentheses.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The domain asked for (by [`DOMAIN_ENV`] or [`crate::in_domain`]) is not 1 to 48
    /// letters, digits, `-` or `_`. Produced by [`crate::iceoryx2_config`].
    #[error("{DOMAIN_ENV}={domain:?}: not an iceoryx2 domain (a domain is 1 to 48 letters, digits, '-' or '_')")]
    InvalidDomain {
        /// The domain as given.
        domain: String,
    },
    /// The domain's directory (`part` "root path") or shared-memory file prefix (`part`
    /// "file prefix") is not valid for iceoryx2. Produced by [`crate::iceoryx2_config`].
    #[error("{DOMAIN_ENV}={domain:?}: {source} (as an iceoryx2 {part})")]
    DomainPath {
        /// The domain as given.
        domain: String,
        /// `root path` or `file prefix`.
        part: &'static str,
        #[source]
        source: SemanticStringError,
    },
    /// A node name is not valid for iceoryx2 (too long: at most 128 bytes). Produced by
    /// [`crate::node`].
    #[error("iceoryx2 node name {name:?}: {source}")]
    InvalidNodeName {
        /// The name, [`crate::names::node`].
        name: String,
        #[source]
        source: SemanticStringError,
    },
    /// iceoryx2 could not create a node. Produced by [`crate::node`].
    #[error("cannot create the iceoryx2 node {name:?}: {source}")]
    CreateNode {
        /// The node's name.
        name: String,
        #[source]
        source: NodeCreationFailure,
    },
    /// A service name is not valid for iceoryx2 (empty, or longer than 255 bytes: a run id
    /// too long). Produced by [`crate::parse_service_name`].
    #[error("iceoryx2 service name {name:?}: {source}")]
    InvalidServiceName {
        /// The name as built by [`crate::names`].
        name: String,
        #[source]
        source: ServiceNameError,
    },
    /// A service could neither be opened nor created, typically because it exists with
    /// other limits or payload types. Produced by the transports ([`IpcError::open_service`]).
    #[error("cannot open the iceoryx2 service {service:?}: {source}{}", Hint(hint))]
    OpenService {
        /// The service's name.
        service: String,
        /// The caller's advice, `""` for none.
        hint: &'static str,
        #[source]
        source: BoxedSource,
    },
    /// A port (publisher, subscriber, client, server, listener, notifier) of an open
    /// service could not be created, typically because the service has as many as it
    /// admits. Produced by the transports ([`IpcError::create_port`]).
    #[error(
        "cannot create a {port} of the iceoryx2 service {service:?}: {source}{}",
        Hint(hint)
    )]
    CreatePort {
        /// Which port.
        port: Port,
        /// The service's name.
        service: String,
        /// The caller's advice, `""` for none.
        hint: &'static str,
        #[source]
        source: BoxedSource,
    },
    /// A publisher could not loan a sample (its samples are all in use, or the slice is
    /// longer than the port's). Produced by the transports.
    #[error("cannot loan a sample of the iceoryx2 service {service:?}: {source}")]
    Loan {
        /// The service's name.
        service: String,
        #[source]
        source: LoanError,
    },
    /// A sample could not be sent. Produced by the transports.
    #[error("cannot send on the iceoryx2 service {service:?}: {source}")]
    Send {
        /// The service's name.
        service: String,
        #[source]
        source: SendError,
    },
    /// A subscriber could not receive. Produced by the transports.
    #[error("cannot receive from the iceoryx2 service {service:?}: {source}")]
    Receive {
        /// The service's name.
        service: String,
        #[source]
        source: ReceiveError,
    },
    /// A port could not connect to the ports that came since it was created. Produced by
    /// the transports.
    #[error("cannot connect to the new ports of the iceoryx2 service {service:?}: {source}")]
    UpdateConnections {
        /// The service's name.
        service: String,
        #[source]
        source: ConnectionFailure,
    },
}

impl IpcError {
    /// [`IpcError::OpenService`] for `service`, whose builder failed with `source`.
    pub fn open_service(
        service: impl Into<String>,
        hint: &'static str,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> IpcError {
        IpcError::OpenService {
            service: service.into(),
            hint,
            source: Box::new(source),
        }
    }

    /// [`IpcError::CreatePort`] for a `port` of `service`, whose builder failed with
    /// `source`.
    pub fn create_port(
        port: Port,
        service: impl Into<String>,
        hint: &'static str,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> IpcError {
        IpcError::CreatePort {
            port,
            service: service.into(),
            hint,
            source: Box::new(source),
        }
    }
}

/// The kinds of iceoryx2 ports, as [`IpcError::CreatePort`] names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Port {
    /// Of a publish/subscribe service.
    Publisher,
    /// Of a publish/subscribe service.
    Subscriber,
    /// Of a request/response service.
    Client,
    /// Of a request/response service.
    Server,
    /// Of an event service.
    Listener,
    /// Of an event service.
    Notifier,
}

impl std::fmt::Display for Port {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Port::Publisher => "publisher",
            Port::Subscriber => "subscriber",
            Port::Client => "client",
            Port::Server => "server",
            Port::Listener => "listener",
            Port::Notifier => "notifier",
        })
    }
}

/// A hint as the end of a message: nothing, or ` (hint)`.
struct Hint<'a>(&'a str);

impl std::fmt::Display for Hint<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0.is_empty() {
            Ok(())
        } else {
            write!(f, " ({})", self.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use std::error::Error as _;

    use iceoryx2::prelude::*;
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
    };

    use super::*;

    #[test]
    fn messages_name_the_domain_and_the_rule() {
        let e = IpcError::InvalidDomain {
            domain: "a b".into(),
        };
        assert_eq!(
            e.to_string(),
            "HVACRL_IPC_DOMAIN=\"a b\": not an iceoryx2 domain (a domain is 1 to 48 letters, digits, '-' or '_')"
        );
        assert!(e.source().is_none());
        let e = IpcError::DomainPath {
            domain: "d".into(),
            part: "file prefix",
            source: SemanticStringError::ExceedsMaximumLength,
        };
        assert_eq!(
            e.to_string(),
            "HVACRL_IPC_DOMAIN=\"d\": SemanticStringError::ExceedsMaximumLength (as an iceoryx2 file prefix)"
        );
    }

    #[test]
    fn messages_name_the_node_and_carry_iceoryx2s_error() {
        let e = IpcError::CreateNode {
            name: "hvacrl-learner-r".into(),
            source: NodeCreationFailure::InsufficientPermissions,
        };
        assert_eq!(
            e.to_string(),
            "cannot create the iceoryx2 node \"hvacrl-learner-r\": NodeCreationFailure::InsufficientPermissions"
        );
        let src = e.source().expect("a source");
        assert_eq!(
            src.downcast_ref::<NodeCreationFailure>(),
            Some(&NodeCreationFailure::InsufficientPermissions)
        );
        let e = IpcError::InvalidNodeName {
            name: "hvacrl-x".into(),
            source: SemanticStringError::ExceedsMaximumLength,
        };
        assert!(e
            .to_string()
            .starts_with("iceoryx2 node name \"hvacrl-x\": "));
        assert!(e.source().is_some());
    }

    #[test]
    fn messages_name_the_service_and_end_with_the_hint() {
        let cause = PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleTypes,
        );
        let e = IpcError::open_service("r/policy", "every process must use one build", cause);
        let text = e.to_string();
        assert!(
            text.starts_with("cannot open the iceoryx2 service \"r/policy\": "),
            "{text}"
        );
        assert!(text.contains("IncompatibleTypes"), "{text}");
        assert!(
            text.ends_with(" (every process must use one build)"),
            "{text}"
        );
        // The typed error stays reachable.
        let src = e.source().expect("a source");
        assert_eq!(
            src.downcast_ref::<PublishSubscribeOpenOrCreateError>(),
            Some(&cause)
        );
        // Without a hint, nothing after iceoryx2's error.
        let e = IpcError::open_service("r/policy", "", cause);
        assert_eq!(
            e.to_string(),
            format!("cannot open the iceoryx2 service \"r/policy\": {cause}")
        );
    }

    #[test]
    fn port_messages_say_which_port() {
        let e = IpcError::create_port(
            Port::Subscriber,
            "r/transitions",
            "is another learner running this run?",
            ReceiveError::ExceedsMaxBorrows,
        );
        assert_eq!(
            e.to_string(),
            "cannot create a subscriber of the iceoryx2 service \"r/transitions\": ReceiveError::ExceedsMaxBorrows (is another learner running this run?)"
        );
        for (p, s) in [
            (Port::Publisher, "publisher"),
            (Port::Client, "client"),
            (Port::Server, "server"),
            (Port::Listener, "listener"),
            (Port::Notifier, "notifier"),
        ] {
            assert_eq!(p.to_string(), s);
        }
    }

    #[test]
    fn sample_messages_name_the_service() {
        let cases = [
            (
                IpcError::Loan {
                    service: "r/transitions".into(),
                    source: LoanError::ExceedsMaxLoans,
                },
                "cannot loan a sample of the iceoryx2 service \"r/transitions\": LoanError::ExceedsMaxLoans",
            ),
            (
                IpcError::Send {
                    service: "r/remote/acks".into(),
                    source: SendError::ConnectionCorrupted,
                },
                "cannot send on the iceoryx2 service \"r/remote/acks\": SendError::ConnectionCorrupted",
            ),
            (
                IpcError::Receive {
                    service: "r/policy".into(),
                    source: ReceiveError::ExceedsMaxBorrows,
                },
                "cannot receive from the iceoryx2 service \"r/policy\": ReceiveError::ExceedsMaxBorrows",
            ),
        ];
        for (e, text) in cases {
            assert!(e.to_string().starts_with(text), "{e}");
            assert!(e.source().is_some(), "{e}");
        }
    }

    #[test]
    fn invalid_service_names_are_named() {
        let e = IpcError::InvalidServiceName {
            name: String::new(),
            source: ServiceNameError::InvalidContent,
        };
        assert_eq!(
            e.to_string(),
            "iceoryx2 service name \"\": ServiceNameError::InvalidContent"
        );
    }

    /// The error is Send + Sync + 'static: `anyhow` and threads take it.
    #[test]
    fn the_error_crosses_threads() {
        fn check<E: std::error::Error + Send + Sync + 'static>() {}
        check::<IpcError>();
    }
}
