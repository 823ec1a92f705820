//! TLS for gRPC and HTTP by config (`grpc.tls_cert`/`tls_key`,
//! `http.tls_cert`/`tls_key`): a CA and a server certificate for
//! 127.0.0.1/localhost made at test time; clients that trust the CA get
//! through, plaintext clients and clients trusting another CA do not; API
//! keys are checked over TLS while health stays open; half a TLS config is
//! refused at startup.

use fibvla::serve::{RunningServer, ServeError};
use fibvla_proto::v1 as pb;
use fibvla_proto::v1::policy_client::PolicyClient;
use fibvla_tests::http1::{self, host_port};
use fibvla_tests::observation::jpeg_obs;
use fibvla_tests::{checkpoint, scratch, test_config, CkptSpec, TestServer};
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, ServerName};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite};
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use tonic::{Code, Request};

/// Bounds every network step, so that a server that never answers fails
/// the test instead of hanging it.
const STEP: Duration = Duration::from_secs(30);

/// A CA and a server certificate it signed, written as PEM files.
struct Pki {
    ca_pem: String,
    cert: PathBuf,
    key: PathBuf,
}

fn make_pki(name: &str) -> Pki {
    let ca_key = KeyPair::generate().expect("CA key");
    let mut ca = CertificateParams::new(Vec::<String>::new()).expect("CA params");
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("fibvla test CA {name}"));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca_pem = ca.self_signed(&ca_key).expect("CA certificate").pem();
    let issuer = Issuer::new(ca, ca_key);

    let key = KeyPair::generate().expect("server key");
    let mut params =
        CertificateParams::new(vec!["localhost".into(), "127.0.0.1".into()]).expect("params");
    params
        .distinguished_name
        .push(DnType::CommonName, "localhost");
    let cert = params.signed_by(&key, &issuer).expect("server certificate");

    let dir = scratch().join(format!("tls-{name}"));
    std::fs::create_dir_all(&dir).expect("tls dir");
    let (cert_path, key_path) = (dir.join("server.crt"), dir.join("server.key"));
    std::fs::write(&cert_path, cert.pem()).expect("write cert");
    std::fs::write(&key_path, key.serialize_pem()).expect("write key");
    Pki {
        ca_pem,
        cert: cert_path,
        key: key_path,
    }
}

/// A tiny-checkpoint server with TLS on gRPC and HTTP.
async fn tls_server(pki: &Pki, api_keys: &[&str]) -> TestServer {
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.openpi.listen = String::new();
    config.zenoh.enabled = false;
    for (cert, key) in [
        (&mut config.grpc.tls_cert, &mut config.grpc.tls_key),
        (&mut config.http.tls_cert, &mut config.http.tls_key),
    ] {
        *cert = pki.cert.display().to_string();
        *key = pki.key.display().to_string();
    }
    config.auth.api_keys = api_keys.iter().map(|k| k.to_string()).collect();
    TestServer::start(config).await
}

/// A gRPC channel over TLS trusting `ca_pem`, to `https://127.0.0.1:…`
/// (the certificate's IP SAN is what is verified).
async fn tls_channel(
    server: &TestServer,
    ca_pem: &str,
) -> Result<Channel, tonic::transport::Error> {
    let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca_pem));
    let endpoint = Channel::from_shared(format!("https://{}", host_port(&server.grpc_url)))
        .expect("endpoint")
        .tls_config(tls)?
        .connect_timeout(STEP)
        .timeout(STEP);
    endpoint.connect().await
}

fn with_key<T>(msg: T, key: Option<&str>) -> Request<T> {
    let mut req = Request::new(msg);
    if let Some(k) = key {
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {k}").parse().expect("ascii metadata"),
        );
    }
    req
}

/// Opens a session and infers step 0; returns the chunk.
async fn one_chunk(
    c: &mut PolicyClient<Channel>,
    key: Option<&str>,
) -> Result<pb::ActionChunk, tonic::Status> {
    let opened = c
        .open_session(with_key(
            pb::OpenSessionRequest {
                instruction: "pick up the bowl".into(),
                seed: Some(1),
                ..Default::default()
            },
            key,
        ))
        .await?
        .into_inner();
    let info = opened.info.expect("session info");
    let obs = jpeg_obs(
        &opened.session_id,
        0,
        &info.cameras,
        info.state_dim as usize,
    );
    Ok(c.infer(with_key(obs, key)).await?.into_inner())
}

