//! Byte transports for MAVLink addresses in the mavlink crate's syntax:
//! `udpin:HOST:PORT` (listen; reply to the last sender), `udpout:HOST:PORT` (send to a
//! listener), `tcpout:HOST:PORT`, `tcpin:HOST:PORT` (accept one client) and
//! `serial:DEVICE:BAUD`.
//!
//! One extension of ours: `udpin:HOST:PORT,REMOTE_HOST:REMOTE_PORT` listens on the first
//! address and, until a peer has spoken, sends to the second. That is how PX4 SITL's links
//! are set up (`mavlink start -u 14580 -o 14540`: bound to 14580, talking to 14540 where
//! MAVSDK listens), so a client that only listens still hears the vehicle.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::Duration;

/// A datagram or stream link. `recv` returns 0 when nothing arrived within the timeout.
pub trait Transport: Send {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()>;
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize>;
    /// True for stream transports, whose reads may split frames.
    fn is_stream(&self) -> bool;
    fn describe(&self) -> String;
    /// The file descriptor to wait on, for waiting on several links at once ([`wait_any`]).
    fn poll_fd(&self) -> Option<std::os::fd::RawFd> {
        None
    }
    /// The local port of a UDP link that listens (`udpin:HOST:0` picks one).
    fn local_port(&self) -> Option<u16> {
        None
    }
    /// Only frames from these MAVLink system ids may make a sender the link's peer
    /// (`udpin`; the other transports have one peer by construction).
    fn allow_peers(&mut self, _system_ids: &[u8]) {}
}

/// Wait until one of `fds` is readable or `timeout` passes; true when one is. An empty list
/// sleeps for the timeout.
pub fn wait_any(fds: &[std::os::fd::RawFd], timeout: Duration) -> io::Result<bool> {
    let mut polls: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    ppoll(&mut polls, timeout)
}

fn resolve(host_port: &str) -> io::Result<SocketAddr> {
    host_port.to_socket_addrs()?.next().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("`{host_port}` resolves to no address"),
        )
    })
}

/// Wait until `socket` is readable or `timeout` passes. `ppoll` takes a nanosecond timeout
/// on a high-resolution timer; SO_RCVTIMEO would round short waits up to a whole scheduler
/// tick (4 ms at HZ=250), which made every zero-timeout poll cost milliseconds.
fn wait_readable(socket: &UdpSocket, timeout: Duration) -> io::Result<bool> {
    use std::os::fd::AsRawFd;
    let mut fd = [libc::pollfd {
        fd: socket.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    }];
    ppoll(&mut fd, timeout)
}

fn ppoll(fds: &mut [libc::pollfd], timeout: Duration) -> io::Result<bool> {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: a valid array of pollfds of the given length, a valid timespec, no signal mask.
    let r = unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
    if r < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        };
    }
    Ok(r > 0)
}

