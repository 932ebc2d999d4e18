//! `coordinator certs`: a private CA and one certificate it signs, for TLS on one host or a
//! small cluster ([`tpsp_proto::tls`]). The certificate serves both sides (server and client
//! authentication), so the same pair works for the coordinator, the perturber and, under
//! mutual TLS, every worker. For a real cluster, use your own PKI (cert-manager, …); this is
//! for trying it and for the tests.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// The files [`write`] makes, in its folder.
#[derive(Clone, Debug)]
pub struct CertFiles {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// The PEM texts of a CA certificate and of a certificate for `hosts` (names or IP addresses)
/// it signed, with that certificate's key: `(ca, cert, key)`.
pub fn generate(hosts: &[String]) -> anyhow::Result<(String, String, String)> {
    let mut ca_params = CertificateParams::new(Vec::<String>::new())?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, "tpsp private CA");
    ca_params.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca_params.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca_params, ca_key);

    let mut params = CertificateParams::new(hosts.to_vec())?;
    params.distinguished_name.push(DnType::CommonName, hosts.first().map_or("tpsp", |h| h.as_str()));
    params.use_authority_key_identifier_extension = true;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
    params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    let key = KeyPair::generate()?;
    let cert = params.signed_by(&key, &issuer)?;
    Ok((ca_cert.pem(), cert.pem(), key.serialize_pem()))
}

/// Write `ca.pem`, `cert.pem` and `key.pem` (mode 0600) into `dir`, for `hosts`.
pub fn write(dir: &Path, hosts: &[String]) -> anyhow::Result<CertFiles> {
    anyhow::ensure!(!hosts.is_empty(), "--hosts: give at least one name or address");
    std::fs::create_dir_all(dir)?;
    let (ca, cert, key) = generate(hosts)?;
    let f = CertFiles { ca: dir.join("ca.pem"), cert: dir.join("cert.pem"), key: dir.join("key.pem") };
    std::fs::write(&f.ca, ca)?;
    std::fs::write(&f.cert, cert)?;
    write_private(&f.key, key.as_bytes())?;
    Ok(f)
}

fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    use std::os::unix::fs::PermissionsExt;
    let mut f = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).open(path)?;
    // An existing file keeps its mode on open: set it.
    f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    f.write_all(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn writes_pem_files_with_a_private_key_only_its_owner_reads() {
        let dir = std::env::temp_dir().join(format!("tpsp-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let f = write(&dir, &["localhost".into(), "127.0.0.1".into()]).unwrap();
        for p in [&f.ca, &f.cert, &f.key] {
            assert!(std::fs::read_to_string(p).unwrap().starts_with("-----BEGIN "), "{}", p.display());
        }
        assert_eq!(std::fs::metadata(&f.key).unwrap().permissions().mode() & 0o777, 0o600);
        assert!(write(&dir, &[]).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
