//! TLS and mutual TLS on the coordinator's gRPC port, with certificates the test makes
//! (`tpsp_coordinator::certs`, rcgen): a client that trusts the run's CA gets its answer; a
//! plain-text client, a client that trusts another CA, and (under mutual TLS) a client with no
//! certificate or one from another CA are refused.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tpsp_coordinator::service::CoordinatorService;
use tpsp_coordinator::state::Core;
use tpsp_proto::config::RunConfig;
use tpsp_proto::tls::TlsFiles;
use tpsp_proto::v1;
use tpsp_sim::source::SceneSource;

/// A CA and a certificate it signed for localhost / 127.0.0.1, as `coordinator certs` writes
/// them, under `dir/name`.
fn pki(dir: &Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let f = tpsp_coordinator::certs::write(&dir.join(name), &["localhost".into(), "127.0.0.1".into()]).unwrap();
    (f.ca, f.cert, f.key)
}

async fn serve(tls: &TlsFiles) -> SocketAddr {
    let mut cfg = RunConfig::default();
    cfg.run.scenes = "gen:*@0..4".into();
    let source = Arc::new(SceneSource::parse(&cfg.run.scenes).unwrap());
    let svc = CoordinatorService::new(Core::new(cfg, "tls".into(), source, None));
    let (listener, addr) = tpsp_coordinator::server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let metrics = Arc::new(tpsp_coordinator::http::Metrics::new());
    let server_tls = tls.server_config().unwrap();
    assert!(server_tls.is_some());
    tokio::spawn(tpsp_coordinator::server::serve(listener, svc, metrics, server_tls, std::future::pending()));
    addr
}

/// GetStats as a client with `tls`: the run id, or the error with its causes.
async fn get_stats(addr: SocketAddr, tls: Option<&TlsFiles>) -> Result<String, String> {
    let mut c = tpsp_proto::client::connect_with(&format!("http://{addr}"), Duration::from_millis(600), tls)
        .await
        .map_err(|e| tpsp_proto::client::chain(&e))?;
    match c.get_stats(v1::GetStatsRequest {}).await {
        Ok(r) => Ok(r.into_inner().run_id),
        Err(e) => Err(tpsp_proto::client::chain(&e)),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_mutual_tls_admit_only_clients_of_the_runs_ca() {
    let dir = std::env::temp_dir().join(format!("tpsp-tls-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (ca, cert, key) = pki(&dir, "run");
    let (rogue_ca, rogue_cert, rogue_key) = pki(&dir, "rogue");
    let files = |ca: &PathBuf, id: Option<(&PathBuf, &PathBuf)>, client_auth: bool| TlsFiles {
        ca: Some(ca.clone()),
        cert: id.map(|(c, _)| c.clone()),
        key: id.map(|(_, k)| k.clone()),
        client_auth,
        domain: None,
    };

    // TLS: the server proves itself; clients need only trust its CA.
    let addr = serve(&files(&ca, Some((&cert, &key)), false)).await;
    assert_eq!(get_stats(addr, Some(&files(&ca, None, false))).await, Ok("tls".into()));
    let plain = get_stats(addr, None).await;
    assert!(plain.is_err(), "a plain-text client is answered: {plain:?}");
    let rogue = get_stats(addr, Some(&files(&rogue_ca, None, false))).await;
    assert!(rogue.as_ref().is_err_and(|e| e.contains("certificate")), "{rogue:?}");
    eprintln!("TLS: plain text refused ({}); another CA refused ({})", plain.unwrap_err(), rogue.unwrap_err());

    // Mutual TLS: the clients prove themselves too.
    let addr = serve(&files(&ca, Some((&cert, &key)), true)).await;
    let ours = files(&ca, Some((&cert, &key)), true);
    assert_eq!(get_stats(addr, Some(&ours)).await, Ok("tls".into()));
    let anonymous = get_stats(addr, Some(&files(&ca, None, false))).await;
    assert!(anonymous.is_err(), "a client without a certificate is answered: {anonymous:?}");
    let foreign = get_stats(addr, Some(&files(&ca, Some((&rogue_cert, &rogue_key)), true))).await;
    assert!(foreign.is_err(), "a client with another CA's certificate is answered: {foreign:?}");
    eprintln!(
        "mutual TLS: no client certificate refused ({}); another CA's refused ({})",
        anonymous.unwrap_err(),
        foreign.unwrap_err()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
