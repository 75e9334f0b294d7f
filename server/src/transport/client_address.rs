//! The client's own address behind a load balancer. The TCP peer of every request through
//! a proxy is the proxy, so per-address limits (failed-auth throttling) would count all
//! clients as one. From a peer in `trusted_proxies` the address comes from the
//! `X-Forwarded-For` header (HTTP header or gRPC metadata, the same on the wire), or when
//! there is none from `Forwarded` (RFC 7239); from any other peer those headers are
//! ignored, since a client can write anything in them.
//!
//! The chain is read from the right: each trusted hop vouches for the address it appended,
//! and the first address that is not a trusted proxy is the client. Addresses a client
//! put at the left of the chain are never reached.
use axum::http::HeaderMap;
use std::net::IpAddr;

/// An address block, `10.0.0.0/8` or `2001:db8::/32`; a bare address is a block of one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cidr {
    net: IpAddr,
    prefix: u8,
}

impl std::str::FromStr for Cidr {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (addr, prefix) = match s.trim().split_once('/') {
            Some((a, p)) => (a, Some(p)),
            None => (s.trim(), None),
        };
        let net: IpAddr = addr
            .parse()
            .map_err(|_| format!("{s:?} is not an address or address/prefix"))?;
        let max = if net.is_ipv4() { 32 } else { 128 };
        let prefix = match prefix {
            None => max,
            Some(p) => p
                .parse::<u8>()
                .ok()
                .filter(|p| *p <= max)
                .ok_or_else(|| format!("{s:?}: the prefix length must be 0..={max}"))?,
        };
        Ok(Cidr { net, prefix })
    }
}

impl Cidr {
    pub fn contains(&self, addr: IpAddr) -> bool {
        let bits = |a: IpAddr| -> (u128, u32) {
            match a.to_canonical() {
                IpAddr::V4(v4) => (u128::from(u32::from(v4)), 32),
                IpAddr::V6(v6) => (u128::from(v6), 128),
            }
        };
        let ((net, width), (a, a_width)) = (bits(self.net), bits(addr));
        if width != a_width {
            return false;
        }
        let shift = width - u32::from(self.prefix);
        shift >= width || net >> shift == a >> shift
    }
}

/// The proxies whose forwarding headers are believed (`trusted_proxies`).
#[derive(Debug, Clone, Default)]
pub struct TrustedProxies(Vec<Cidr>);

/// Entries of a forwarding chain read at most: a longer chain is cut at its right end
/// (the hops nearest to us), which is the part that is read anyway.
const MAX_HOPS: usize = 32;

impl TrustedProxies {
    pub fn new(blocks: Vec<Cidr>) -> Self {
        Self(blocks)
    }

    fn trusts(&self, addr: IpAddr) -> bool {
        self.0.iter().any(|c| c.contains(addr))
    }

    /// The client's address: `peer` itself, unless `peer` is a trusted proxy and the
    /// request carries a forwarding chain.
    pub fn client(&self, peer: IpAddr, headers: &HeaderMap) -> IpAddr {
        let peer = peer.to_canonical();
        if !self.trusts(peer) {
            return peer;
        }
        let chain: Vec<&str> = if headers.contains_key("x-forwarded-for") {
            comma_list(headers, "x-forwarded-for").collect()
        } else {
            comma_list(headers, "forwarded")
                .map(|element| forwarded_for(element).unwrap_or(""))
                .collect()
        };
        let mut client = peer;
        for entry in chain.iter().rev().take(MAX_HOPS) {
            if !self.trusts(client) {
                break;
            }
            // An entry that is no address ("unknown", garbage) ends the walk: the hop that
            // wrote it is the last address known.
            match parse_hop(entry) {
                Some(addr) => client = addr.to_canonical(),
                None => break,
            }
        }
        client
    }
}

/// The comma-separated items of every `name` header, in order.
fn comma_list<'h>(headers: &'h HeaderMap, name: &str) -> impl Iterator<Item = &'h str> {
    headers
        .get_all(name)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
}

