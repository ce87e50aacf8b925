//! The addresses behind `--server` URLs: every IPv4 and IPv6 address of a host name (a
//! headless Kubernetes Service lists one per replica), from an `/etc/hosts`-style override file
//! first, then DNS (`tokio::net::lookup_host`). A URL whose host is an IP address is that
//! address alone.
use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};

/// One `--server` URL, taken apart.
#[derive(Clone, Debug)]
pub struct Target {
    /// The URL as given.
    pub url: String,
    /// `http` or `https`.
    pub scheme: String,
    /// The host as written, without IPv6 brackets: the name TLS verifies.
    pub host: String,
    pub port: u16,
    /// `host:port` as the URL writes it (the `:authority` of the requests).
    pub authority: String,
    /// Some: the host is an IP address (nothing to resolve).
    pub ip: Option<IpAddr>,
}

impl Target {
    pub fn parse(url: &str) -> Result<Target, String> {
        let bad = |why: &str| format!("--server {url}: {why}");
        let uri: tonic::codegen::http::Uri = url.parse().map_err(|e| bad(&format!("not a server URL: {e}")))?;
        let scheme = match uri.scheme_str() {
            Some(s @ ("http" | "https")) => s.to_string(),
            _ => return Err(bad("expected an http:// or https:// URL")),
        };
        let host = uri.host().filter(|h| !h.is_empty()).ok_or_else(|| bad("the URL names no host"))?;
        let host = host.trim_start_matches('[').trim_end_matches(']').to_string();
        let port = uri.port_u16().unwrap_or(if scheme == "https" { 443 } else { 80 });
        let ip = host.parse().ok();
        let authority = uri.authority().map_or_else(|| host.clone(), |a| a.as_str().to_string());
        Ok(Target { url: url.to_string(), scheme, host, port, authority, ip })
    }
}

/// The parsed override file: its addresses by lower-case host name, in file order.
#[derive(Debug, Default)]
pub struct Hosts(BTreeMap<String, Vec<IpAddr>>);

impl Hosts {
    /// Lines `ADDRESS NAME...`; `#` starts a comment; blank lines are skipped.
    pub fn parse(path: &Path, text: &str) -> Result<Hosts, String> {
        let mut names: BTreeMap<String, Vec<IpAddr>> = BTreeMap::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("");
            let mut words = line.split_whitespace();
            let Some(addr) = words.next() else { continue };
            let at = || format!("{}: line {}", path.display(), i + 1);
            let ip: IpAddr = addr
                .parse()
                .map_err(|_| format!("{}: `{addr}` is not an IP address (expected `ADDRESS NAME...`)", at()))?;
            let mut any = false;
            for name in words {
                any = true;
                let list = names.entry(name.to_ascii_lowercase()).or_default();
                if !list.contains(&ip) {
                    list.push(ip);
                }
            }
            if !any {
                return Err(format!("{}: address {addr} names no host (expected `ADDRESS NAME...`)", at()));
            }
        }
        Ok(Hosts(names))
    }

    pub fn read(path: &Path) -> Result<Hosts, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read the hosts file: {e}", path.display()))?;
        Hosts::parse(path, &text)
    }

    fn lookup(&self, host: &str) -> Option<&[IpAddr]> {
        self.0.get(&host.to_ascii_lowercase()).map(Vec::as_slice)
    }
}

/// One address to dial and the `--server` it stands for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Resolved {
    pub addr: SocketAddr,
    /// Index into `Resolver::targets`.
    pub target: usize,
}

/// Resolves every `--server` to all its addresses, as often as asked.
#[derive(Clone, Debug)]
pub struct Resolver {
    pub targets: Vec<Target>,
    pub hosts_file: Option<PathBuf>,
}

impl Resolver {
    pub fn new(urls: &[String], hosts_file: Option<PathBuf>) -> Result<Resolver, String> {
        if urls.is_empty() {
            return Err("no --server given".into());
        }
        let targets = urls.iter().map(|u| Target::parse(u)).collect::<Result<Vec<_>, _>>()?;
        Ok(Resolver { targets, hosts_file })
    }

    /// Whether some target is a host name (so that resolving again may change the set).
    pub fn has_names(&self) -> bool {
        self.targets.iter().any(|t| t.ip.is_none())
    }

