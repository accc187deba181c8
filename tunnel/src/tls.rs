//! Who may join a run's tunnel: TLS with mutual authentication, and plaintext only on the
//! loopback.
//!
//! - [`make_certs`] (`hvacrl tunnel certs --out DIR --hosts a,b`) makes a run's own
//!   certificate authority and one certificate per host, signed by it, each valid for
//!   both ends of a link (server and client). Every host gets a directory of its own
//!   (`DIR/<host>/`: `ca.pem`, `cert.pem`, `key.pem`, the key readable by its owner only)
//!   to copy to that host; the CA's private key is never written, so no one can add a
//!   host to the run later (make a new set for all hosts instead).
//! - [`TlsFiles`]: the three files a tunnel reads (`--tls DIR/<host>`), checked before
//!   Zenoh sees them: present, PEM, the key not readable by others.
//! - [`check_endpoints`]: a tunnel refuses to listen on or connect to a plaintext endpoint
//!   (`tcp/`, `udp/`, `ws/`) whose address is not a loopback one unless told `--insecure`;
//!   `quic/` and `tls/` endpoints need the files (with them, `HOST:PORT` means
//!   [`SECURE_PROTOCOL`]); unix sockets (`unixsock-stream/`) stay on the machine (vsock
//!   crosses a VM's boundary: plaintext). Settings after `#` are refused on secure
//!   endpoints (they could turn their TLS settings off, e.g. `#enable_mtls=false`).

use std::net::IpAddr;
use std::path::{Path, PathBuf};

use crate::TunnelError;

/// The protocol `HOST:PORT` means with TLS files: Zenoh's QUIC link (TLS 1.3 over UDP).
/// Zenoh 1.10's TLS-over-TCP link (`tls/`) authenticates the same way but carried
/// 2,500–34,000 transitions/s through the tunnel, erratically, where QUIC carried
/// 110,000–212,000 and plain TCP 278,000–790,000 (batches of 16–256 on a 2-core VM's
/// loopback, `hvacrl bench tunnel`, docs/bench-tunnel.json); name `tls/HOST:PORT` where UDP
/// cannot pass.
pub const SECURE_PROTOCOL: &str = "quic";

/// The files of one host in its directory (`hvacrl tunnel certs`).
pub const CA_FILE: &str = "ca.pem";
pub const CERT_FILE: &str = "cert.pem";
pub const KEY_FILE: &str = "key.pem";

/// What a tunnel with TLS reads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlsFiles {
    /// The run's certificate authority: peers must present a certificate it signed.
    pub ca: PathBuf,
    /// This host's certificate and private key.
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl TlsFiles {
    /// The files of a host's directory made by [`make_certs`].
    pub fn in_dir(dir: &Path) -> TlsFiles {
        TlsFiles {
            ca: dir.join(CA_FILE),
            cert: dir.join(CERT_FILE),
            key: dir.join(KEY_FILE),
        }
    }

    /// Refuse files that are missing, not PEM, or a key that others may read.
    pub fn check(&self) -> Result<(), TunnelError> {
        for (what, path, marker) in [
            (
                "the run's CA certificate",
                &self.ca,
                "-----BEGIN CERTIFICATE-----",
            ),
            (
                "this host's certificate",
                &self.cert,
                "-----BEGIN CERTIFICATE-----",
            ),
            ("this host's private key", &self.key, "PRIVATE KEY-----"),
        ] {
            let text = std::fs::read_to_string(path).map_err(|e| {
                TunnelError::Config(format!(
                    "reading {what} {}: {e}; `hvacrl tunnel certs --out DIR --hosts HOST,...` makes a run's files, and --tls DIR/HOST (or [tunnel] tls) names one host's",
                    path.display()
                ))
            })?;
            if !text.contains(marker) {
                return Err(TunnelError::Config(format!(
                    "{} is not a PEM file with {what} (no {marker:?} line)",
                    path.display()
                )));
            }
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&self.key)
                .map_err(|e| TunnelError::Config(format!("{}: {e}", self.key.display())))?
                .permissions()
                .mode();
            if mode & 0o077 != 0 {
                return Err(TunnelError::Config(format!(
                    "the private key {} is readable by others (mode {:03o}); `chmod 600 {}`",
                    self.key.display(),
                    mode & 0o777,
                    self.key.display()
                )));
            }
        }
        Ok(())
    }
}

/// An endpoint's protocol and host, from `proto/address[?metadata][#config]`.
fn protocol_and_host(endpoint: &str) -> (&str, &str) {
    let (proto, rest) = endpoint.split_once('/').unwrap_or(("tcp", endpoint));
    let address = rest.split(['?', '#']).next().unwrap_or(rest);
    let host = if let Some(v6) = address.strip_prefix('[') {
        v6.split(']').next().unwrap_or(v6)
    } else {
        address.rsplit_once(':').map_or(address, |(h, _)| h)
    };
    (proto, host)
}

