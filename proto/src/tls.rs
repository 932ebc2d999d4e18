//! Optional TLS (and mutual TLS) for every gRPC link, with tonic's rustls support.
//!
//! Off unless asked for. Like the token, the settings come from the environment, never from
//! `config.toml` or a command line, so `coordinator up` hands them to its children by
//! inheritance and a k8s pod or a compose service sets them from a Secret or an env file:
//!
//! - `TPSP_TLS_CA`: a PEM file of the CA that signed the servers' certificates. Set, every
//!   client connects over TLS (an `http://` address is taken as `https://`) and checks the
//!   server against it.
//! - `TPSP_TLS_CERT` and `TPSP_TLS_KEY`: this process's certificate chain and private key (PEM).
//!   Set, the gRPC servers (the coordinator, the perturber) serve TLS only; under mutual TLS the
//!   clients present them too.
//! - `TPSP_TLS_CLIENT_AUTH=1`: mutual TLS. Servers refuse a client without a certificate signed
//!   by `TPSP_TLS_CA`, and clients present `TPSP_TLS_CERT` / `TPSP_TLS_KEY`.
//! - `TPSP_TLS_DOMAIN` (optional): the name to check the server's certificate for, when it is
//!   not the host of the address (for example a certificate for `coordinator` reached at an IP).
//!
//! On one host the same files serve every process (a certificate for `localhost` and
//! `127.0.0.1`); in k8s each pod mounts its own pair at the same path.

use std::path::{Path, PathBuf};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

pub const CA_ENV: &str = "TPSP_TLS_CA";
pub const CERT_ENV: &str = "TPSP_TLS_CERT";
pub const KEY_ENV: &str = "TPSP_TLS_KEY";
pub const CLIENT_AUTH_ENV: &str = "TPSP_TLS_CLIENT_AUTH";
pub const DOMAIN_ENV: &str = "TPSP_TLS_DOMAIN";

/// Every variable this module reads (for the supervisor, which passes them on).
pub const ALL_ENV: [&str; 5] = [CA_ENV, CERT_ENV, KEY_ENV, CLIENT_AUTH_ENV, DOMAIN_ENV];

/// Where a process's TLS material lies, as given (not yet read).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TlsFiles {
    /// The CA clients trust, and under mutual TLS the one servers require client certificates from.
    pub ca: Option<PathBuf>,
    /// This process's certificate chain and key.
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
    /// Mutual TLS.
    pub client_auth: bool,
    /// The name to check the server's certificate for, instead of the address's host.
    pub domain: Option<String>,
}

/// A TLS setting that cannot be used; names the variable and the file.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{var}: cannot read {}: {err}", path.display())]
    Read { var: &'static str, path: PathBuf, err: std::io::Error },
    #[error("{var}: {} holds no PEM block (-----BEGIN …)", path.display())]
    NotPem { var: &'static str, path: PathBuf },
    #[error("{0}")]
    Incomplete(String),
    #[error("TLS: {0}")]
    Tonic(String),
}

impl TlsFiles {
    /// The settings of this process's environment; `None` when no TLS variable is set.
    pub fn from_env() -> Result<Option<TlsFiles>, TlsError> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// The settings from `get` (the environment, or a map in tests); `None` when none is set.
    pub fn from_vars(get: impl Fn(&str) -> Option<String>) -> Result<Option<TlsFiles>, TlsError> {
        let path = |k: &str| get(k).filter(|v| !v.is_empty()).map(PathBuf::from);
        let client_auth = match get(CLIENT_AUTH_ENV).as_deref().map(str::trim) {
            None | Some("") | Some("0") | Some("false") => false,
            Some("1") | Some("true") => true,
            Some(v) => return Err(TlsError::Incomplete(format!("{CLIENT_AUTH_ENV}: must be 1 or 0, got {v:?}"))),
        };
        let f = TlsFiles {
            ca: path(CA_ENV),
            cert: path(CERT_ENV),
            key: path(KEY_ENV),
            client_auth,
            domain: get(DOMAIN_ENV).filter(|d| !d.is_empty()),
        };
        if f == TlsFiles::default() {
            return Ok(None);
        }
        if f.cert.is_some() != f.key.is_some() {
            return Err(TlsError::Incomplete(format!("{CERT_ENV} and {KEY_ENV} must be set together")));
        }
        if f.client_auth && (f.ca.is_none() || f.cert.is_none()) {
            return Err(TlsError::Incomplete(format!(
                "{CLIENT_AUTH_ENV}=1 (mutual TLS) needs {CA_ENV}, {CERT_ENV} and {KEY_ENV}"
            )));
        }
        Ok(Some(f))
    }

    /// The servers' side: `None` without a certificate (they serve plain gRPC).
    pub fn server_config(&self) -> Result<Option<ServerTlsConfig>, TlsError> {
        let Some(identity) = self.identity()? else { return Ok(None) };
        let mut c = ServerTlsConfig::new().identity(identity);
        if self.client_auth {
            let ca = self
                .ca
                .as_deref()
                .ok_or_else(|| TlsError::Incomplete(format!("{CLIENT_AUTH_ENV}=1 needs {CA_ENV}")))?;
            c = c.client_ca_root(Certificate::from_pem(read_pem(CA_ENV, ca)?));
        }
        Ok(Some(c))
    }

    /// The clients' side: `None` without a CA (they connect in plain text).
    pub fn client_config(&self) -> Result<Option<ClientTlsConfig>, TlsError> {
        let Some(ca) = self.ca.as_deref() else { return Ok(None) };
        let mut c = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem(CA_ENV, ca)?));
        if self.client_auth
            && let Some(id) = self.identity()?
        {
            c = c.identity(id);
        }
        if let Some(d) = &self.domain {
            c = c.domain_name(d.clone());
        }
        Ok(Some(c))
    }

    fn identity(&self) -> Result<Option<Identity>, TlsError> {
        match (&self.cert, &self.key) {
            (Some(c), Some(k)) => Ok(Some(Identity::from_pem(read_pem(CERT_ENV, c)?, read_pem(KEY_ENV, k)?))),
            _ => Ok(None),
        }
    }
}