fn would_block(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

pub struct UdpIn {
    socket: UdpSocket,
    peer: Option<SocketAddr>,
    /// Where to send before any peer has spoken (PX4 SITL's `-o` port), if anywhere.
    default_remote: Option<SocketAddr>,
    local: String,
    /// System ids that may become the peer (empty: any).
    allowed: Vec<u8>,
}

impl UdpIn {
    /// A datagram whose first frame is a valid MAVLink frame from an allowed system.
    fn may_become_peer(&self, datagram: &[u8]) -> bool {
        crate::wire::first_frame_system(datagram)
            .is_some_and(|sys| self.allowed.is_empty() || self.allowed.contains(&sys))
    }
}

impl Transport for UdpIn {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        match self.peer.or(self.default_remote) {
            Some(peer) => self.socket.send_to(bytes, peer).map(|_| ()),
            None => Err(io::Error::new(
                io::ErrorKind::NotConnected,
                "no peer has sent anything yet",
            )),
        }
    }

    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        if !wait_readable(&self.socket, timeout)? {
            return Ok(0);
        }
        match self.socket.recv_from(buf) {
            Ok((n, from)) => {
                if self.peer != Some(from) && self.may_become_peer(&buf[..n]) {
                    self.peer = Some(from);
                }
                Ok(n)
            }
            Err(e) if would_block(&e) => Ok(0),
            // A previous send to a vanished peer reports here on Linux: not fatal.
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn is_stream(&self) -> bool {
        false
    }

    fn describe(&self) -> String {
        match self.default_remote {
            Some(r) => format!("udpin:{},{r}", self.local),
            None => format!("udpin:{}", self.local),
        }
    }

    fn poll_fd(&self) -> Option<std::os::fd::RawFd> {
        use std::os::fd::AsRawFd;
        Some(self.socket.as_raw_fd())
    }

    fn local_port(&self) -> Option<u16> {
        self.socket.local_addr().ok().map(|a| a.port())
    }

    fn allow_peers(&mut self, system_ids: &[u8]) {
        self.allowed = system_ids.to_vec();
    }
}

pub struct UdpOut {
    socket: UdpSocket,
    remote: SocketAddr,
}

impl Transport for UdpOut {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.socket.send_to(bytes, self.remote).map(|_| ())
    }

    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        if !wait_readable(&self.socket, timeout)? {
            return Ok(0);
        }
        match self.socket.recv_from(buf) {
            Ok((n, _)) => Ok(n),
            Err(e) if would_block(&e) || e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn is_stream(&self) -> bool {
        false
    }

    fn describe(&self) -> String {
        format!("udpout:{}", self.remote)
    }

    fn poll_fd(&self) -> Option<std::os::fd::RawFd> {
        use std::os::fd::AsRawFd;
        Some(self.socket.as_raw_fd())
    }
}

pub struct Stream<S: Read + Write + Send> {
    inner: S,
    name: String,
    fd: Option<std::os::fd::RawFd>,
    set_timeout: fn(&mut S, Duration) -> io::Result<()>,
}

impl<S: Read + Write + Send> Transport for Stream<S> {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.inner.write_all(bytes)
    }

    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        (self.set_timeout)(&mut self.inner, timeout.max(Duration::from_micros(1)))?;
        match self.inner.read(buf) {
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the peer closed the connection",
            )),
            Ok(n) => Ok(n),
            Err(e) if would_block(&e) => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn is_stream(&self) -> bool {
        true
    }

    fn describe(&self) -> String {
        self.name.clone()
    }

    fn poll_fd(&self) -> Option<std::os::fd::RawFd> {
        self.fd
    }
}