/// Whether `host` is this machine's loopback (127.0.0.0/8, ::1, localhost).
fn is_loopback(host: &str) -> bool {
    host.eq_ignore_ascii_case("localhost")
        || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// How an endpoint is protected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protection {
    /// TLS (`tls/`, `quic/`): needs the TLS files.
    Encrypted,
    /// A socket that never leaves the machine (loopback TCP/UDP/WS, unix sockets).
    Local,
    /// Plaintext that the network can reach.
    Plaintext,
}

/// How `endpoint` is protected.
pub fn protection(endpoint: &str) -> Protection {
    let (proto, host) = protocol_and_host(endpoint);
    match proto {
        "tls" | "quic" | "quic_datagram" => Protection::Encrypted,
        "unixsock-stream" | "unixpipe" => Protection::Local,
        _ if is_loopback(host) => Protection::Local,
        _ => Protection::Plaintext,
    }
}

/// Check every endpoint a tunnel will listen on or connect to: TLS ones need `tls`,
/// plaintext ones off the loopback need `insecure`. Gives the plaintext ones it lets
/// through (to warn about on every start).
pub fn check_endpoints(
    endpoints: &[String],
    tls: Option<&TlsFiles>,
    insecure: bool,
) -> Result<Vec<String>, TunnelError> {
    let mut exposed = Vec::new();
    for e in endpoints {
        if protection(e) == Protection::Encrypted && e.contains('#') {
            return Err(TunnelError::Config(format!(
                "{e}: settings after '#' on a secure endpoint could override its TLS settings (e.g. enable_mtls); remove them"
            )));
        }
        match protection(e) {
            Protection::Encrypted if tls.is_none() => {
                return Err(TunnelError::Config(format!(
                    "{e} is a TLS endpoint, but no TLS files were given: --tls DIR/HOST (or [tunnel] tls) with the directory `hvacrl tunnel certs` made for this host"
                )))
            }
            Protection::Encrypted | Protection::Local => {}
            Protection::Plaintext if insecure => exposed.push(e.clone()),
            Protection::Plaintext => {
                return Err(TunnelError::Config(format!(
                    "refusing plaintext endpoint {e}: anyone who can reach it could join this run, publish into the learner's replay and read its policy. Use TLS: `hvacrl tunnel certs --out certs --hosts HOST_A,HOST_B` once, copy certs/HOST to each host, then --tls certs/HOST and HOST:PORT endpoints (they become quic/HOST:PORT, TLS 1.3 over UDP; tls/HOST:PORT for TLS over TCP). To run without encryption or authentication on a network you trust, add --insecure (or [tunnel] insecure = true)"
                )))
            }
        }
    }
    Ok(exposed)
}

/// The warning an `--insecure` tunnel prints on every start.
pub fn insecure_warning(exposed: &[String]) -> String {
    format!(
        "WARNING: --insecure: the tunnel is plaintext and unauthenticated on {}; anyone who can reach it can join this run, publish transitions into the learner's replay and read its policy",
        exposed.join(", ")
    )
}

/// A host name as the certificates and directories hold it.
fn check_host(host: &str) -> Result<(), TunnelError> {
    let ok = !host.is_empty()
        && host != "."
        && host != ".."
        && host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | ':' | '_'));
    if ok {
        Ok(())
    } else {
        Err(TunnelError::Config(format!(
            "host {host:?}: expected a DNS name or an IP address (letters, digits, '.', '-', ':', '_')"
        )))
    }
}

fn write_file(path: &Path, text: &str, private: bool) -> Result<(), TunnelError> {
    let err = |e: std::io::Error| TunnelError::Config(format!("writing {}: {e}", path.display()));
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(if private { 0o600 } else { 0o644 });
    }
    #[cfg(not(unix))]
    let _ = private;
    use std::io::Write;
    o.open(path)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .map_err(err)
}