/// A rustls client config trusting only `ca_pem`, offering HTTP/1.1.
fn https_client(ca_pem: &str) -> tokio_rustls::TlsConnector {
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(cert.expect("CA PEM")).expect("CA accepted");
    }
    // ring, as the server uses (deprecated only for lacking post-quantum
    // key exchange).
    #[allow(deprecated)]
    let mut cfg = rustls::ClientConfig::builder_with_provider(Arc::new(
        rustls::crypto::ring::default_provider(),
    ))
    .with_safe_default_protocol_versions()
    .expect("protocol versions")
    .with_root_certificates(roots)
    .with_no_client_auth();
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    tokio_rustls::TlsConnector::from(Arc::new(cfg))
}

/// A GET, with the API key (if any) as a bearer token.
async fn get_over<S: AsyncRead + AsyncWrite + Unpin>(
    s: S,
    host: &str,
    path: &str,
    key: Option<&str>,
) -> std::io::Result<Vec<u8>> {
    let auth = key.map_or(String::new(), |k| format!("Authorization: Bearer {k}\r\n"));
    http1::exchange(s, &http1::get_request(host, path, &auth)).await
}

/// An HTTPS GET to the server (certificate checked for `localhost`):
/// status and body (de-chunked).
async fn https_get(
    server: &TestServer,
    ca_pem: &str,
    path: &str,
    key: Option<&str>,
) -> (u16, String) {
    let addr = host_port(&server.http_url).to_string();
    let fetch = async {
        let tcp = tokio::net::TcpStream::connect(&addr).await?;
        let name = ServerName::try_from("localhost").expect("server name");
        let tls = https_client(ca_pem).connect(name, tcp).await?;
        get_over(tls, "localhost", path, key).await
    };
    let raw = tokio::time::timeout(STEP, fetch)
        .await
        .expect("HTTPS request timed out")
        .expect("HTTPS request");
    let r = http1::Response::parse(&raw).unwrap_or_else(|e| panic!("GET {path}: {e}"));
    (r.status(), r.text())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_and_https_need_a_client_that_trusts_the_ca() {
    let pki = make_pki("trusted");
    let server = tls_server(&pki, &[]).await;
    let spec = CkptSpec::tiny("fibvla");

    // gRPC over TLS, trusting the CA: a full chunk.
    let channel = tls_channel(&server, &pki.ca_pem)
        .await
        .expect("TLS channel");
    let mut c = PolicyClient::new(channel);
    let chunk = one_chunk(&mut c, None).await.expect("a chunk over TLS");
    assert_eq!(chunk.horizon as usize, spec.chunk);
    assert_eq!(chunk.action_dim as usize, spec.action_dim);
    assert_eq!(chunk.actions.len(), spec.chunk * spec.action_dim);

    // Plaintext gRPC to the TLS port: no answer.
    let plain = async {
        let ch = Channel::from_shared(server.grpc_url.clone())
            .expect("endpoint")
            .connect_timeout(STEP)
            .timeout(STEP)
            .connect()
            .await
            .map_err(|e| e.to_string())?;
        PolicyClient::new(ch)
            .get_info(pb::GetInfoRequest {})
            .await
            .map_err(|e| e.to_string())
    };
    let r = tokio::time::timeout(STEP * 2, plain)
        .await
        .expect("plaintext gRPC timed out");
    assert!(r.is_err(), "plaintext gRPC got an answer: {r:?}");

    // TLS trusting another CA: the server's certificate is refused.
    let other = make_pki("other");
    let r = match tls_channel(&server, &other.ca_pem).await {
        Ok(ch) => PolicyClient::new(ch)
            .get_info(pb::GetInfoRequest {})
            .await
            .map(|_| ())
            .map_err(|e| e.to_string()),
        Err(e) => Err(e.to_string()),
    };
    assert!(r.is_err(), "a client trusting another CA got through");

    // HTTPS: health and metrics (which counted the gRPC request).
    let (status, body) = https_get(&server, &pki.ca_pem, "/healthz", None).await;
    assert_eq!((status, body.as_str()), (200, "ok\n"));
    let (status, metrics) = https_get(&server, &pki.ca_pem, "/metrics", None).await;
    assert_eq!(status, 200, "{metrics}");
    assert!(
        metrics.contains("fibvla_requests_total{transport=\"grpc\",code=\"ok\"}"),
        "{metrics}"
    );

    // Plain HTTP to the HTTPS port gets no HTTP response.
    let addr = host_port(&server.http_url).to_string();
    let plain = async {
        let tcp = tokio::net::TcpStream::connect(&addr).await?;
        get_over(tcp, "localhost", "/healthz", None).await
    };
    let r = tokio::time::timeout(STEP, plain)
        .await
        .expect("plain HTTP timed out");
    if let Ok(bytes) = &r {
        assert!(
            !bytes.starts_with(b"HTTP/"),
            "plain HTTP was answered: {}",
            String::from_utf8_lossy(bytes)
        );
    }

    // HTTPS trusting another CA: the handshake fails.
    let r = tokio::time::timeout(STEP, async {
        let tcp = tokio::net::TcpStream::connect(&addr).await?;
        let name = ServerName::try_from("localhost").expect("server name");
        https_client(&other.ca_pem).connect(name, tcp).await
    })
    .await
    .expect("HTTPS handshake timed out");
    assert!(
        r.is_err(),
        "an HTTPS client trusting another CA got through"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_keys_are_checked_over_tls_and_health_stays_open() {
    let key = "tls-s3cret";
    let pki = make_pki("keys");
    let server = tls_server(&pki, &[key]).await;
    let channel = tls_channel(&server, &pki.ca_pem)
        .await
        .expect("TLS channel");
    let mut c = PolicyClient::new(channel);

    let chunk = one_chunk(&mut c, Some(key)).await.expect("accepted key");
    assert_eq!(
        chunk.actions.len(),
        chunk.horizon as usize * chunk.action_dim as usize
    );
    for presented in [None, Some("wrong-key")] {
        let e = one_chunk(&mut c, presented)
            .await
            .expect_err("refused credentials");
        assert_eq!(e.code(), Code::Unauthenticated, "{presented:?}: {e:?}");
    }
    let e = c
        .get_info(with_key(pb::GetInfoRequest {}, None))
        .await
        .expect_err("GetInfo without a key");
    assert_eq!(e.code(), Code::Unauthenticated);

    // HTTPS: health open, the API guarded.
    for path in ["/healthz", "/readyz"] {
        let (status, body) = https_get(&server, &pki.ca_pem, path, None).await;
        assert_eq!(status, 200, "{path}: {body}");
    }
    for presented in [None, Some("wrong-key")] {
        let (status, body) = https_get(&server, &pki.ca_pem, "/api/info", presented).await;
        assert_eq!(status, 401, "{presented:?}: {body}");
        assert!(body.contains("unauthenticated"), "{body}");
    }
    let (status, body) = https_get(&server, &pki.ca_pem, "/api/info", Some(key)).await;
    assert_eq!(status, 200, "{body}");
    let info: serde_json::Value = serde_json::from_str(&body).expect("JSON info");
    assert_eq!(info["state_dim"], 8, "{info}");
    server.stop().await;
}

/// The startup error, without a model load (validation comes first).
async fn start_error(config: fibvla::config::ServerConfig) -> String {
    match RunningServer::start(config).await {
        Ok(server) => {
            server.shutdown().await;
            panic!("the server started");
        }
        Err(ServeError::Config(e)) => e.to_string(),
        Err(e) => panic!("not a configuration error: {e}"),
    }
}

#[tokio::test]
async fn half_a_tls_config_is_refused_naming_both_keys() {
    let pki = make_pki("half");
    let ckpt = checkpoint(&CkptSpec::tiny("fibvla"));
    let cert = pki.cert.display().to_string();

    let mut config = test_config(&ckpt);
    config.grpc.tls_cert = cert.clone();
    let m = start_error(config).await;
    assert!(
        m.contains("grpc.tls_cert") && m.contains("grpc.tls_key"),
        "{m}"
    );

    let mut config = test_config(&ckpt);
    config.http.tls_key = pki.key.display().to_string();
    let m = start_error(config).await;
    assert!(
        m.contains("http.tls_cert") && m.contains("http.tls_key"),
        "{m}"
    );

    // Both set, but the key file is missing: named in the error.
    let mut config = test_config(&ckpt);
    config.http.tls_cert = cert;
    config.http.tls_key = scratch().join("no-such.key").display().to_string();
    let m = start_error(config).await;
    assert!(m.contains("no-such.key"), "{m}");
}
