//! Link addresses: `serial:PATH:BAUD`, `tcp:HOST:PORT`, `udpin:ADDR:PORT`, `udpout:HOST:PORT`.

use std::fmt;

/// Lowest accepted serial baud rate.
pub const MIN_BAUD: u32 = 1_200;
/// Highest accepted serial baud rate (USB CDC links report up to a few Mbaud).
pub const MAX_BAUD: u32 = 12_000_000;

/// A typed flight-controller link address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// Serial port, e.g. `serial:/dev/ttyAMA0:921600`.
    Serial {
        /// Device path (`/dev/ttyAMA0`, `/dev/serial/by-id/...`, `COM3`).
        path: String,
        /// Baud rate in [`MIN_BAUD`, `MAX_BAUD`].
        baud: u32,
    },
    /// TCP client, e.g. `tcp:127.0.0.1:5760` (ArduPilot SITL SERIAL0). `tcpout:` is an alias.
    Tcp {
        /// Host name or IP address (IPv6 in brackets: `[::1]`).
        host: String,
        /// TCP port, 1..=65535.
        port: u16,
    },
    /// UDP server: bind locally and answer whoever sends, e.g. `udpin:0.0.0.0:14550`.
    UdpIn {
        /// Local bind address.
        bind: String,
        /// Local UDP port, 1..=65535.
        port: u16,
    },
    /// UDP client: send to a fixed peer, e.g. `udpout:192.168.1.10:14550`.
    UdpOut {
        /// Peer host name or IP address.
        host: String,
        /// Peer UDP port, 1..=65535.
        port: u16,
    },
}

/// Why a link address was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LinkUrlError {
    /// No `scheme:` prefix.
    #[error("link url {0:?}: missing scheme; expected serial:PATH:BAUD, tcp:HOST:PORT, udpin:ADDR:PORT or udpout:HOST:PORT")]
    MissingScheme(String),
    /// The scheme is not one of serial, tcp, tcpout, udpin, udpout.
    #[error("link url {url:?}: unknown scheme {scheme:?}; expected serial, tcp, udpin or udpout")]
    UnknownScheme {
        /// The whole address.
        url: String,
        /// The scheme found.
        scheme: String,
    },
    /// `HOST:PORT` / `PATH:BAUD` has no `:` separator.
    #[error("link url {url:?}: missing {what} (expected ...:{what})")]
    MissingField {
        /// The whole address.
        url: String,
        /// `port` or `baud`.
        what: &'static str,
    },
    /// Empty host, bind address or device path.
    #[error("link url {url:?}: empty {what}")]
    Empty {
        /// The whole address.
        url: String,
        /// `host`, `bind address` or `device path`.
        what: &'static str,
    },
    /// Port not a number in 1..=65535.
    #[error("link url {url:?}: port {port:?} is not a number in 1..=65535")]
    BadPort {
        /// The whole address.
        url: String,
        /// The port text.
        port: String,
    },
    /// Baud rate not a number in range.
    #[error("link url {url:?}: baud rate {baud:?} is not a number in {MIN_BAUD}..={MAX_BAUD}")]
    BadBaud {
        /// The whole address.
        url: String,
        /// The baud text.
        baud: String,
    },
}

impl LinkUrl {
    /// Parses `serial:PATH:BAUD`, `tcp:HOST:PORT` (alias `tcpout:`), `udpin:ADDR:PORT` or
    /// `udpout:HOST:PORT`. Surrounding whitespace is ignored.
    pub fn parse(url: &str) -> Result<Self, LinkUrlError> {
        let url = url.trim();
        let owned = || url.to_string();
        let (scheme, rest) = url
            .split_once(':')
            .ok_or_else(|| LinkUrlError::MissingScheme(owned()))?;
        // The last ':' separates the port/baud, so IPv6 hosts and paths may contain ':'.
        let split = |what: &'static str| {
            rest.rsplit_once(':')
                .ok_or(LinkUrlError::MissingField { url: owned(), what })
        };
        let host_port = |what: &'static str| -> Result<(String, u16), LinkUrlError> {
            let (host, port) = split("port")?;
            let host = host.trim();
            if host.is_empty() {
                return Err(LinkUrlError::Empty { url: owned(), what });
            }
            let p: u16 = port.trim().parse().map_err(|_| LinkUrlError::BadPort {
                url: owned(),
                port: port.to_string(),
            })?;
            if p == 0 {
                return Err(LinkUrlError::BadPort {
                    url: owned(),
                    port: port.to_string(),
                });
            }
            Ok((host.to_string(), p))
        };
        match scheme.to_ascii_lowercase().as_str() {
            "serial" => {
                let (path, baud) = split("baud")?;
                if path.trim().is_empty() {
                    return Err(LinkUrlError::Empty {
                        url: owned(),
                        what: "device path",
                    });
                }
                let b: u32 = baud.trim().parse().map_err(|_| LinkUrlError::BadBaud {
                    url: owned(),
                    baud: baud.to_string(),
                })?;
                if !(MIN_BAUD..=MAX_BAUD).contains(&b) {
                    return Err(LinkUrlError::BadBaud {
                        url: owned(),
                        baud: baud.to_string(),
                    });
                }
                Ok(LinkUrl::Serial {
                    path: path.trim().to_string(),
                    baud: b,
                })
            }
            "tcp" | "tcpout" => {
                let (host, port) = host_port("host")?;
                Ok(LinkUrl::Tcp { host, port })
            }
            "udpin" => {
                let (bind, port) = host_port("bind address")?;
                Ok(LinkUrl::UdpIn { bind, port })
            }
            "udpout" => {
                let (host, port) = host_port("host")?;
                Ok(LinkUrl::UdpOut { host, port })
            }
            _ => Err(LinkUrlError::UnknownScheme {
                url: owned(),
                scheme: scheme.to_string(),
            }),
        }
    }

    /// `host:port` (or `bind:port`) for socket transports; `None` for serial.
    pub fn socket_addr_string(&self) -> Option<String> {
        match self {
            LinkUrl::Serial { .. } => None,
            LinkUrl::Tcp { host, port } | LinkUrl::UdpOut { host, port } => {
                Some(format!("{host}:{port}"))
            }
            LinkUrl::UdpIn { bind, port } => Some(format!("{bind}:{port}")),
        }
    }

    /// The same address in the mavlink crate's `connect()` syntax
    /// (`serial:PATH:BAUD`, `tcpout:HOST:PORT`, `udpin:..`, `udpout:..`).
    pub fn mavlink_address(&self) -> String {
        match self {
            LinkUrl::Serial { path, baud } => format!("serial:{path}:{baud}"),
            LinkUrl::Tcp { host, port } => format!("tcpout:{host}:{port}"),
            LinkUrl::UdpIn { bind, port } => format!("udpin:{bind}:{port}"),
            LinkUrl::UdpOut { host, port } => format!("udpout:{host}:{port}"),
        }
    }

    /// True for TCP, the only transport with a connection that can drop and be re-established.
    pub fn is_tcp(&self) -> bool {
        matches!(self, LinkUrl::Tcp { .. })
    }
}

