//! Argument groups several commands share.

use std::path::PathBuf;

use anyhow::Result;

/// TLS for a role: its certificate and key, and the CA of its peers. With all three, every
/// connection is mutual TLS; addresses of peers then start with `https://`.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TlsArgs {
    /// PEM CA certificate that peers' certificates must be signed by (a server with it
    /// requires client certificates: mutual TLS).
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// PEM certificate of this process (server certificate, and client certificate for mTLS).
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    pub fn files(&self) -> legnav_transport::grpc::TlsFiles {
        legnav_transport::grpc::TlsFiles {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
        }
    }

    /// Installs the client side for this process; returns the server side.
    pub fn apply(&self) -> Result<Option<tonic::transport::ServerTlsConfig>> {
        let files = self.files();
        if let Some(client) = files.client()? {
            legnav_transport::grpc::use_client_tls(client);
        }
        Ok(files.server()?)
    }
}
