//! Every iceoryx2 name of a run, in one place.
//!
//! `run` is a run id (`<run>-<algo>-s<seed>` for a pipeline run, whatever `--run` says for
//! a mask service). A process finds the others of its run by these names alone: a process
//! of another build must build the very same bytes, so a format here never changes.
//!
//! | function | name | opened by |
//! |---|---|---|
//! | [`node`] | `hvacrl-<role>-<run>` | every node of every process |
//! | [`mask`] | `<run>/mask` | the mask service and its clients (request/response) |
//! | [`mask_wake`] | `<run>/mask/wake/<client id>` | the mask service and one client (event) |
//! | [`transitions`] | `<run>/transitions` | local workers and the learner |
//! | [`policy`] | `<run>/policy` | the learner and every worker; tunnelled |
//! | [`remote_transitions`] | `<run>/remote/transitions` | remote workers, the learner; tunnelled |
//! | [`remote_acks`] | `<run>/remote/acks` | the learner, remote workers; tunnelled |
//! | [`bench_ping`], [`bench_pong`] | `<run>/bench/ping`, `<run>/bench/pong` | `hvacrl bench tunnel` |

/// The node of a process (or thread) in role `role` of run `run`: `hvacrl-<role>-<run>`
/// (so `iox2 node list` shows who is who).
pub fn node(role: &str, run: &str) -> String {
    format!("hvacrl-{role}-{run}")
}

/// The mask service of a run (request/response): `<run>/mask`.
pub fn mask(run: &str) -> String {
    format!("{run}/mask")
}

/// The event a mask client waits on, notified by the service after each answer:
/// `<run>/mask/wake/<client_id>`.
pub fn mask_wake(run: &str, client_id: u32) -> String {
    format!("{run}/mask/wake/{client_id}")
}

/// The local workers' transitions to the learner: `<run>/transitions`.
pub fn transitions(run: &str) -> String {
    format!("{run}/transitions")
}

/// The learner's policy snapshots to the workers: `<run>/policy`.
pub fn policy(run: &str) -> String {
    format!("{run}/policy")
}

/// The transitions of a run's workers on other hosts: `<run>/remote/transitions`.
pub fn remote_transitions(run: &str) -> String {
    format!("{run}/remote/transitions")
}

/// The learner's receipts to the remote workers: `<run>/remote/acks`.
pub fn remote_acks(run: &str) -> String {
    format!("{run}/remote/acks")
}

/// The services of pipeline run `run` that a tunnel carries to other hosts: [`policy`],
/// [`remote_transitions`] and [`remote_acks`], in that order.
pub fn tunnelled(run: &str) -> [String; 3] {
    [policy(run), remote_transitions(run), remote_acks(run)]
}

/// The requests of `hvacrl bench tunnel`'s round trips: `<run>/bench/ping`.
pub fn bench_ping(run: &str) -> String {
    format!("{run}/bench/ping")
}

/// The echoed answers of `hvacrl bench tunnel`'s round trips: `<run>/bench/pong`.
pub fn bench_pong(run: &str) -> String {
    format!("{run}/bench/pong")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every service name of a run, as the functions build them.
    fn services(run: &str) -> Vec<String> {
        vec![
            mask(run),
            mask_wake(run, 0),
            mask_wake(run, 7),
            transitions(run),
            policy(run),
            remote_transitions(run),
            remote_acks(run),
            bench_ping(run),
            bench_pong(run),
        ]
    }

    /// The exact bytes the code built before the names moved here: processes of another
    /// build must find the same services.
    #[test]
    fn the_formats_are_the_ones_every_build_uses() {
        let run = "r-masked-dqn-s0";
        assert_eq!(node("learner", run), "hvacrl-learner-r-masked-dqn-s0");
        assert_eq!(
            node("worker-3-policy", run),
            "hvacrl-worker-3-policy-r-masked-dqn-s0"
        );
        assert_eq!(mask(run), "r-masked-dqn-s0/mask");
        assert_eq!(mask_wake(run, 42), "r-masked-dqn-s0/mask/wake/42");
        assert_eq!(
            mask_wake(run, u32::MAX),
            "r-masked-dqn-s0/mask/wake/4294967295"
        );
        assert_eq!(transitions(run), "r-masked-dqn-s0/transitions");
        assert_eq!(policy(run), "r-masked-dqn-s0/policy");
        assert_eq!(
            remote_transitions(run),
            "r-masked-dqn-s0/remote/transitions"
        );
        assert_eq!(remote_acks(run), "r-masked-dqn-s0/remote/acks");
        assert_eq!(bench_ping(run), "r-masked-dqn-s0/bench/ping");
        assert_eq!(bench_pong(run), "r-masked-dqn-s0/bench/pong");
        assert_eq!(
            tunnelled(run),
            [
                "r-masked-dqn-s0/policy".to_string(),
                "r-masked-dqn-s0/remote/transitions".to_string(),
                "r-masked-dqn-s0/remote/acks".to_string(),
            ]
        );
    }

    #[test]
    fn names_are_distinct_within_a_run_and_between_runs() {
        let (a, b) = (services("r-dqn-s0"), services("r-dqn-s1"));
        for names in [&a, &b] {
            let mut sorted = names.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), names.len(), "{names:?}");
        }
        assert!(a.iter().all(|n| !b.contains(n)), "{a:?} {b:?}");
        assert_ne!(node("learner", "r-dqn-s0"), node("learner", "r-dqn-s1"));
        assert_ne!(node("learner", "r"), node("policy", "r"));
    }

    /// The tunnel carries the policy and the remote queues, never the local workers'
    /// queue nor the mask service (iceoryx2 0.10's link does not carry request/response).
    #[test]
    fn a_tunnel_carries_three_services_of_its_run_only() {
        let run = "r";
        let t = tunnelled(run);
        assert!(!t.contains(&transitions(run)));
        assert!(!t.contains(&mask(run)));
        assert!(t.iter().all(|n| n.starts_with("r/")));
    }

    #[test]
    fn every_name_is_a_valid_iceoryx2_name() {
        let run = "r-masked-dqn-s0";
        for n in services(run) {
            let parsed = crate::parse_service_name(&n).unwrap();
            assert_eq!(parsed.as_str(), n);
        }
        iceoryx2::prelude::NodeName::new(&node("mask-service", run)).unwrap();
    }
}
