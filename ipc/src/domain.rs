//! iceoryx2 domains: separate iceoryx2 systems on one machine.

use iceoryx2::prelude::*;

use crate::IpcError;

/// The environment variable that names this process's iceoryx2 domain (see [`iceoryx2_config`]).
pub const DOMAIN_ENV: &str = "HVACRL_IPC_DOMAIN";

thread_local! {
    /// A domain set for this thread by [`in_domain`], over [`DOMAIN_ENV`].
    static DOMAIN: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// Run `f` with this thread's nodes created in `domain` (benchmarks and tests that play two
/// hosts in one process); the nodes keep their domain afterwards.
pub fn in_domain<R>(domain: &str, f: impl FnOnce() -> R) -> R {
    let before = DOMAIN.with(|d| d.replace(Some(domain.to_string())));
    let out = f();
    DOMAIN.with(|d| *d.borrow_mut() = before);
    out
}

/// The prefix of domain `domain`'s shared-memory files (`/dev/shm/iox2_D_…`).
fn file_prefix(domain: &str) -> String {
    format!("iox2_{domain}_")
}

/// The iceoryx2 configuration of the current domain. Without one (neither [`in_domain`] nor
/// `HVACRL_IPC_DOMAIN`), iceoryx2's own (its config file or defaults). A domain `D` is a
/// separate iceoryx2 system on the same machine: its files live under
/// `/tmp/iceoryx2/domains/D/` and its shared memory is named `iox2_D_…`, so processes of two
/// domains never meet; each host of a tunnelled run can be played by a domain.
pub fn iceoryx2_config() -> Result<Config, IpcError> {
    let domain = DOMAIN
        .with(|d| d.borrow().clone())
        .or_else(|| std::env::var(DOMAIN_ENV).ok().filter(|d| !d.is_empty()));
    let mut cfg = Config::global_config().clone();
    let Some(d) = domain else {
        return Ok(cfg);
    };
    if d.len() > 48
        || !d
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
    {
        return Err(IpcError::InvalidDomain { domain: d });
    }
    let bad = |part: &'static str, source: SemanticStringError| IpcError::DomainPath {
        domain: d.clone(),
        part,
        source,
    };
    let root = format!("{}domains/{d}/", cfg.global.root_path());
    cfg.global
        .set_root_path(&Path::new(root.as_bytes()).map_err(|e| bad("root path", e))?);
    cfg.global.prefix =
        FileName::new(file_prefix(&d).as_bytes()).map_err(|e| bad("file prefix", e))?;
    Ok(cfg)
}

/// Remove what iceoryx2 keeps of domain `domain` once none of its processes runs: its
/// directory and its shared-memory files (iceoryx2 keeps a management file per domain).
/// Only for domains made for one run (benchmarks, tests), never a shared one.
pub fn remove_domain(domain: &str) {
    let Ok(cfg) = in_domain(domain, iceoryx2_config) else {
        return;
    };
    let _ = std::fs::remove_dir_all(cfg.global.root_path().to_string());
    let prefix = file_prefix(domain);
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A domain no other test or process uses.
    fn unique_domain(tag: &str) -> String {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        format!(
            "ipct-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        )
    }

    #[test]
    fn a_domain_has_its_own_root_and_file_prefix() {
        let d = unique_domain("cfg");
        let default_root = Config::global_config().global.root_path().to_string();
        let cfg = in_domain(&d, iceoryx2_config).unwrap();
        assert_eq!(
            cfg.global.root_path().to_string(),
            format!("{default_root}domains/{d}/")
        );
        assert_eq!(cfg.global.prefix.to_string(), format!("iox2_{d}_"));
    }

    #[test]
    fn in_domain_nests_and_restores_the_thread_s_domain() {
        let (outer, inner) = (unique_domain("outer"), unique_domain("inner"));
        let root = |c: Config| c.global.root_path().to_string();
        in_domain(&outer, || {
            let r = in_domain(&inner, || root(iceoryx2_config().unwrap()));
            assert!(r.ends_with(&format!("domains/{inner}/")), "{r}");
            let r = root(iceoryx2_config().unwrap());
            assert!(r.ends_with(&format!("domains/{outer}/")), "{r}");
        });
        // Other threads never see this thread's domain.
        in_domain(&outer, || {
            let other = std::thread::spawn(|| DOMAIN.with(|d| d.borrow().clone()))
                .join()
                .unwrap();
            assert_eq!(other, None);
        });
    }

    #[test]
    fn a_domain_that_is_not_a_name_is_refused() {
        for bad in ["a b", "../x", "x/y", &"d".repeat(49)] {
            match in_domain(bad, iceoryx2_config) {
                Err(IpcError::InvalidDomain { domain }) => assert_eq!(domain, bad),
                other => panic!("{bad:?}: {other:?}"),
            }
        }
        // 48 characters is the longest.
        assert!(in_domain(&"d".repeat(48), iceoryx2_config).is_ok());
    }

    #[test]
    fn removing_a_domain_removes_its_directory_and_shared_memory() {
        let d = unique_domain("rm");
        let node = in_domain(&d, || crate::node("test", "rm", false)).unwrap();
        let root = in_domain(&d, iceoryx2_config)
            .unwrap()
            .global
            .root_path()
            .to_string();
        assert!(std::path::Path::new(&root).exists(), "{root}");
        drop(node);
        remove_domain(&d);
        assert!(!std::path::Path::new(&root).exists(), "{root}");
        let prefix = file_prefix(&d);
        let left: Vec<_> = std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
