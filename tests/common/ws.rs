//! A small WebSocket client (RFC 6455) for the monitor's `/ws`, as a browser speaks it: the
//! upgrade request, then text frames read unmasked and written masked. Tests and benches
//! share it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

pub struct Ws {
    r: BufReader<TcpStream>,
    w: TcpStream,
}

/// What an upgrade request got: the socket, or the HTTP status it was answered with.
pub fn connect(to: SocketAddr, path: &str) -> Result<Ws, u16> {
    upgrade(
        TcpStream::connect(to).expect("the monitor accepts connections"),
        to,
        path,
    )
}

/// The same, on a socket whose receive buffer is only `bytes` (a page on a slow link, or one
/// that stops reading: the server's writes fill it after a few frames).
pub fn connect_small(to: SocketAddr, path: &str, bytes: usize) -> Result<Ws, u16> {
    let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
    s.set_recv_buffer_size(bytes).unwrap();
    s.connect(&to.into())
        .expect("the monitor accepts connections");
    upgrade(s.into(), to, path)
}

fn upgrade(s: TcpStream, to: SocketAddr, path: &str) -> Result<Ws, u16> {
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut w = s.try_clone().unwrap();
    write!(
        w,
        "GET {path} HTTP/1.1\r\nHost: {to}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    let code: u16 = line
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    loop {
        line.clear();
        r.read_line(&mut line).unwrap();
        if line == "\r\n" || line.is_empty() {
            break;
        }
    }
    if code != 101 {
        return Err(code);
    }
    Ok(Ws { r, w })
}

impl Ws {
    /// The next text message (control frames skipped; `None` when the server closed).
    pub fn recv(&mut self) -> Option<String> {
        loop {
            let mut h = [0u8; 2];
            self.r.read_exact(&mut h).ok()?;
            let op = h[0] & 0x0f;
            let mut len = (h[1] & 0x7f) as u64;
            if len == 126 {
                let mut b = [0u8; 2];
                self.r.read_exact(&mut b).ok()?;
                len = u16::from_be_bytes(b) as u64;
            } else if len == 127 {
                let mut b = [0u8; 8];
                self.r.read_exact(&mut b).ok()?;
                len = u64::from_be_bytes(b);
            }
            let mut body = vec![0u8; len as usize];
            self.r.read_exact(&mut body).ok()?;
            match op {
                0x1 => return String::from_utf8(body).ok(),
                0x8 => return None,
                _ => {}
            }
        }
    }

    /// The next message that parses as JSON with `"type": kind`.
    pub fn recv_type(&mut self, kind: &str) -> Option<serde_json::Value> {
        loop {
            let v: serde_json::Value = serde_json::from_str(&self.recv()?).ok()?;
            if v["type"] == kind {
                return Some(v);
            }
        }
    }

    /// Sends a text message (masked, as a client must).
    pub fn send(&mut self, text: &str) {
        let b = text.as_bytes();
        let mut f = vec![0x81u8];
        if b.len() < 126 {
            f.push(0x80 | b.len() as u8);
        } else {
            f.push(0x80 | 126);
            f.extend_from_slice(&(b.len() as u16).to_be_bytes());
        }
        let mask = [0x12u8, 0x34, 0x56, 0x78];
        f.extend_from_slice(&mask);
        f.extend(b.iter().enumerate().map(|(k, x)| x ^ mask[k % 4]));
        self.w.write_all(&f).unwrap();
    }
}
