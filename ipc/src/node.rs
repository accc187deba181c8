//! Nodes, service names and iceoryx2's log level.

use iceoryx2::node::Node;
use iceoryx2::prelude::*;

use crate::{iceoryx2_config, names, IpcError};

/// iceoryx2 logs to stderr at warning level by default (e.g. that no iceoryx2 config file
/// exists, which is how this project runs); keep errors only unless `IOX2_LOG_LEVEL` says
/// otherwise. Once per process; [`node`] and [`crate::cleanup_dead_nodes`] call it.
pub fn quiet_iceoryx2_logs() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// An iceoryx2 node named `hvacrl-<role>-<run>` ([`names::node`]), in the current domain
/// ([`iceoryx2_config`]). With `signals`, SIGINT/SIGTERM are caught by iceoryx2 (the process
/// polls for them); otherwise they keep their default action.
pub fn node(role: &str, run: &str, signals: bool) -> Result<Node<ipc::Service>, IpcError> {
    quiet_iceoryx2_logs();
    let raw = names::node(role, run);
    let name = NodeName::new(&raw).map_err(|source| IpcError::InvalidNodeName {
        name: raw.clone(),
        source,
    })?;
    NodeBuilder::new()
        .config(&iceoryx2_config()?)
        .name(&name)
        .signal_handling_mode(if signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        })
        .create::<ipc::Service>()
        .map_err(|source| IpcError::CreateNode { name: raw, source })
}

/// The iceoryx2 service name `name` (one of [`names`]).
pub fn parse_service_name(name: &str) -> Result<ServiceName, IpcError> {
    name.try_into()
        .map_err(|source| IpcError::InvalidServiceName {
            name: name.to_string(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_node_is_named_after_its_role_and_run() {
        let d = format!("ipct-node-{}", std::process::id());
        let n = crate::in_domain(&d, || node("learner", "r-dqn-s0", false)).unwrap();
        assert_eq!(n.name().as_str(), "hvacrl-learner-r-dqn-s0");
        drop(n);
        crate::remove_domain(&d);
    }

    #[test]
    fn a_node_name_too_long_is_refused_before_iceoryx2_is_asked() {
        let run = "r".repeat(200);
        match node("learner", &run, false) {
            Err(IpcError::InvalidNodeName { name, .. }) => {
                assert_eq!(name, format!("hvacrl-learner-{run}"))
            }
            other => panic!("{:?}", other.map(|_| ())),
        }
    }

    #[test]
    fn service_names_are_checked() {
        assert_eq!(parse_service_name("r/mask").unwrap().as_str(), "r/mask");
        let long = "r".repeat(300);
        for bad in ["", long.as_str()] {
            match parse_service_name(bad) {
                Err(IpcError::InvalidServiceName { name, .. }) => assert_eq!(name, bad),
                other => panic!("{bad:?}: {other:?}"),
            }
        }
    }
}
