//! Byte transports for MAVLink addresses in the mavlink crate's syntax:
//! `udpin:HOST:PORT` (listen; reply to the last sender), `udpout:HOST:PORT` (send to a
//! listener), `tcpout:HOST:PORT`, `tcpin:HOST:PORT` (accept one client) and
//! `serial:DEVICE:BAUD`.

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
    let mut fd = libc::pollfd {
        fd: socket.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    let r = unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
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
    local: String,
}

impl Transport for UdpIn {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        match self.peer {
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
                self.peer = Some(from);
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
        format!("udpin:{}", self.local)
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
}

pub struct Stream<S: Read + Write + Send> {
    inner: S,
    name: String,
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
}

/// Open a transport from an address such as `udpin:0.0.0.0:14540`.
pub fn open(address: &str) -> io::Result<Box<dyn Transport>> {
    let invalid = |m: String| io::Error::new(io::ErrorKind::InvalidInput, m);
    let (scheme, rest) = address.split_once(':').ok_or_else(|| {
        invalid(format!(
            "`{address}` is not a MAVLink address (e.g. udpin:0.0.0.0:14540)"
        ))
    })?;
    match scheme {
        "udpin" => {
            let socket = UdpSocket::bind(resolve(rest)?)?;
            socket.set_nonblocking(true)?;
            Ok(Box::new(UdpIn {
                local: socket
                    .local_addr()
                    .map(|a| a.to_string())
                    .unwrap_or_else(|_| rest.into()),
                socket,
                peer: None,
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
            let port = serialport::new(device, baud)
                .timeout(Duration::from_millis(10))
                .open()
                .map_err(io::Error::other)?;
            Ok(Box::new(Stream {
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
