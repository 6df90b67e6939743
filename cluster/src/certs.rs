//! `segdoom certs`: a CA and one certificate per role kind for `--tls`, so a
//! cluster needs no openssl. The common name of each certificate is its
//! role, which the router's access control matches
//! ([`segdoom_common::tls::access_control`]). Only the router's certificate
//! names the hosts given (and loopback) and may serve TLS; the others are
//! client certificates.

use std::io::Write;
use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use segdoom_common::tls::{CA_FILE, Role, role_files};

use crate::{Error, Result};

/// The CA's private key: keep it off the cluster's hosts (it only makes
/// more certificates).
pub const CA_KEY_FILE: &str = "ca.key";

/// How long the certificates are valid, in days.
pub const VALID_DAYS: i64 = 825;

fn cert_error(e: rcgen::Error) -> Error {
    Error::Run(format!("cannot make a certificate: {e}"))
}

/// What [`make`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// Every file, CA first.
    pub files: Vec<PathBuf>,
    /// The names every certificate is valid for.
    pub names: Vec<String>,
}

/// Writes `ca.pem`, `ca.key` and `<role>.pem`/`<role>.key` for every
/// [`Role`] into `out`; the router's is valid for `hosts` (DNS names or IP
/// addresses) plus `localhost`, `127.0.0.1` and `::1`. Refuses to overwrite
/// unless `force`.
pub fn make(out: &Path, hosts: &[String], force: bool) -> Result<Written> {
    let mut names: Vec<String> = vec!["localhost".into(), "127.0.0.1".into(), "::1".into()];
    for h in hosts.iter().flat_map(|h| h.split(',')).map(str::trim).filter(|h| !h.is_empty()) {
        if !names.iter().any(|n| n == h) {
            names.push(h.to_string());
        }
    }
    let mut files = vec![out.join(CA_FILE), out.join(CA_KEY_FILE)];
    for role in Role::ALL {
        let (cert, key) = role_files(out, role);
        files.extend([cert, key]);
    }
    if !force && let Some(f) = files.iter().find(|f| f.exists()) {
        return Err(Error::Run(format!(
            "{} exists: pass --force to replace the certificates in {}",
            f.display(),
            out.display()
        )));
    }
    std::fs::create_dir_all(out)
        .map_err(|source| Error::Io { what: format!("cannot create {}", out.display()), source })?;

    let now = time::OffsetDateTime::now_utc();
    let dated = |mut p: CertificateParams| {
        // A day back, so a host whose clock is a little behind accepts it.
        p.not_before = now - time::Duration::days(1);
        p.not_after = now + time::Duration::days(VALID_DAYS);
        p
    };
    let mut ca = dated(CertificateParams::new(Vec::<String>::new()).map_err(cert_error)?);
    ca.distinguished_name = DistinguishedName::new();
    ca.distinguished_name.push(DnType::CommonName, "segdoom cluster CA");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate().map_err(cert_error)?;
    let ca_cert = ca.self_signed(&ca_key).map_err(cert_error)?;
    write(&files[0], ca_cert.pem().as_bytes(), false)?;
    write(&files[1], ca_key.serialize_pem().as_bytes(), true)?;
    let issuer = Issuer::new(ca, ca_key);

    for role in Role::ALL {
        // Only the router serves TLS: the others' certificates name no host
        // and cannot serve, so a role's key cannot pose as the router.
        let router = role == Role::Router;
        let sans = if router { names.clone() } else { Vec::new() };
        let mut p = dated(CertificateParams::new(sans).map_err(cert_error)?);
        p.distinguished_name = DistinguishedName::new();
        p.distinguished_name.push(DnType::CommonName, role.as_str());
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
        p.extended_key_usages = if router {
            vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth]
        } else {
            vec![ExtendedKeyUsagePurpose::ClientAuth]
        };
        p.use_authority_key_identifier_extension = true;
        let key = KeyPair::generate().map_err(cert_error)?;
        let cert = p.signed_by(&key, &issuer).map_err(cert_error)?;
        let (cert_path, key_path) = role_files(out, role);
        write(&cert_path, cert.pem().as_bytes(), false)?;
        write(&key_path, key.serialize_pem().as_bytes(), true)?;
    }
    Ok(Written { files, names })
}

/// Writes a file whole; private keys readable by their owner only.
fn write(path: &Path, bytes: &[u8], private: bool) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| Error::Io { what: format!("cannot write {}", path.display()), source };
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(if private { 0o600 } else { 0o644 })
        .open(path)
        .map_err(io)?;
    f.write_all(bytes).and_then(|()| f.sync_all()).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_every_role_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let w = make(dir.path(), &["node-1,10.0.0.5".into()], false).unwrap();
        assert_eq!(w.files.len(), 2 + 2 * Role::ALL.len());
        assert!(w.names.contains(&"node-1".to_string()) && w.names.contains(&"10.0.0.5".to_string()));
        for f in &w.files {
            let text = std::fs::read_to_string(f).unwrap();
            assert!(text.starts_with("-----BEGIN"), "{}", f.display());
        }
        let mode = std::os::unix::fs::PermissionsExt::mode(
            &std::fs::metadata(dir.path().join("actor.key")).unwrap().permissions(),
        );
        assert_eq!(mode & 0o077, 0, "a private key readable by others");
        let err = make(dir.path(), &[], false).expect_err("files exist");
        assert!(err.to_string().contains("--force"), "{err}");
        make(dir.path(), &[], true).unwrap();
    }
}
