//! Links: the transports telemetry arrives on and alerts leave by. This is the I/O shell
//! around [`crate::ingest::Pipeline`]; it owns the sockets and the serial port and nothing
//! else: bytes in go to the pipeline, frames out go to the autopilot and every peer.
//!
//! | endpoint | meaning |
//! |---|---|
//! | `udpin:HOST:PORT` | listen on HOST:PORT; reply to every address heard from (at most 16) |
//! | `udpout:HOST:PORT` | send to HOST:PORT from an ephemeral port (MAVProxy `--out udpin:...`, a router); receive its replies |
//! | `tcpout:HOST:PORT` | connect to HOST:PORT (SITL's 5760, mavlink-router's TCP server), reconnecting every second |
//! | `tcpin:HOST:PORT` | listen for one TCP client at a time (a newer client replaces the older) |
//! | `serial:DEVICE:BAUD` | a serial port, e.g. `serial:/dev/ttyAMA0:921600` |
//!
//! UDP carries whole datagrams (one or several frames each); TCP and serial carry a byte
//! stream, so an incomplete frame at the end of a read is kept for the next one.

use std::fmt;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::ingest::{Continuity, FrameSink};
use crate::telemetry::Sample;

/// How long a read waits before it returns to check for shutdown.
pub const POLL: Duration = Duration::from_millis(20);
/// Peers a UDP listener replies to at most.
pub const MAX_PEERS: usize = 16;

/// Where telemetry comes from (and alerts go to).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Listen for datagrams.
    UdpIn(SocketAddr),
    /// Send datagrams to a fixed address from an ephemeral port.
    UdpOut(SocketAddr),
    /// Connect to a TCP server.
    TcpOut(SocketAddr),
    /// Accept one TCP client at a time.
    TcpIn(SocketAddr),
    /// A serial port.
    Serial {
        /// Device path.
        device: String,
        /// Baud rate.
        baud: u32,
    },
}

impl FromStr for Endpoint {
    type Err = String;

    fn from_str(s: &str) -> Result<Endpoint, String> {
        let addr = |a: &str| {
            a.parse::<SocketAddr>()
                .map_err(|e| format!("`{s}`: `{a}` is not HOST:PORT with a numeric address ({e})"))
        };
        let (kind, rest) = s.split_once(':').ok_or_else(|| {
            format!(
                "`{s}`: expected udpin:, udpout:, tcpout:, tcpin:HOST:PORT or serial:DEVICE:BAUD"
            )
        })?;
        match kind {
            "udpin" | "udp" => Ok(Endpoint::UdpIn(addr(rest)?)),
            "udpout" => Ok(Endpoint::UdpOut(addr(rest)?)),
            "tcpout" | "tcp" => Ok(Endpoint::TcpOut(addr(rest)?)),
            "tcpin" => Ok(Endpoint::TcpIn(addr(rest)?)),
            "serial" => {
                let (device, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| format!("`{s}`: expected serial:DEVICE:BAUD"))?;
                let baud: u32 = baud.parse().ok().filter(|b| *b > 0).ok_or_else(|| {
                    format!("`{s}`: baud rate `{baud}` is not a positive integer")
                })?;
                if device.is_empty() {
                    return Err(format!("`{s}`: no serial device"));
                }
                Ok(Endpoint::Serial {
                    device: device.into(),
                    baud,
                })
            }
            other => Err(format!(
                "`{s}`: unknown transport `{other}` (udpin, udpout, tcpout, tcpin or serial)"
            )),
        }
    }
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Endpoint::UdpIn(a) => write!(f, "udpin:{a}"),
            Endpoint::UdpOut(a) => write!(f, "udpout:{a}"),
            Endpoint::TcpOut(a) => write!(f, "tcpout:{a}"),
            Endpoint::TcpIn(a) => write!(f, "tcpin:{a}"),
            Endpoint::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

impl Endpoint {
    /// Whether the endpoint can receive from beyond this computer (a non-loopback address).
    pub fn is_exposed(&self) -> bool {
        match self {
            Endpoint::UdpIn(a) | Endpoint::TcpIn(a) => !a.ip().is_loopback(),
            Endpoint::UdpOut(a) | Endpoint::TcpOut(a) => !a.ip().is_loopback(),
            Endpoint::Serial { .. } => false,
        }
    }
}

/// Why a link could not be opened.
#[derive(Debug, thiserror::Error)]
#[error("cannot open {endpoint}: {source}")]
pub struct LinkError {
    /// The endpoint.
    pub endpoint: String,
    /// The error.
    pub source: std::io::Error,
}

/// The receiving half of a link.
#[derive(Debug)]
pub struct LinkRx {
    kind: RxKind,
    tx: LinkTx,
    buf: Box<[u8]>,
    /// Bytes of an incomplete frame kept from the last stream read.
    pending: usize,
    /// Read errors other than timeouts (logged once a minute).
    pub read_errors: u64,
    /// Connections made (TCP) or peers first heard from (UDP).
    pub connections: u64,
    last_error_log: Option<Instant>,
}

enum RxKind {
    Udp(UdpSocket),
    TcpOut {
        to: SocketAddr,
        stream: Option<TcpStream>,
        next_try: Instant,
    },
    TcpIn {
        listener: TcpListener,
        stream: Option<TcpStream>,
    },
    Serial(Box<dyn serialport::SerialPort>),
}

impl fmt::Debug for RxKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RxKind::Udp(_) => "Udp",
            RxKind::TcpOut { .. } => "TcpOut",
            RxKind::TcpIn { .. } => "TcpIn",
            RxKind::Serial(_) => "Serial",
        })
    }
}

