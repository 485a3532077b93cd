//! Bearer tokens of the control API and the actor service: from a file (`--token-file`) or the
//! environment (`PNP_TOKEN`). A server without a token refuses to bind anything but loopback.
//! And TLS (rustls, through tonic): PEM files for a server's identity and a client's trust.

use std::path::Path;

use anyhow::{bail, Context};

pub const TOKEN_ENV: &str = "PNP_TOKEN";

/// The token from `file` if given, else from `PNP_TOKEN`, else none. A file must hold one
/// non-empty line (trailing whitespace ignored).
pub fn load(file: Option<&Path>) -> anyhow::Result<Option<String>> {
    if let Some(f) = file {
        let text = std::fs::read_to_string(f).with_context(|| format!("reading token file {}", f.display()))?;
        let t = text.trim();
        if t.is_empty() || t.contains(char::is_whitespace) {
            bail!("token file {} must hold one token without spaces", f.display());
        }
        return Ok(Some(t.to_string()));
    }
    Ok(std::env::var(TOKEN_ENV).ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty()))
}

/// Refuses to serve on a non-loopback address without a token.
pub fn check_bind(addr: &std::net::SocketAddr, token: &Option<String>, what: &str) -> anyhow::Result<()> {
    if token.is_none() && !addr.ip().is_loopback() {
        bail!("{what}: refusing to listen on {addr} without a token (give --token-file or {TOKEN_ENV}, or bind 127.0.0.1)");
    }
    Ok(())
}

/// Adds `authorization: Bearer <token>` to a request.
pub fn authorize<T>(req: &mut tonic::Request<T>, token: &Option<String>) {
    if let Some(t) = token {
        if let Ok(v) = format!("Bearer {t}").parse() {
            req.metadata_mut().insert("authorization", v);
        }
    }
}

/// A server's TLS identity from PEM files (certificate chain, private key).
pub fn server_tls(cert: &Path, key: &Path) -> anyhow::Result<tonic::transport::ServerTlsConfig> {
    let read = |p: &Path, what: &str| std::fs::read(p).with_context(|| format!("reading the TLS {what} {}", p.display()));
    let identity = tonic::transport::Identity::from_pem(read(cert, "certificate")?, read(key, "key")?);
    Ok(tonic::transport::ServerTlsConfig::new().identity(identity))
}

/// TLS settings for a client of `url` that trusts `ca`: the server's name is checked against
/// the URL's host.
pub fn client_tls_for(ca: &Path, url: &str) -> anyhow::Result<tonic::transport::ClientTlsConfig> {
    let uri: tonic::transport::Uri = url.parse().with_context(|| format!("address `{url}`"))?;
    client_tls(ca, uri.host().unwrap_or("localhost"))
}

/// A client's TLS settings: trust the CA certificate in `ca` (PEM), and check the server's
/// name against `domain`.
pub fn client_tls(ca: &Path, domain: &str) -> anyhow::Result<tonic::transport::ClientTlsConfig> {
    let pem = std::fs::read(ca).with_context(|| format!("reading the TLS CA certificate {}", ca.display()))?;
    Ok(tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(pem)).domain_name(domain))
}