/// Make a run's CA and one certificate per host in `out/<host>/`, valid for `days` days
/// from now, each naming its host (a DNS name or an IP address) so that a peer that
/// connects to it checks it reached that host. Existing files are never overwritten.
/// Gives the host directories.
pub fn make_certs(out: &Path, hosts: &[String], days: u32) -> Result<Vec<PathBuf>, TunnelError> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };
    if hosts.is_empty() {
        return Err(TunnelError::Config(
            "--hosts needs at least one host (e.g. --hosts host-a,10.0.0.2)".into(),
        ));
    }
    if days == 0 {
        return Err(TunnelError::Config("--days must be at least 1".into()));
    }
    let mut seen = std::collections::HashSet::new();
    for h in hosts {
        check_host(h)?;
        if !seen.insert(h) {
            return Err(TunnelError::Config(format!("host {h:?} is named twice")));
        }
        let dir = out.join(h);
        if dir.exists() {
            return Err(TunnelError::Config(format!(
                "{} exists: a run's certificates are never overwritten; remove it or choose another --out",
                dir.display()
            )));
        }
    }
    let tls = |e: rcgen::Error| TunnelError::Config(format!("making certificates: {e}"));
    let now = time::OffsetDateTime::now_utc();
    let (from, until) = (
        now - time::Duration::hours(1),
        now + time::Duration::days(days as i64),
    );
    let ca_key = KeyPair::generate().map_err(tls)?;
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(tls)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.distinguished_name
        .push(DnType::CommonName, "hvacrl run CA");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.not_before = from;
    ca.not_after = until;
    let ca_pem = ca.self_signed(&ca_key).map_err(tls)?.pem();
    let issuer = Issuer::new(ca, ca_key);
    let mut dirs = Vec::new();
    for h in hosts {
        let key = KeyPair::generate().map_err(tls)?;
        let mut p = CertificateParams::new(vec![h.clone()]).map_err(tls)?;
        p.distinguished_name.push(DnType::CommonName, h.as_str());
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        p.not_before = from;
        p.not_after = until;
        let cert = p.signed_by(&key, &issuer).map_err(tls)?;
        let dir = out.join(h);
        std::fs::create_dir_all(&dir)
            .map_err(|e| TunnelError::Config(format!("creating {}: {e}", dir.display())))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        write_file(&dir.join(CA_FILE), &ca_pem, false)?;
        write_file(&dir.join(CERT_FILE), &cert.pem(), false)?;
        write_file(&dir.join(KEY_FILE), &key.serialize_pem(), true)?;
        dirs.push(dir);
    }
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_classed_by_who_can_reach_them() {
        for e in [
            "tcp/127.0.0.1:7447",
            "tcp/127.3.0.1:7447",
            "tcp/[::1]:7447",
            "tcp/localhost:7447",
            "udp/127.0.0.1:7447?rel=0",
            "unixsock-stream//tmp/x.sock",
        ] {
            assert_eq!(protection(e), Protection::Local, "{e}");
        }
        for e in [
            "tcp/0.0.0.0:7447",
            "tcp/[::]:0",
            "tcp/10.0.0.2:7447",
            "tcp/host-a:7447#iface=eth0",
            "ws/192.168.1.4:80",
        ] {
            assert_eq!(protection(e), Protection::Plaintext, "{e}");
        }
        assert_eq!(protection("tls/host-a:7447"), Protection::Encrypted);
        assert_eq!(protection("quic/10.0.0.2:7447"), Protection::Encrypted);
    }

    #[test]
    fn plaintext_off_the_loopback_needs_insecure_and_tls_needs_files() {
        let e = check_endpoints(&["tcp/0.0.0.0:7447".into()], None, false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tcp/0.0.0.0:7447")
                && e.contains("tunnel certs")
                && e.contains("--insecure"),
            "{e}"
        );
        assert_eq!(
            check_endpoints(&["tcp/0.0.0.0:7447".into()], None, true).unwrap(),
            vec!["tcp/0.0.0.0:7447".to_string()]
        );
        assert!(check_endpoints(&["tcp/127.0.0.1:7447".into()], None, false)
            .unwrap()
            .is_empty());
        let e = check_endpoints(&["tls/10.0.0.2:7447".into()], None, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--tls"), "{e}");
        let files = TlsFiles::in_dir(Path::new("/nowhere"));
        let e = check_endpoints(
            &["quic/10.0.0.2:7447#enable_mtls=false".into()],
            Some(&files),
            false,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("after '#'"), "{e}");
        assert_eq!(protection("vsock/2:7447"), Protection::Plaintext);
    }

    #[test]
    fn certificates_are_made_once_per_host_with_private_keys() {
        let out = std::env::temp_dir().join(format!("hvacrl-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let hosts = vec!["host-a".to_string(), "10.0.0.2".to_string()];
        let dirs = make_certs(&out, &hosts, 30).unwrap();
        assert_eq!(dirs.len(), 2);
        for d in &dirs {
            let f = TlsFiles::in_dir(d);
            f.check().unwrap();
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                let mode = std::fs::metadata(&f.key).unwrap().permissions().mode();
                assert_eq!(mode & 0o777, 0o600);
            }
        }
        // One CA for the run.
        let ca = |d: &PathBuf| std::fs::read_to_string(d.join(CA_FILE)).unwrap();
        assert_eq!(ca(&dirs[0]), ca(&dirs[1]));
        // Never overwritten; bad names are named.
        let e = make_certs(&out, &hosts, 30).unwrap_err().to_string();
        assert!(e.contains("never overwritten"), "{e}");
        let e = make_certs(&out, &["../x".into()], 30)
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"../x\""), "{e}");
        // A key others can read is refused.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let f = TlsFiles::in_dir(&dirs[0]);
            std::fs::set_permissions(&f.key, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = f.check().unwrap_err().to_string();
            assert!(e.contains("chmod 600"), "{e}");
        }
        let e = TlsFiles::in_dir(&out.join("nowhere"))
            .check()
            .unwrap_err()
            .to_string();
        assert!(e.contains("tunnel certs"), "{e}");
        let _ = std::fs::remove_dir_all(&out);
    }
}
