//! HTTPS for the axum router: rustls over tokio, with graceful shutdown.
//! (gRPC TLS goes through tonic's own rustls integration.)

use rustls_pki_types::pem::{self, PemObject};
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use std::sync::Arc;
use thiserror::Error;

/// Why HTTPS could not be set up or stopped accepting.
#[derive(Debug, Error)]
pub enum TlsError {
    /// The certificate file is not valid PEM.
    #[error("bad TLS certificate PEM: {0}")]
    CertificatePem(pem::Error),
    /// The certificate file holds no certificate.
    #[error("the TLS certificate file holds no certificate")]
    NoCertificate,
    /// The key file is not valid PEM or holds no private key.
    #[error("bad TLS private key PEM: {0}")]
    KeyPem(pem::Error),
    /// rustls refused its safe default protocol versions.
    #[error("TLS protocol versions: {0}")]
    Protocols(rustls::Error),
    /// rustls refused the certificate and key (they do not match, or the key is unsupported).
    #[error("TLS certificate and key do not match: {0}")]
    Mismatch(rustls::Error),
    /// The listener could not accept a TCP connection.
    #[error("accepting a connection: {0}")]
    Accept(std::io::Error),
}

/// A rustls server config from PEM certificate chain and private key.
pub fn server_config(cert_pem: &[u8], key_pem: &[u8]) -> Result<rustls::ServerConfig, TlsError> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(cert_pem)
        .collect::<Result<_, _>>()
        .map_err(TlsError::CertificatePem)?;
    if certs.is_empty() {
        return Err(TlsError::NoCertificate);
    }
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(TlsError::KeyPem)?;
    // ring, as tonic's `tls-ring` uses: one crypto backend in the binary.
    #[allow(deprecated)]
    let mut cfg = rustls::ServerConfig::builder_with_provider(Arc::new(
        rustls::crypto::ring::default_provider(),
    ))
    .with_safe_default_protocol_versions()
    .map_err(TlsError::Protocols)?
    .with_no_client_auth()
    .with_single_cert(certs, key)
    .map_err(TlsError::Mismatch)?;
    cfg.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(cfg)
}

/// Serves `app` over TLS on `listener` until `shutdown`; connections in
/// flight finish on their own.
pub async fn serve_https(
    app: axum::Router,
    listener: tokio::net::TcpListener,
    cert_pem: &[u8],
    key_pem: &[u8],
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), TlsError> {
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(server_config(cert_pem, key_pem)?));
    tokio::pin!(shutdown);
    loop {
        let (tcp, _) = tokio::select! {
            r = listener.accept() => r.map_err(TlsError::Accept)?,
            _ = &mut shutdown => return Ok(()),
        };
        let acceptor = acceptor.clone();
        let app = app.clone();
        tokio::spawn(async move {
            // A failed handshake concerns that client only.
            let Ok(tls) = acceptor.accept(tcp).await else {
                return;
            };
            let service = hyper_util::service::TowerToHyperService::new(app);
            let _ =
                hyper_util::server::conn::auto::Builder::new(hyper_util::rt::TokioExecutor::new())
                    .serve_connection_with_upgrades(hyper_util::rt::TokioIo::new(tls), service)
                    .await;
        });
    }
}