/// The `for=` parameter of one `Forwarded` element (`for=192.0.2.1;proto=https`).
fn forwarded_for(element: &str) -> Option<&str> {
    element.split(';').find_map(|pair| {
        let (k, v) = pair.split_once('=')?;
        k.trim()
            .eq_ignore_ascii_case("for")
            .then(|| v.trim().trim_matches('"'))
    })
}

/// An address as proxies write it: `192.0.2.1`, `192.0.2.1:4711`, `2001:db8::1`,
/// `[2001:db8::1]:4711`.
fn parse_hop(entry: &str) -> Option<IpAddr> {
    let entry = entry.trim();
    if let Ok(addr) = entry.parse::<IpAddr>() {
        return Some(addr);
    }
    if let Ok(sock) = entry.parse::<std::net::SocketAddr>() {
        return Some(sock.ip());
    }
    entry
        .strip_prefix('[')
        .and_then(|e| e.strip_suffix(']'))
        .and_then(|e| e.parse().ok())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(*k, v.parse().unwrap());
        }
        h
    }

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn blocks_parse_and_contain() {
        let c: Cidr = "10.1.0.0/16".parse().unwrap();
        assert!(c.contains(ip("10.1.200.3")));
        assert!(!c.contains(ip("10.2.0.1")));
        assert!(c.contains(ip("::ffff:10.1.0.9")), "IPv4-mapped peers");
        let one: Cidr = "127.0.0.1".parse().unwrap();
        assert!(one.contains(ip("127.0.0.1")) && !one.contains(ip("127.0.0.2")));
        let all: Cidr = "0.0.0.0/0".parse().unwrap();
        assert!(all.contains(ip("192.0.2.1")) && !all.contains(ip("2001:db8::1")));
        let v6: Cidr = "2001:db8::/32".parse().unwrap();
        assert!(v6.contains(ip("2001:db8:1::5")) && !v6.contains(ip("2001:db9::1")));
        for bad in ["10.0.0.0/33", "nginx", "10.0.0.0/x", "::/129"] {
            assert!(bad.parse::<Cidr>().is_err(), "{bad}");
        }
    }

    #[test]
    fn the_client_is_the_rightmost_address_not_a_trusted_proxy() {
        let proxies = TrustedProxies::new(vec!["10.0.0.0/8".parse().unwrap()]);
        let lb = ip("10.0.0.2");
        // nginx appends the client it saw to what the client sent.
        let h = headers(&[("x-forwarded-for", "6.6.6.6, 192.0.2.7")]);
        assert_eq!(proxies.client(lb, &h), ip("192.0.2.7"));
        // Two trusted hops.
        let h = headers(&[("x-forwarded-for", "192.0.2.7, 10.0.0.9")]);
        assert_eq!(proxies.client(lb, &h), ip("192.0.2.7"));
        // Several header lines are one list.
        let h = headers(&[
            ("x-forwarded-for", "6.6.6.6"),
            ("x-forwarded-for", "192.0.2.7:5555"),
        ]);
        assert_eq!(proxies.client(lb, &h), ip("192.0.2.7"));
        // RFC 7239.
        let h = headers(&[(
            "forwarded",
            "for=6.6.6.6, for=\"[2001:db8::17]:4711\";proto=https",
        )]);
        assert_eq!(proxies.client(lb, &h), ip("2001:db8::17"));
        // No chain, or garbage in it: the proxy itself.
        assert_eq!(proxies.client(lb, &HeaderMap::new()), lb);
        let h = headers(&[("x-forwarded-for", "unknown")]);
        assert_eq!(proxies.client(lb, &h), lb);
        // From an untrusted peer the headers are never read.
        let h = headers(&[("x-forwarded-for", "192.0.2.7")]);
        assert_eq!(proxies.client(ip("203.0.113.5"), &h), ip("203.0.113.5"));
        assert_eq!(
            TrustedProxies::default().client(lb, &h),
            lb,
            "no trusted proxies"
        );
    }
}
