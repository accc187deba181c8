//! Dead-node cleanup: what crashed processes leave in iceoryx2's shared memory.

use iceoryx2::node::Node;
use iceoryx2::node::NodeView as _;
use iceoryx2::prelude::*;

use crate::{iceoryx2_config, quiet_iceoryx2_logs};

/// Remove what crashed processes left in iceoryx2's shared memory; returns how many dead
/// nodes were cleaned.
pub fn cleanup_dead_nodes() -> u64 {
    quiet_iceoryx2_logs();
    let Ok(cfg) = iceoryx2_config() else {
        return 0;
    };
    let (mut n, stuck) = clean_dead_nodes(&cfg, None);
    // Dead nodes iceoryx2 could not clean and whose details file is already gone
    // (`drop_orphan_service_tags`): once their orphaned tags are gone, once more.
    let mut dropped = false;
    for &id in &stuck {
        dropped |= drop_orphan_service_tags(&cfg, id);
    }
    if dropped {
        n += clean_dead_nodes(&cfg, Some(&stuck)).0;
    }
    n
}

/// One round of iceoryx2's own cleanup over the dead nodes (those of `only`, if given):
/// how many were cleaned, and the ids of those that failed without a details file.
fn clean_dead_nodes(cfg: &Config, only: Option<&[u128]>) -> (u64, Vec<u128>) {
    let mut n = 0;
    let mut stuck = Vec::new();
    let _ = Node::<ipc::Service>::list(cfg, |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state {
            let (id, no_details) = (view.id().value(), view.details().is_none());
            if only.is_some_and(|o| !o.contains(&id)) {
                return CallbackProgression::Continue;
            }
            if view.try_remove_stale_resources().is_ok() {
                n += 1;
            } else if no_details {
                stuck.push(id);
            }
        }
        CallbackProgression::Continue
    });
    (n, stuck)
}

/// A process killed while it opens a service leaves that service's tag in its node's
/// directory unfinished (still writable; iceoryx2 lists only finished, read-only ones). The
/// next cleanup of the dead node removes its details and port tags, does not see the tag,
/// and fails to remove the directory the tag keeps non-empty; every later cleanup fails the
/// same way, so the node stays in `<root>/nodes/` for good (the node full test runs left
/// behind). Remove the tags, finished or not, of services that no longer exist (a live
/// service's tag is kept: that service still counts the node), so that the next cleanup
/// can finish. Returns whether any tag was removed. (iceoryx2 looks for a details-less node
/// under the default root whatever the domain, so this helps in the default domain only.)
fn drop_orphan_service_tags(cfg: &Config, node_id: u128) -> bool {
    let root = cfg.global.root_path().to_string();
    let root = std::path::Path::new(&root);
    let nodes = root.join(cfg.global.node.directory.to_string());
    let services = root.join(cfg.global.service.directory.to_string());
    let tag_suffix = cfg.global.node.service_tag_suffix.to_string();
    let static_suffix = cfg.global.service.static_config_storage_suffix.to_string();
    let mut removed = false;
    for e in std::fs::read_dir(nodes.join(node_id.to_string()))
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(service) = name.strip_suffix(&tag_suffix) else {
            continue;
        };
        if !services.join(format!("{service}{static_suffix}")).exists()
            && std::fs::remove_file(e.path()).is_ok()
        {
            removed = true;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{in_domain, remove_domain};

    #[test]
    fn a_domain_without_dead_nodes_has_nothing_to_clean() {
        let d = format!("ipct-clean-{}", std::process::id());
        let live = in_domain(&d, || crate::node("live", "clean", false)).unwrap();
        assert_eq!(in_domain(&d, cleanup_dead_nodes), 0);
        drop(live);
        remove_domain(&d);
    }

    /// The tags of services that are gone are removed, finished or not; a live service's
    /// tag is kept.
    #[test]
    fn orphaned_service_tags_are_dropped_and_live_ones_kept() {
        let d = format!("ipct-tags-{}", std::process::id());
        let cfg = in_domain(&d, iceoryx2_config).unwrap();
        let root = std::path::PathBuf::from(cfg.global.root_path().to_string());
        let id: u128 = 12345;
        let node_dir = root
            .join(cfg.global.node.directory.to_string())
            .join(id.to_string());
        let services = root.join(cfg.global.service.directory.to_string());
        std::fs::create_dir_all(&node_dir).unwrap();
        std::fs::create_dir_all(&services).unwrap();
        let tag = cfg.global.node.service_tag_suffix.to_string();
        let stat = cfg.global.service.static_config_storage_suffix.to_string();
        std::fs::write(node_dir.join(format!("gone{tag}")), b"").unwrap();
        std::fs::write(node_dir.join(format!("live{tag}")), b"").unwrap();
        std::fs::write(node_dir.join("not-a-tag"), b"").unwrap();
        std::fs::write(services.join(format!("live{stat}")), b"").unwrap();

        assert!(drop_orphan_service_tags(&cfg, id));
        assert!(!node_dir.join(format!("gone{tag}")).exists());
        assert!(node_dir.join(format!("live{tag}")).exists());
        assert!(node_dir.join("not-a-tag").exists());
        // Nothing left to drop.
        assert!(!drop_orphan_service_tags(&cfg, id));
        remove_domain(&d);
        assert!(!root.exists());
    }
}