/// The sending half of a link: cheap to clone, shared with the alert thread.
#[derive(Debug, Clone)]
pub struct LinkTx(Arc<TxKind>);

enum TxKind {
    Udp {
        socket: UdpSocket,
        peers: Mutex<Vec<SocketAddr>>,
    },
    Stream(Mutex<Option<Box<dyn Write + Send>>>),
}

impl fmt::Debug for TxKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TxKind::Udp { peers, .. } => f.debug_struct("Udp").field("peers", peers).finish(),
            TxKind::Stream(_) => f.write_str("Stream"),
        }
    }
}

impl LinkTx {
    /// Send one frame to the autopilot and every peer; returns how many received it.
    pub fn send(&self, frame: &[u8]) -> usize {
        match &*self.0 {
            TxKind::Udp { socket, peers } => {
                let to = peers.lock().map(|p| p.clone()).unwrap_or_default();
                to.iter()
                    .filter(|a| socket.send_to(frame, **a).is_ok())
                    .count()
            }
            TxKind::Stream(w) => {
                let Ok(mut w) = w.lock() else { return 0 };
                match w
                    .as_mut()
                    .map(|s| s.write_all(frame).and_then(|()| s.flush()))
                {
                    Some(Ok(())) => 1,
                    Some(Err(_)) => {
                        // The reader notices the broken connection and replaces it.
                        *w = None;
                        0
                    }
                    None => 0,
                }
            }
        }
    }

    /// Addresses a UDP link replies to.
    pub fn peers(&self) -> Vec<SocketAddr> {
        match &*self.0 {
            TxKind::Udp { peers, .. } => peers.lock().map(|p| p.clone()).unwrap_or_default(),
            TxKind::Stream(_) => Vec::new(),
        }
    }

    fn set_stream(&self, s: Option<Box<dyn Write + Send>>) {
        if let TxKind::Stream(w) = &*self.0
            && let Ok(mut w) = w.lock()
        {
            *w = s;
        }
    }
}

fn io_err(e: &Endpoint) -> impl Fn(std::io::Error) -> LinkError + '_ {
    move |source| LinkError {
        endpoint: e.to_string(),
        source,
    }
}