/// Open a transport from an address such as `udpin:0.0.0.0:14540`.
pub fn open(address: &str) -> io::Result<Box<dyn Transport>> {
    use std::os::fd::AsRawFd;
    let invalid = |m: String| io::Error::new(io::ErrorKind::InvalidInput, m);
    let (scheme, rest) = address.split_once(':').ok_or_else(|| {
        invalid(format!(
            "`{address}` is not a MAVLink address (e.g. udpin:0.0.0.0:14540)"
        ))
    })?;
    match scheme {
        "udpin" => {
            let (local, remote) = match rest.split_once(',') {
                Some((local, remote)) => (local, Some(resolve(remote)?)),
                None => (rest, None),
            };
            let socket = UdpSocket::bind(resolve(local)?)?;
            socket.set_nonblocking(true)?;
            Ok(Box::new(UdpIn {
                local: socket
                    .local_addr()
                    .map(|a| a.to_string())
                    .unwrap_or_else(|_| local.into()),
                socket,
                peer: None,
                default_remote: remote,
                allowed: Vec::new(),
            }))
        }
        "udpout" => {
            let remote = resolve(rest)?;
            let bind: SocketAddr = if remote.is_ipv4() {
                "0.0.0.0:0".parse()
            } else {
                "[::]:0".parse()
            }
            .map_err(|e| invalid(format!("{e}")))?;
            let socket = UdpSocket::bind(bind)?;
            socket.set_nonblocking(true)?;
            Ok(Box::new(UdpOut { socket, remote }))
        }
        "tcpout" => {
            let stream = TcpStream::connect_timeout(&resolve(rest)?, Duration::from_secs(5))?;
            stream.set_nodelay(true)?;
            Ok(Box::new(Stream {
                fd: Some(stream.as_raw_fd()),
                inner: stream,
                name: address.into(),
                set_timeout: |s, t| s.set_read_timeout(Some(t)),
            }))
        }
        "tcpin" => {
            let listener = TcpListener::bind(resolve(rest)?)?;
            let (stream, _) = listener.accept()?;
            stream.set_nodelay(true)?;
            Ok(Box::new(Stream {
                fd: Some(stream.as_raw_fd()),
                inner: stream,
                name: address.into(),
                set_timeout: |s, t| s.set_read_timeout(Some(t)),
            }))
        }
        "serial" => {
            let (device, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| invalid(format!("`{address}` needs serial:DEVICE:BAUD")))?;
            let baud: u32 = baud
                .parse()
                .map_err(|_| invalid(format!("`{baud}` is not a baud rate")))?;
            use serialport::SerialPort;
            let port = serialport::new(device, baud)
                .timeout(Duration::from_millis(10))
                .open_native()
                .map_err(io::Error::other)?;
            Ok(Box::new(Stream {
                fd: Some(port.as_raw_fd()),
                inner: port,
                name: address.into(),
                set_timeout: |p, t| p.set_timeout(t).map_err(io::Error::other),
            }))
        }
        other => Err(invalid(format!(
            "unsupported transport `{other}` (udpin, udpout, tcpin, tcpout, serial)"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn heartbeat(system_id: u8) -> Vec<u8> {
        let mut out = Vec::new();
        crate::wire::encode(
            mavlink::MavHeader {
                system_id: system_id.into(),
                component_id: 190,
                sequence: 0,
            },
            &mavlink::dialects::common::MavMessage::HEARTBEAT(Default::default()),
            &mut out,
        );
        out
    }

    fn listener() -> (UdpSocket, SocketAddr) {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let a = s.local_addr().unwrap();
        (s, a)
    }

    #[test]
    fn udpin_with_a_default_remote_sends_there_until_a_peer_speaks() {
        let (px4_client, client_addr) = listener();
        let mut link = open(&format!("udpin:127.0.0.1:0,{client_addr}")).unwrap();
        link.send(b"hello").unwrap();
        let mut buf = [0u8; 16];
        let (n, from) = px4_client.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"hello");
        // A peer that speaks is answered from then on.
        let (peer, _) = listener();
        let hb = heartbeat(255);
        peer.send_to(&hb, from).unwrap();
        assert!(wait_any(&[link.poll_fd().unwrap()], Duration::from_secs(2)).unwrap());
        let mut buf = [0u8; 64];
        assert_eq!(
            link.recv(&mut buf, Duration::from_millis(100)).unwrap(),
            hb.len()
        );
        link.send(b"reply").unwrap();
        let (n, _) = peer.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"reply");
        assert!(link.describe().ends_with(&client_addr.to_string()));
    }

    #[test]
    fn a_stray_datagram_or_a_foreign_system_does_not_take_the_peer_over() {
        let mut link = open("udpin:127.0.0.1:0").unwrap();
        link.allow_peers(&[255]);
        let at: SocketAddr = format!("127.0.0.1:{}", link.local_port().unwrap())
            .parse()
            .unwrap();
        let (peer, _) = listener();
        let (intruder, _) = listener();
        let mut buf = [0u8; 64];
        let mut deliver = |from: &UdpSocket, bytes: &[u8], link: &mut Box<dyn Transport>| {
            from.send_to(bytes, at).unwrap();
            assert!(wait_any(&[link.poll_fd().unwrap()], Duration::from_secs(2)).unwrap());
            link.recv(&mut buf, Duration::from_millis(100)).unwrap()
        };
        // Garbage before any peer binds nothing.
        deliver(&intruder, b"\x00", &mut link);
        assert_eq!(
            link.send(b"r").unwrap_err().kind(),
            io::ErrorKind::NotConnected
        );
        deliver(&peer, &heartbeat(255), &mut link);
        // One byte, a corrupt frame, a valid frame from system 7: the peer keeps the link.
        let mut corrupt = heartbeat(255);
        let last = corrupt.len() - 1;
        corrupt[last] ^= 0xFF;
        for stray in [&b"\xFD"[..], &corrupt, &heartbeat(7)] {
            deliver(&intruder, stray, &mut link);
            link.send(b"reply").unwrap();
            let mut got = [0u8; 16];
            let (n, _) = peer.recv_from(&mut got).unwrap();
            assert_eq!(&got[..n], b"reply");
        }
        // The allowed system from a new port (a restarted ground station) is the peer then.
        deliver(&intruder, &heartbeat(255), &mut link);
        link.send(b"moved").unwrap();
        let mut got = [0u8; 16];
        intruder
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        let (n, _) = intruder.recv_from(&mut got).unwrap();
        assert_eq!(&got[..n], b"moved");
    }

    #[test]
    fn plain_udpin_has_nobody_to_send_to_before_a_peer() {
        let mut link = open("udpin:127.0.0.1:0").unwrap();
        assert_eq!(
            link.send(b"x").unwrap_err().kind(),
            io::ErrorKind::NotConnected
        );
        assert!(!wait_any(&[link.poll_fd().unwrap()], Duration::from_millis(5)).unwrap());
    }
}