/// `url` with the scheme a TLS client needs: `http://` becomes `https://`.
pub fn https(url: &str) -> String {
    match url.strip_prefix("http://") {
        Some(rest) => format!("https://{rest}"),
        None => url.to_string(),
    }
}

fn read_pem(var: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    let bytes = std::fs::read(path).map_err(|err| TlsError::Read { var, path: path.to_path_buf(), err })?;
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(TlsError::NotPem { var, path: path.to_path_buf() });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn vars(kv: &[(&str, &str)]) -> Result<Option<TlsFiles>, TlsError> {
        let m: HashMap<String, String> = kv.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        TlsFiles::from_vars(|k| m.get(k).cloned())
    }

    #[test]
    fn settings_come_together_or_are_refused_by_name() {
        assert!(vars(&[]).unwrap().is_none(), "nothing set: plain gRPC");
        let f = vars(&[(CA_ENV, "/ca.pem")]).unwrap().unwrap();
        assert_eq!((f.ca.as_deref(), f.cert.as_deref(), f.client_auth), (Some(Path::new("/ca.pem")), None, false));
        let e = vars(&[(CERT_ENV, "/c.pem")]).unwrap_err().to_string();
        assert!(e.contains(CERT_ENV) && e.contains(KEY_ENV), "{e}");
        let e = vars(&[(CA_ENV, "/ca.pem"), (CLIENT_AUTH_ENV, "1")]).unwrap_err().to_string();
        assert!(e.contains("mutual TLS"), "{e}");
        let e = vars(&[(CA_ENV, "/ca.pem"), (CLIENT_AUTH_ENV, "yes")]).unwrap_err().to_string();
        assert!(e.contains(CLIENT_AUTH_ENV), "{e}");
    }

    #[test]
    fn unreadable_or_non_pem_files_are_named() {
        let dir = std::env::temp_dir().join(format!("tpsp-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, b"not a certificate").unwrap();
        let f = TlsFiles { ca: Some(junk.clone()), ..Default::default() };
        let e = f.client_config().unwrap_err().to_string();
        assert!(e.starts_with(CA_ENV) && e.contains("junk.pem") && e.contains("no PEM"), "{e}");
        let f = TlsFiles { cert: Some(dir.join("absent.pem")), key: Some(junk), ..Default::default() };
        let e = f.server_config().unwrap_err().to_string();
        assert!(e.starts_with(CERT_ENV) && e.contains("absent.pem"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn http_becomes_https() {
        assert_eq!(https("http://127.0.0.1:5"), "https://127.0.0.1:5");
        assert_eq!(https("https://c:5"), "https://c:5");
    }
}