/// Open a link. Returns its halves and the local address (for UDP and TCP listeners, the
/// bound address; otherwise the unspecified address).
///
/// # Errors
/// [`LinkError`] when the socket cannot be bound or the serial port opened. A TCP server that
/// is not up yet is not an error: the link keeps trying.
pub fn open(endpoint: &Endpoint) -> Result<(LinkRx, LinkTx, SocketAddr), LinkError> {
    let err = io_err(endpoint);
    let unspecified: SocketAddr = ([0, 0, 0, 0], 0).into();
    let stream_tx = || LinkTx(Arc::new(TxKind::Stream(Mutex::new(None))));
    let (kind, tx, local) = match endpoint {
        Endpoint::UdpIn(addr) | Endpoint::UdpOut(addr) => {
            let out = matches!(endpoint, Endpoint::UdpOut(_));
            let bind: SocketAddr = if !out {
                *addr
            } else if addr.ip().is_loopback() {
                (addr.ip(), 0).into()
            } else {
                unspecified
            };
            let socket = udp_socket(bind).map_err(&err)?;
            socket.set_read_timeout(Some(POLL)).map_err(&err)?;
            let local = socket.local_addr().map_err(&err)?;
            let peers = if out { vec![*addr] } else { Vec::new() };
            let tx = LinkTx(Arc::new(TxKind::Udp {
                socket: socket.try_clone().map_err(&err)?,
                peers: Mutex::new(peers),
            }));
            (RxKind::Udp(socket), tx, local)
        }
        Endpoint::TcpOut(to) => (
            RxKind::TcpOut {
                to: *to,
                stream: None,
                next_try: Instant::now(),
            },
            stream_tx(),
            unspecified,
        ),
        Endpoint::TcpIn(addr) => {
            let listener = TcpListener::bind(addr).map_err(&err)?;
            listener.set_nonblocking(true).map_err(&err)?;
            let local = listener.local_addr().map_err(&err)?;
            (
                RxKind::TcpIn {
                    listener,
                    stream: None,
                },
                stream_tx(),
                local,
            )
        }
        Endpoint::Serial { device, baud } => {
            let port = serialport::new(device, *baud)
                .timeout(POLL)
                .open()
                .map_err(|e| err(std::io::Error::other(e.to_string())))?;
            let w = port
                .try_clone()
                .map_err(|e| err(std::io::Error::other(e.to_string())))?;
            let tx = stream_tx();
            tx.set_stream(Some(Box::new(w)));
            (RxKind::Serial(port), tx, unspecified)
        }
    };
    let rx = LinkRx {
        kind,
        tx: tx.clone(),
        buf: vec![0u8; 4096].into_boxed_slice(),
        pending: 0,
        read_errors: 0,
        connections: 0,
        last_error_log: None,
    };
    Ok((rx, tx, local))
}

/// Receive buffer asked for on UDP links, bytes: bursts (a replay faster than real time, a
/// router flushing its queue) wait in the kernel instead of being dropped there. The kernel
/// caps it at `net.core.rmem_max`.
pub const UDP_RECV_BUFFER: usize = 4 << 20;

fn udp_socket(bind: SocketAddr) -> std::io::Result<UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(bind), Type::DGRAM, Some(Protocol::UDP))?;
    if let Err(e) = s.set_recv_buffer_size(UDP_RECV_BUFFER) {
        tracing::warn!(error = %e, "Cannot enlarge the UDP receive buffer");
    }
    s.bind(&bind.into())?;
    Ok(s.into())
}

fn prepare(s: &TcpStream) -> std::io::Result<Box<dyn Write + Send>> {
    s.set_read_timeout(Some(POLL))?;
    s.set_write_timeout(Some(Duration::from_millis(100)))?;
    s.set_nodelay(true)?;
    Ok(Box::new(s.try_clone()?))
}

impl LinkRx {
    /// Wait up to [`POLL`] for bytes and run them through `pipeline`: accepted frames go to
    /// `on_frame` (recording), grid samples to `emit`. Connection loss is handled here
    /// (reconnect, accept); it never returns an error.
    pub fn poll(
        &mut self,
        pipeline: &mut impl FrameSink,
        on_frame: impl FnMut(&[u8]),
        emit: impl FnMut(f64, &Sample, Continuity),
    ) {
        match &mut self.kind {
            RxKind::Udp(socket) => match socket.recv_from(&mut self.buf) {
                Ok((n, from)) => {
                    if let TxKind::Udp { peers, .. } = &*self.tx.0
                        && let Ok(mut p) = peers.lock()
                        && !p.contains(&from)
                        && p.len() < MAX_PEERS
                    {
                        p.push(from);
                        self.connections += 1;
                        tracing::info!(%from, "New telemetry peer");
                    }
                    pipeline.datagram(&self.buf[..n], on_frame, emit);
                }
                Err(e) if is_timeout(&e) => {}
                Err(e) => note_error(&mut self.read_errors, &mut self.last_error_log, &e),
            },
            RxKind::TcpOut {
                to,
                stream,
                next_try,
            } => {
                if stream.is_none() {
                    if Instant::now() < *next_try {
                        std::thread::sleep(POLL);
                        return;
                    }
                    *next_try = Instant::now() + Duration::from_secs(1);
                    match TcpStream::connect_timeout(to, Duration::from_millis(200))
                        .and_then(|s| prepare(&s).map(|w| (s, w)))
                    {
                        Ok((s, w)) => {
                            tracing::info!(to = %to, "Connected to the autopilot");
                            self.tx.set_stream(Some(w));
                            self.connections += 1;
                            self.pending = 0;
                            *stream = Some(s);
                        }
                        Err(e) => {
                            note_error(&mut self.read_errors, &mut self.last_error_log, &e);
                            return;
                        }
                    }
                }
                if let Some(s) = stream {
                    read_stream(
                        s,
                        &mut self.buf,
                        &mut self.pending,
                        pipeline,
                        on_frame,
                        emit,
                    )
                    .unwrap_or_else(|e| {
                        tracing::warn!(error = %e, "TCP link lost; reconnecting");
                        *stream = None;
                        self.tx.set_stream(None);
                    });
                }
            }
            RxKind::TcpIn { listener, stream } => {
                match listener.accept() {
                    Ok((s, from)) => match prepare(&s) {
                        Ok(w) => {
                            tracing::info!(%from, "TCP client connected");
                            self.tx.set_stream(Some(w));
                            self.connections += 1;
                            self.pending = 0;
                            *stream = Some(s);
                        }
                        Err(e) => note_error(&mut self.read_errors, &mut self.last_error_log, &e),
                    },
                    Err(e) if is_timeout(&e) => {}
                    Err(e) => note_error(&mut self.read_errors, &mut self.last_error_log, &e),
                }
                match stream {
                    Some(s) => read_stream(
                        s,
                        &mut self.buf,
                        &mut self.pending,
                        pipeline,
                        on_frame,
                        emit,
                    )
                    .unwrap_or_else(|e| {
                        tracing::info!(error = %e, "TCP client gone");
                        *stream = None;
                        self.tx.set_stream(None);
                    }),
                    None => std::thread::sleep(POLL),
                }
            }
            RxKind::Serial(port) => {
                let pending = self.pending;
                match port.read(&mut self.buf[pending..]) {
                    Ok(0) => std::thread::sleep(POLL),
                    Ok(n) => consume(
                        &mut self.buf,
                        &mut self.pending,
                        n,
                        pipeline,
                        on_frame,
                        emit,
                    ),
                    Err(e) if is_timeout(&e) => {}
                    Err(e) => note_error(&mut self.read_errors, &mut self.last_error_log, &e),
                }
            }
        }
    }
}