impl fmt::Display for LinkUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkUrl::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            LinkUrl::Tcp { host, port } => write!(f, "tcp:{host}:{port}"),
            LinkUrl::UdpIn { bind, port } => write!(f, "udpin:{bind}:{port}"),
            LinkUrl::UdpOut { host, port } => write!(f, "udpout:{host}:{port}"),
        }
    }
}

impl std::str::FromStr for LinkUrl {
    type Err = LinkUrlError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        LinkUrl::parse(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_all_forms() {
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyAMA0:921600").unwrap(),
            LinkUrl::Serial {
                path: "/dev/ttyAMA0".into(),
                baud: 921_600
            }
        );
        assert_eq!(
            LinkUrl::parse("tcp:127.0.0.1:5760").unwrap(),
            LinkUrl::Tcp {
                host: "127.0.0.1".into(),
                port: 5760
            }
        );
        assert_eq!(
            LinkUrl::parse("tcpout:localhost:5760").unwrap(),
            LinkUrl::Tcp {
                host: "localhost".into(),
                port: 5760
            }
        );
        assert_eq!(
            LinkUrl::parse(" udpin:0.0.0.0:14550 ").unwrap(),
            LinkUrl::UdpIn {
                bind: "0.0.0.0".into(),
                port: 14550
            }
        );
        assert_eq!(
            LinkUrl::parse("udpout:[::1]:14551").unwrap(),
            LinkUrl::UdpOut {
                host: "[::1]".into(),
                port: 14551
            }
        );
    }

    #[test]
    fn round_trips_and_mavlink_forms() {
        for s in [
            "serial:/dev/ttyAMA0:921600",
            "tcp:127.0.0.1:5760",
            "udpin:0.0.0.0:14550",
            "udpout:h:1",
        ] {
            let u = LinkUrl::parse(s).unwrap();
            assert_eq!(u.to_string(), s);
            assert_eq!(LinkUrl::parse(&u.to_string()).unwrap(), u);
        }
        assert_eq!(
            LinkUrl::parse("tcp:127.0.0.1:5760")
                .unwrap()
                .mavlink_address(),
            "tcpout:127.0.0.1:5760"
        );
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyAMA0:921600")
                .unwrap()
                .mavlink_address(),
            "serial:/dev/ttyAMA0:921600"
        );
        assert!(LinkUrl::parse("tcp:a:1").unwrap().is_tcp());
        assert_eq!(
            LinkUrl::parse("serial:/dev/x:9600")
                .unwrap()
                .socket_addr_string(),
            None
        );
    }

    #[test]
    fn rejects_bad_input_with_named_errors() {
        use LinkUrlError as E;
        assert!(matches!(
            LinkUrl::parse("127.0.0.1"),
            Err(E::MissingScheme(_))
        ));
        assert!(matches!(
            LinkUrl::parse("http://x:1"),
            Err(E::UnknownScheme { .. })
        ));
        assert!(matches!(
            LinkUrl::parse("tcp:127.0.0.1"),
            Err(E::MissingField { what: "port", .. })
        ));
        assert!(matches!(LinkUrl::parse("tcp::5760"), Err(E::Empty { .. })));
        assert!(matches!(LinkUrl::parse("tcp:h:0"), Err(E::BadPort { .. })));
        assert!(matches!(
            LinkUrl::parse("tcp:h:70000"),
            Err(E::BadPort { .. })
        ));
        assert!(matches!(
            LinkUrl::parse("udpout:h:x"),
            Err(E::BadPort { .. })
        ));
        assert!(matches!(
            LinkUrl::parse("serial:/dev/ttyS0"),
            Err(E::MissingField { what: "baud", .. })
        ));
        assert!(matches!(
            LinkUrl::parse("serial:/dev/ttyS0:fast"),
            Err(E::BadBaud { .. })
        ));
        assert!(matches!(
            LinkUrl::parse("serial:/dev/ttyS0:300"),
            Err(E::BadBaud { .. })
        ));
        assert!(matches!(
            LinkUrl::parse("serial::115200"),
            Err(E::Empty { .. })
        ));
        // Messages name the offending part.
        let msg = LinkUrl::parse("serial:/dev/ttyS0:fast")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("fast") && msg.contains("baud"), "{msg}");
    }
}
