//! How `dap-cli` reaches a server: TLS (the CA that verifies the server, the name it must
//! carry, a client identity for mutual TLS) and the bearer token, shared by every subcommand.
//! `ConnectArgs` is flattened into each of them; `Connector` reads the files once and builds
//! every endpoint, channel and client with the same settings, and explains failures.
use std::error::Error as StdError;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Request, Status};

use crate::client::resolve::Target;
use crate::proto::planner_client::PlannerClient;
use crate::proto::GetModelInfoRequest;

/// The connection options of every subcommand that talks to a server.
#[derive(clap::Args, Clone, Debug, Default)]
#[command(next_help_heading = "Connection: TLS and the bearer token")]
pub struct ConnectArgs {
    /// PEM CA certificate(s) that verify the server's certificate (for a self-signed one: the
    /// certificate itself). Turns TLS on, as does an https:// URL.
    #[arg(long, env = "DAP_CLI_TLS_CA", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// Name the server's certificate must carry (default: the host of the server URL).
    #[arg(long, env = "DAP_CLI_TLS_DOMAIN", value_name = "NAME")]
    pub tls_domain: Option<String>,
    /// PEM client certificate (chain), for servers that require mutual TLS; needs --tls-key.
    #[arg(long, env = "DAP_CLI_TLS_CERT", value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "DAP_CLI_TLS_KEY", value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// File holding the bearer token sent as `authorization: Bearer <token>` (surrounding
    /// whitespace ignored; the token is never printed).
    #[arg(long, env = "DAP_CLI_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
}

/// Adds `authorization: Bearer <token>` to every request, when there is a token.
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// What a server said to a first call (`Connector::probe`).
pub enum Probe {
    Ready,
    /// Away or busy for now (no connection, UNAVAILABLE): it may serve later.
    Down(String),
    /// It will not serve these settings: the TLS handshake failed, the token was refused, or
    /// another answer than UNAVAILABLE.
    Refused(String),
}

/// A channel that carries the bearer token.
pub type Authed<S> = InterceptedService<S, BearerToken>;

/// The settings read from `ConnectArgs`: build endpoints and clients with them.
#[derive(Clone, Default)]
pub struct Connector {
    /// Some: TLS, with the CA, the domain override and the client identity.
    tls: Option<ClientTlsConfig>,
    has_domain: bool,
    has_identity: bool,
    token: BearerToken,
    token_file: Option<PathBuf>,
}

/// TLS verifies the server with the given CA only: no system roots are built in.
const NEEDS_CA: &str = "TLS needs --tls-ca FILE: the CA that signed the server's certificate";

fn read(flag: &str, p: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(p).map_err(|e| format!("{flag} {}: cannot read: {e}", p.display()))
}

/// The PEM certificates of `p`, checked: at least one, every section well formed.
fn read_certs(flag: &str, p: &Path) -> Result<Vec<u8>, String> {
    let pem = read(flag, p)?;
    let n = CertificateDer::pem_slice_iter(&pem)
        .try_fold(0usize, |n, c| c.map(|_| n + 1))
        .map_err(|e| format!("{flag} {}: bad PEM: {e}", p.display()))?;
    if n == 0 {
        return Err(format!("{flag} {}: no PEM certificate (-----BEGIN CERTIFICATE-----) in the file", p.display()));
    }
    Ok(pem)
}

/// The token of `p`: trimmed, not empty, printable ASCII without spaces (the server's rule).
fn read_token(p: &Path) -> Result<MetadataValue<Ascii>, String> {
    let bytes = read("--token-file", p)?;
    let what = |why: &str| format!("--token-file {}: {why}", p.display());
    let text = std::str::from_utf8(&bytes).map_err(|_| what("the token is not printable ASCII"))?;
    let token = text.trim();
    if token.is_empty() {
        return Err(what("the file is empty (no token)"));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(what("the token must be printable ASCII without spaces"));
    }
    MetadataValue::try_from(format!("Bearer {token}")).map_err(|_| what("the token is not a valid header value"))
}