/// Count a read error, log it at most once a minute, and back off a little.
fn note_error(errors: &mut u64, last_log: &mut Option<Instant>, e: &std::io::Error) {
    *errors += 1;
    if last_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(60)) {
        *last_log = Some(Instant::now());
        tracing::warn!(error = %e, errors = *errors, "Telemetry link read failed");
    }
    std::thread::sleep(Duration::from_millis(10));
}

fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

/// Read from a TCP stream; an error or end of stream means the connection is gone.
fn read_stream(
    s: &mut TcpStream,
    buf: &mut [u8],
    pending: &mut usize,
    pipeline: &mut impl FrameSink,
    on_frame: impl FnMut(&[u8]),
    emit: impl FnMut(f64, &Sample, Continuity),
) -> std::io::Result<()> {
    match s.read(&mut buf[*pending..]) {
        Ok(0) => Err(std::io::ErrorKind::UnexpectedEof.into()),
        Ok(n) => {
            consume(buf, pending, n, pipeline, on_frame, emit);
            Ok(())
        }
        Err(e) if is_timeout(&e) => Ok(()),
        Err(e) => Err(e),
    }
}

/// Run `n` new bytes (after the `pending` kept ones) through the pipeline and keep the
/// incomplete tail at the front of `buf`.
fn consume(
    buf: &mut [u8],
    pending: &mut usize,
    n: usize,
    pipeline: &mut impl FrameSink,
    on_frame: impl FnMut(&[u8]),
    emit: impl FnMut(f64, &Sample, Continuity),
) {
    let end = *pending + n;
    let used = pipeline.stream(&buf[..end], on_frame, emit);
    let rest = end - used;
    buf.copy_within(used..end, 0);
    // A frame is at most 280 bytes, so a tail longer than that cannot be kept: skip it.
    *pending = if rest > 512 { 0 } else { rest };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_parse_and_print_back() {
        for s in [
            "udpin:127.0.0.1:14550",
            "udpout:10.0.0.2:14550",
            "tcpout:127.0.0.1:5760",
            "tcpin:0.0.0.0:5760",
            "serial:/dev/ttyAMA0:921600",
        ] {
            let e: Endpoint = s.parse().unwrap();
            assert_eq!(e.to_string(), s);
        }
        assert!(
            "udpin:127.0.0.1:14550"
                .parse::<Endpoint>()
                .is_ok_and(|e| !e.is_exposed())
        );
        assert!("tcpin:0.0.0.0:1".parse::<Endpoint>().unwrap().is_exposed());
        for bad in [
            "udpin:localhost",
            "quic:1.2.3.4:5",
            "serial:/dev/ttyS0",
            "serial:/dev/ttyS0:fast",
            "127.0.0.1:14550",
        ] {
            let e = bad.parse::<Endpoint>().unwrap_err();
            assert!(e.contains(bad), "{e}");
        }
    }
}