    /// Every address of every target, once per target (two targets may share one: the
    /// balancer keeps one endpoint of it, the check before the run asks for each); the hosts
    /// file, read afresh, before DNS.
    pub async fn resolve(&self) -> Result<Vec<Resolved>, String> {
        let hosts = match &self.hosts_file {
            Some(p) => Hosts::read(p)?,
            None => Hosts::default(),
        };
        let mut out: Vec<Resolved> = Vec::new();
        for (target, t) in self.targets.iter().enumerate() {
            let addrs: Vec<SocketAddr> = match (t.ip, hosts.lookup(&t.host)) {
                (Some(ip), _) => vec![SocketAddr::new(ip, t.port)],
                (None, Some(ips)) => ips.iter().map(|ip| SocketAddr::new(*ip, t.port)).collect(),
                (None, None) => tokio::net::lookup_host((t.host.as_str(), t.port))
                    .await
                    .map_err(|e| format!("--server {}: cannot resolve {}: {e}", t.url, t.host))?
                    .collect(),
            };
            if addrs.is_empty() {
                return Err(format!("--server {}: {} resolves to no address", t.url, t.host));
            }
            for addr in addrs {
                if !out.iter().any(|r| r.addr == addr && r.target == target) {
                    out.push(Resolved { addr, target });
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_lines_list_addresses_by_name() {
        let p = Path::new("hosts");
        let h = Hosts::parse(p, "# replicas\n127.0.0.2 dap.test other  # first\n\n::1 DAP.test\n127.0.0.2 dap.test\n")
            .unwrap();
        let want: Vec<IpAddr> = vec!["127.0.0.2".parse().unwrap(), "::1".parse().unwrap()];
        assert_eq!(h.lookup("dap.TEST"), Some(want.as_slice()));
        assert_eq!(h.lookup("other").map(<[IpAddr]>::len), Some(1));
        assert_eq!(h.lookup("absent"), None);
    }

    #[test]
    fn bad_hosts_lines_name_the_file_and_line() {
        let p = Path::new("/x/hosts");
        let e = Hosts::parse(p, "127.0.0.1 a\nnot-an-ip b\n").unwrap_err();
        assert!(e.contains("/x/hosts: line 2") && e.contains("not-an-ip") && e.contains("not an IP"), "{e}");
        let e = Hosts::parse(p, "\n\n10.0.0.1   # no name\n").unwrap_err();
        assert!(e.contains("/x/hosts: line 3") && e.contains("names no host"), "{e}");
        let e = Hosts::read(Path::new("/nonexistent/hosts")).unwrap_err();
        assert!(e.contains("/nonexistent/hosts") && e.contains("cannot read"), "{e}");
    }

    #[test]
    fn urls_split_into_scheme_host_and_port() {
        let t = Target::parse("https://[::1]:7000").unwrap();
        assert_eq!((t.scheme.as_str(), t.host.as_str(), t.port), ("https", "::1", 7000));
        assert_eq!(t.ip, Some("::1".parse().unwrap()));
        let t = Target::parse("http://dap.test").unwrap();
        assert_eq!((t.host.as_str(), t.port, t.ip), ("dap.test", 80, None));
        assert!(Target::parse("ftp://x:1").unwrap_err().contains("http:// or https://"));
        assert!(Target::parse("not a url").unwrap_err().contains("--server not a url"));
    }

    #[tokio::test]
    async fn the_hosts_file_comes_before_dns_and_literals_need_neither() {
        let dir = std::env::temp_dir().join(format!("dap-resolve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let hosts = dir.join("hosts");
        std::fs::write(&hosts, "127.0.0.2 localhost\n127.0.0.3 localhost\n").unwrap();
        let urls = ["http://localhost:9".to_string(), "http://127.0.0.2:9".to_string(), "http://[::1]:9".to_string()];
        let r = Resolver::new(&urls, Some(hosts.clone())).unwrap();
        let got: Vec<String> = r.resolve().await.unwrap().iter().map(|a| format!("{}@{}", a.addr, a.target)).collect();
        assert_eq!(got, ["127.0.0.2:9@0", "127.0.0.3:9@0", "127.0.0.2:9@1", "[::1]:9@2"]);
        std::fs::write(&hosts, "127.0.0.4 localhost\n").unwrap();
        let got: Vec<SocketAddr> = r.resolve().await.unwrap().iter().map(|a| a.addr).collect();
        assert_eq!(got[0], "127.0.0.4:9".parse().unwrap(), "read afresh");
        let _ = std::fs::remove_dir_all(dir);
    }
}