/// `e`, then its sources in turn.
fn sources<'a>(e: &'a (dyn StdError + 'static)) -> impl Iterator<Item = &'a (dyn StdError + 'static)> {
    std::iter::successors(Some(e), |&e| e.source())
}

/// `e` and its sources, each once ("a: b: c").
fn chain(e: &(dyn StdError + 'static)) -> String {
    let mut out = String::new();
    for text in sources(e).map(|s| s.to_string()) {
        if out.is_empty() {
            out = text;
        } else if !out.contains(&text) {
            out = format!("{out}: {text}");
        }
    }
    out
}

/// Whether some error in the chain is an I/O error of this kind.
fn io_kind(e: &(dyn StdError + 'static), kind: std::io::ErrorKind) -> bool {
    sources(e).any(|s| s.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == kind))
}

/// Whether nothing listens at the address (no TLS hint is of use then).
fn refused(e: &(dyn StdError + 'static)) -> bool {
    io_kind(e, std::io::ErrorKind::ConnectionRefused)
}

/// Whether a transport failure came from the TLS layer: rustls reports through `InvalidData`,
/// tonic's own TLS errors (no HTTP/2 negotiated, handshake timeout) say so in words.
fn is_tls_failure(e: &(dyn StdError + 'static)) -> bool {
    io_kind(e, std::io::ErrorKind::InvalidData)
        || sources(e)
            .map(|s| s.to_string())
            .any(|t| t.contains("certificate") || t.contains("TLS") || t.contains("handshake"))
}

impl Connector {
    /// Reads and checks every file the options name.
    pub fn new(a: &ConnectArgs) -> Result<Connector, String> {
        let mut c = Connector {
            has_domain: a.tls_domain.is_some(),
            has_identity: a.tls_cert.is_some(),
            ..Connector::default()
        };
        if a.tls_ca.is_some() || a.tls_cert.is_some() || a.tls_domain.is_some() {
            c.tls = Some(Self::tls(a)?);
        }
        if let Some(p) = &a.token_file {
            c.token = BearerToken(Some(read_token(p)?));
            c.token_file = Some(p.clone());
        }
        Ok(c)
    }

    fn tls(a: &ConnectArgs) -> Result<ClientTlsConfig, String> {
        let Some(ca) = &a.tls_ca else { return Err(NEEDS_CA.into()) };
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_certs("--tls-ca", ca)?));
        if let Some(d) = &a.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        if let (Some(cert), Some(key)) = (&a.tls_cert, &a.tls_key) {
            let cert = read_certs("--tls-cert", cert)?;
            let key_pem = read("--tls-key", key)?;
            PrivateKeyDer::from_pem_slice(&key_pem)
                .map_err(|e| format!("--tls-key {}: no usable PEM private key: {e}", key.display()))?;
            tls = tls.identity(Identity::from_pem(cert, key_pem));
        }
        Ok(tls)
    }

    /// Whether connections use TLS for `url` (https://, or any TLS option).
    fn tls_for(&self, url: &str) -> Result<Option<&ClientTlsConfig>, String> {
        match &self.tls {
            Some(t) => Ok(Some(t)),
            None if url.starts_with("https://") => Err(format!("{url}: {NEEDS_CA}")),
            None => Ok(None),
        }
    }

    /// The endpoint of `url`, with TLS when asked for (an http:// URL then dials TLS too).
    pub fn endpoint(&self, url: &str) -> Result<Endpoint, String> {
        let tls = self.tls_for(url)?;
        let dial = match (tls, url.strip_prefix("http://")) {
            (Some(_), Some(rest)) => format!("https://{rest}"),
            _ => url.to_string(),
        };
        let e = Endpoint::from_shared(dial).map_err(|e| format!("{url}: not a server URL: {e}"))?;
        Self::finish(url, e, tls.cloned())
    }

    fn finish(url: &str, e: Endpoint, tls: Option<ClientTlsConfig>) -> Result<Endpoint, String> {
        let e = e.connect_timeout(Duration::from_secs(5));
        match tls {
            None => Ok(e),
            Some(t) => e.tls_config(t).map_err(|e| format!("{url}: TLS settings refused: {}", chain(&e))),
        }
    }

    /// The endpoint of `t` dialled at `addr` (one of its host's addresses): requests carry the
    /// URL's `host:port` as their authority, and TLS verifies, and sends as SNI, the URL's host
    /// name (or --tls-domain), not the address.
    pub fn endpoint_at(&self, t: &Target, addr: SocketAddr) -> Result<Endpoint, String> {
        let url = &t.url;
        let tls = self.tls_for(url)?;
        let scheme = if tls.is_some() { "https" } else { t.scheme.as_str() };
        let e = Endpoint::from_shared(format!("{scheme}://{addr}")).map_err(|e| format!("{url}: {addr}: {e}"))?;
        let origin =
            format!("{scheme}://{}", t.authority).parse().map_err(|e| format!("{url}: not a server URL: {e}"))?;
        let tls = tls.map(|c| if self.has_domain { c.clone() } else { c.clone().domain_name(t.host.clone()) });
        Self::finish(url, e.origin(origin), tls)
    }

    /// A connected channel to `url`.
    pub async fn channel(&self, url: &str) -> Result<Channel, String> {
        self.endpoint(url)?.connect().await.map_err(|e| self.transport_error(url, &e))
    }

    /// The interceptor that adds the bearer token.
    pub fn interceptor(&self) -> BearerToken {
        self.token.clone()
    }

    /// `inner` with the bearer token on every call.
    pub fn authed<S>(&self, inner: S) -> Authed<S> {
        InterceptedService::new(inner, self.interceptor())
    }

    /// A Planner client of `url`, connected, carrying the token.
    pub async fn planner(&self, url: &str) -> Result<PlannerClient<Authed<Channel>>, String> {
        Ok(PlannerClient::new(self.authed(self.channel(url).await?)))
    }

    /// Connects to `url` and asks for the model's description (which needs the token), each
    /// within `timeout`.
    pub async fn probe(&self, url: &str, timeout: Duration) -> Probe {
        match self.endpoint(url) {
            Ok(e) => self.probe_endpoint(url, e, timeout).await,
            Err(e) => Probe::Refused(e),
        }
    }

    /// As `probe`, for a built endpoint; `url` names it in the messages.
    pub async fn probe_endpoint(&self, url: &str, endpoint: Endpoint, timeout: Duration) -> Probe {
        let tls_failure = |e: &(dyn StdError + 'static)| self.tls.is_some() && is_tls_failure(e);
        let ch = match tokio::time::timeout(timeout, endpoint.connect()).await {
            Err(_) => return Probe::Down(format!("{url}: no connection in {timeout:?}")),
            Ok(Err(e)) if tls_failure(&e) => return Probe::Refused(self.transport_error(url, &e)),
            Ok(Err(e)) => return Probe::Down(self.transport_error(url, &e)),
            Ok(Ok(ch)) => ch,
        };
        let mut req = Request::new(GetModelInfoRequest {});
        req.set_timeout(timeout);
        let mut client = PlannerClient::new(self.authed(ch));
        match tokio::time::timeout(timeout, client.get_model_info(req)).await {
            Ok(Ok(_)) => Probe::Ready,
            Err(_) => Probe::Down(format!("{url}: no answer in {timeout:?}")),
            Ok(Err(s)) => {
                let why = format!("{url}: {}", self.explain(&s));
                match StdError::source(&s) {
                    Some(e) if tls_failure(e) => Probe::Refused(why),
                    Some(_) => Probe::Down(why),
                    None if matches!(s.code(), Code::Unavailable | Code::ResourceExhausted) => Probe::Down(why),
                    None => Probe::Refused(why),
                }
            }
        }
    }

    /// A failure to connect to `url`, in words: which layer failed and what to check.
    pub fn transport_error(&self, url: &str, e: &(dyn StdError + 'static)) -> String {
        format!("{url}: {}", self.describe(e))
    }

    fn describe(&self, e: &(dyn StdError + 'static)) -> String {
        let why = chain(e);
        if self.tls.is_none() {
            // A plaintext client of a TLS port sees the connection closed, not a TLS error.
            let hint = if refused(e) { "" } else { " (if the server serves TLS: an https:// URL and --tls-ca)" };
            return format!("connection failed: {why}{hint}");
        }
        if is_tls_failure(e) {
            let domain = if self.has_domain { "--tls-domain" } else { "the URL's host (or --tls-domain)" };
            return format!(
                "TLS handshake failed: {why} (check that --tls-ca signed the server's certificate, that the \
                 certificate names {domain}, and --tls-cert/--tls-key if the server requires mutual TLS)"
            );
        }
        if self.has_identity || refused(e) {
            return format!("connection failed: {why}");
        }
        // With TLS 1.3 a server that requires a client certificate refuses it after the
        // client's side of the handshake, so the client sees the connection closed.
        format!("connection failed: {why} (a server that requires mutual TLS closes the connection of a client without --tls-cert and --tls-key)")
    }

    /// A failed call, in words: UNAUTHENTICATED says whether the token was missing or refused,
    /// transport failures say which layer failed.
    pub fn explain(&self, s: &Status) -> String {
        match (s.code(), &self.token_file) {
            (Code::Unauthenticated, None) => format!(
                "the server requires a bearer token and none was sent: give --token-file FILE (server: {})",
                s.message()
            ),
            (Code::Unauthenticated, Some(p)) => {
                format!("the server refused the bearer token of --token-file {} (server: {})", p.display(), s.message())
            }
            // A status with a source failed here (the transport); one without came from the server.
            _ => match StdError::source(s) {
                Some(e) => self.describe(e),
                None => format!("{:?}: {}", s.code(), s.message()),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str, text: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("dap-connect-{}-{name}", std::process::id()));
        std::fs::write(&p, text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        p
    }

    #[test]
    fn tokens_are_trimmed_checked_and_never_echoed() {
        let ok = temp("ok", "  s3cret\n");
        assert_eq!(read_token(&ok).unwrap().to_str().unwrap(), "Bearer s3cret");
        let empty = temp("empty", " \n\t");
        let e = read_token(&empty).unwrap_err();
        assert!(e.contains("--token-file") && e.contains("empty"), "{e}");
        let spaced = temp("spaced", "two words\n");
        let e = read_token(&spaced).unwrap_err();
        assert!(e.contains("printable ASCII") && !e.contains("two words"), "{e}");
        let e = read_token(Path::new("/nonexistent/token")).unwrap_err();
        assert!(e.contains("/nonexistent/token") && e.contains("cannot read"), "{e}");
        for p in [ok, empty, spaced] {
            let _ = std::fs::remove_file(p);
        }
    }

    #[test]
    fn files_that_are_not_pem_certificates_are_named() {
        let junk = temp("junk", "not a certificate\n");
        let e = read_certs("--tls-ca", &junk).unwrap_err();
        assert!(e.contains("--tls-ca") && e.contains("no PEM certificate"), "{e}");
        let broken = temp("broken", "-----BEGIN CERTIFICATE-----\n!!!!\n-----END CERTIFICATE-----\n");
        let e = read_certs("--tls-ca", &broken).unwrap_err();
        assert!(e.contains("bad PEM"), "{e}");
        for p in [junk, broken] {
            let _ = std::fs::remove_file(p);
        }
    }

    #[test]
    fn tls_is_on_for_https_or_any_tls_option_and_needs_a_ca() {
        let plain = Connector::new(&ConnectArgs::default()).unwrap();
        assert!(plain.endpoint("http://127.0.0.1:1").is_ok());
        let e = plain.endpoint("https://127.0.0.1:1").unwrap_err();
        assert!(e.contains("--tls-ca"), "{e}");
        let a = ConnectArgs { tls_domain: Some("dap-planner".into()), ..ConnectArgs::default() };
        let e = Connector::new(&a).err().unwrap();
        assert!(e.contains("--tls-ca"), "{e}");
    }

    #[test]
    fn unauthenticated_says_whether_the_token_was_missing_or_refused() {
        let s = Status::unauthenticated("invalid bearer token");
        let none = Connector::default().explain(&s);
        assert!(none.contains("none was sent") && none.contains("--token-file"), "{none}");
        let c = Connector { token_file: Some("/run/token".into()), ..Connector::default() };
        let refused = c.explain(&s);
        assert!(refused.contains("refused") && refused.contains("/run/token"), "{refused}");
    }
}
