//! Marker input: the four network inputs (MKF1, NatNet and Vicon DataStream datagrams over
//! UDP, and Vicon DataStream over TCP) behind one [`Decode`] trait and one path. A decoder
//! turns a datagram (or a packet off the TCP stream) into an input frame in rig order and says
//! which frame number it carries, or why it refused it; [`Ingest`] does the rest the same way
//! for every format: the source allowlist, frame order and restarts ([`super::sequence`]),
//! counting by cause, naming each condition once, and handing the frame to the synthesis
//! thread without waiting.

use super::config::Config;
use super::mkf1;
use super::pipeline::{InFrame, MAX_MARKERS};
use super::reject::{Once, Reject};
use super::sequence::{self, Restart, Sequence, Verdict};
use super::stats::Stats;
use super::vicon;
use crate::error::{Error, Result};
use ringbuf::traits::Producer;
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What an input names once (and counts every time).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Note {
    Malformed(Reject),
    NotAllowed,
    BeforeLabels,
    PartialRig,
    Restart(Restart),
    NotInMap,
    NoRigMarker,
    NoSubjects,
    Unreachable,
    Gone,
    Silent,
    NotVicon,
    MissingTypes,
}

/// What a decoder made of one datagram or packet.
pub(crate) enum Decoded {
    /// A marker frame with this frame number, written into the frame: markers in rig order
    /// (NaN for those it lacks) and the capture time.
    Frame(u32),
    /// Nothing to hand on: a description, server information, a frame of another stream, or
    /// one before its labels (the decoder counts those).
    Skip,
    /// Malformed, for this cause; the text says what is wrong.
    Malformed(Reject, String),
}

/// One network input format.
pub(crate) trait Decode {
    /// Decodes `d`, from `src`, into `frame`.
    fn decode(
        &mut self,
        d: &[u8],
        src: SocketAddr,
        frame: &mut InFrame,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> Decoded;
}

/// Everything the inputs share: where frames go, the order they must come in, what has been
/// said, and the counters.
pub(crate) struct Ingest<R> {
    ring: R,
    stats: Arc<Stats>,
    start: Instant,
    allow: Vec<String>,
    seq: Sequence,
    once: Once<Note>,
    frame: Box<InFrame>,
}

impl<R: Producer<Item = InFrame>> Ingest<R> {
    pub(crate) fn new(cfg: &Config, ring: R, stats: Arc<Stats>, start: Instant) -> Self {
        Ingest {
            ring,
            stats,
            start,
            allow: cfg.input.allow.clone(),
            seq: Sequence::new(cfg.resample.hold_ms * 1e-3),
            once: Once::new(),
            frame: Box::new(InFrame::empty()),
        }
    }

    /// Whether `input.allow` lets `src` in; a refused source is counted and named once.
    fn allowed(&mut self, src: SocketAddr) -> bool {
        if allowed(&self.allow, src) {
            return true;
        }
        self.stats.not_allowed.fetch_add(1, Ordering::Relaxed);
        self.once.say(Note::NotAllowed, || {
            format!("ignoring datagrams from {src}, which input.allow does not list (counted as not-allowed)")
        });
        false
    }

    /// One datagram or packet from `src`, whose frame numbers run in the sequence of `origin`.
    fn packet(&mut self, dec: &mut impl Decode, d: &[u8], src: SocketAddr, origin: u64) {
        let n = match dec.decode(d, src, &mut self.frame, &self.stats, &mut self.once) {
            Decoded::Frame(n) => n,
            Decoded::Skip => return,
            Decoded::Malformed(r, what) => {
                self.stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
                self.once.say(Note::Malformed(r), || {
                    format!(
                        "malformed datagram from {src}: {what} ({}; counted)",
                        r.name()
                    )
                });
                return;
            }
        };
        match self
            .seq
            .accept(origin, n, self.start.elapsed().as_secs_f64())
        {
            Verdict::Take => self.frame.restart = false,
            Verdict::Restart(r) => {
                self.stats.restarts.fetch_add(1, Ordering::Relaxed);
                self.once.say(Note::Restart(r), || {
                    format!(
                        "new input sequence from frame {n}: {} (counted as restarts)",
                        r.name()
                    )
                });
                self.frame.restart = true;
            }
            Verdict::Late => {
                self.stats.late.fetch_add(1, Ordering::Relaxed);
                return;
            }
            Verdict::FarAhead => {
                self.stats.far_ahead.fetch_add(1, Ordering::Relaxed);
                return;
            }
        }
        self.frame.recv_s = self.start.elapsed().as_secs_f64();
        self.frame.frame_number = n;
        self.deliver();
    }

    /// Hands the frame to the synthesis thread: counted in; a full ring drops it and counts
    /// it, and never waits.
    fn deliver(&mut self) {
        let stats = &self.stats;
        stats.frames_in.fetch_add(1, Ordering::Relaxed);
        // How many of the rig's markers this frame carries, for the status line.
        let m = stats.markers_rig.load(Ordering::Relaxed) as usize;
        let seen = self.frame.xyz[..3 * m.min(MAX_MARKERS)]
            .chunks_exact(3)
            .filter(|p| p[0].is_finite())
            .count();
        stats.markers_seen.store(seen as u64, Ordering::Relaxed);
        if self.ring.try_push(*self.frame).is_err() {
            stats.drop_input_ring.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Whether an allowlist (`IP` or `IP:port` entries; empty = everyone) lets `src` in.
pub(crate) fn allowed(allow: &[String], src: SocketAddr) -> bool {
    allow.is_empty()
        || allow.iter().any(|a| match a.parse::<SocketAddr>() {
            Ok(s) => s == src,
            Err(_) => a
                .parse::<IpAddr>()
                .map(|ip| ip == src.ip())
                .unwrap_or(false),
        })
}

/// Datagrams read after a stop at most (what the kernel had queued).
const DRAIN: usize = 100_000;

/// The next datagram on an input socket. Once `stop` changes, the datagrams already queued are
/// still read (up to [`DRAIN`] of them, without waiting for more), so a stop loses no frame the
/// machine had received; then `None`. Receive errors (an ICMP error from an earlier send, say)
/// are skipped.
pub(crate) async fn next_datagram(
    sock: &tokio::net::UdpSocket,
    buf: &mut [u8],
    stop: &mut tokio::sync::watch::Receiver<bool>,
    draining: &mut Option<usize>,
) -> Option<(usize, SocketAddr)> {
    loop {
        if let Some(left) = draining {
            while *left > 0 {
                *left -= 1;
                match sock.try_recv_from(buf) {
                    Ok(x) => return Some(x),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return None,
                    Err(_) => {}
                }
            }
            return None;
        }
        tokio::select! {
            r = sock.recv_from(buf) => if let Ok(x) = r { return Some(x) },
            _ = stop.changed() => *draining = Some(DRAIN),
        }
    }
}

/// The marker maps the configuration names, read and checked against the rig's markers (at
/// start and by `serve --check`).
pub(crate) struct Maps {
    labels: Option<Vec<String>>,
    natnet: HashMap<(u16, u16), usize>,
    vicon: ViconMap,
}

impl Maps {
    pub(crate) fn load(cfg: &Config, rig: &[String]) -> Result<Maps> {
        Ok(Maps {
            labels: labels_file(cfg)?,
            natnet: natnet_map(cfg, rig)?,
            vicon: vicon_map(cfg, rig)?,
        })
    }
}

/// Starts the configured input on the runtime: it runs until `stop` changes (after reading
/// what is already queued).
pub(crate) fn spawn<R: Producer<Item = InFrame> + Send + 'static>(
    cfg: &Config,
    sock: tokio::net::UdpSocket,
    maps: Maps,
    rig: &[String],
    ingest: Ingest<R>,
    stop: tokio::sync::watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    let rig = rig.to_vec();
    use super::config::{InputFormat, UpAxis};
    match (cfg.input.format, &cfg.input.server) {
        (InputFormat::Vicon, Some(server)) => tokio::spawn(vicon_tcp(
            server.clone(),
            ViconInput::new(maps.vicon, rig),
            ingest,
            stop,
        )),
        (InputFormat::Vicon, None) => {
            tokio::spawn(udp(sock, ViconInput::new(maps.vicon, rig), ingest, stop))
        }
        (InputFormat::Natnet, _) => {
            let dec = NatNetInput {
                version: super::config::parse_version(&cfg.input.natnet_version)
                    .unwrap_or(super::natnet::Version(3, 0)),
                y_up: cfg.input.up_axis == UpAxis::Y,
                map: maps.natnet,
                markers: rig.len(),
            };
            tokio::spawn(udp(sock, dec, ingest, stop))
        }
        (InputFormat::Mkf1, _) => {
            let map = maps
                .labels
                .map(|l| (mkf1::marker_set_id(&l), rig_index(&l, &rig)));
            let dec = Mkf1Input {
                stream: cfg.input.stream_id,
                map,
                rig,
                xyz: vec![0.0; MAX_MARKERS * 3],
            };
            tokio::spawn(udp(sock, dec, ingest, stop))
        }
    }
}

/// The datagram inputs: one loop for every format.
async fn udp<R: Producer<Item = InFrame>>(
    sock: tokio::net::UdpSocket,
    mut dec: impl Decode,
    mut ingest: Ingest<R>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 65_536];
    let mut draining = None;
    while let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await {
        if ingest.allowed(src) {
            ingest.packet(&mut dec, &buf[..n], src, sequence::origin_of(src));
        }
    }
}

/// Each label's index among the rig's markers.
fn rig_index(labels: &[String], rig: &[String]) -> Vec<Option<usize>> {
    labels
        .iter()
        .map(|l| rig.iter().position(|r| r == l))
        .collect()
}

/// MKF1 frames and MKD1 descriptions (SPEC section 7).
struct Mkf1Input {
    /// Only this stream (`input.stream_id`), else the first one seen.
    stream: Option<u32>,
    /// The marker set's id and each of its labels' rig index.
    map: Option<(u32, Vec<Option<usize>>)>,
    rig: Vec<String>,
    xyz: Vec<f32>,
}

impl Decode for Mkf1Input {
    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        frame: &mut InFrame,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> Decoded {
        if d.starts_with(mkf1::MAGIC_DESC) {
            let desc = match mkf1::decode_description(d) {
                Ok(desc) => desc,
                Err(r) => return Decoded::Malformed(r, "an MKD1 description".into()),
            };
            if self.stream.is_some_and(|s| s != desc.stream_id) {
                return Decoded::Skip;
            }
            let m = rig_index(&desc.labels, &self.rig);
            let known = m.iter().filter(|x| x.is_some()).count();
            if known < self.rig.len() {
                once.say(Note::PartialRig, || {
                    format!(
                        "the stream names {} markers, {known} of them the rig's {}",
                        desc.labels.len(),
                        self.rig.len()
                    )
                });
            }
            if self
                .map
                .as_ref()
                .is_none_or(|(id, _)| *id != desc.marker_set_id)
            {
                self.map = Some((desc.marker_set_id, m));
            }
            return Decoded::Skip;
        }
        let h = match mkf1::decode_frame(d, &mut self.xyz) {
            Ok(h) => h,
            Err(r) => return Decoded::Malformed(r, "an MKF1 frame".into()),
        };
        match self.stream {
            None => self.stream = Some(h.stream_id),
            Some(s) if s != h.stream_id => {
                stats.other_stream.fetch_add(1, Ordering::Relaxed);
                return Decoded::Skip;
            }
            _ => {}
        }
        let Some((_, idx)) = self.map.as_ref().filter(|(id, _)| *id == h.marker_set_id) else {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            once.say(Note::BeforeLabels, || {
                "marker frames arrive before their labels (waiting for MKD1 or input.labels; counted as before-labels)".into()
            });
            return Decoded::Skip;
        };
        if h.marker_count != idx.len() {
            return Decoded::Malformed(
                Reject::Count,
                format!(
                    "{} markers under a marker set of {} labels",
                    h.marker_count,
                    idx.len()
                ),
            );
        }
        frame.xyz[..self.rig.len() * 3].fill(f32::NAN);
        for (k, r) in idx.iter().enumerate() {
            if let Some(r) = r {
                frame.xyz[3 * r..3 * r + 3].copy_from_slice(&self.xyz[3 * k..3 * k + 3]);
            }
        }
        frame.capture_us = h.capture_time_us;
        Decoded::Frame(h.frame_number)
    }
}

/// OptiTrack NatNet frames of data (and the server information that gives their version).
struct NatNetInput {
    version: super::natnet::Version,
    y_up: bool,
    /// (model id, marker id) -> rig marker index.
    map: HashMap<(u16, u16), usize>,
    markers: usize,
}

impl Decode for NatNetInput {
    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        frame: &mut InFrame,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> Decoded {
        use super::natnet;
        let id = if d.len() >= 2 {
            u16::from_le_bytes([d[0], d[1]])
        } else {
            return Decoded::Malformed(Reject::Short, "shorter than a NatNet message id".into());
        };
        if id == natnet::NAT_SERVERINFO {
            if let Ok(info) = natnet::decode_server_info(d) {
                self.version = info.version();
                tracing::info!(
                    "NatNet server {} speaks NatNet {}.{}",
                    info.app,
                    self.version.0,
                    self.version.1
                );
            }
            return Decoded::Skip;
        }
        if id != natnet::NAT_FRAMEOFDATA {
            stats.other_stream.fetch_add(1, Ordering::Relaxed);
            return Decoded::Skip;
        }
        let f = match natnet::decode_frame(d, self.version) {
            Ok(f) => f,
            Err(e) => return Decoded::Malformed((&e).into(), format!("a NatNet frame: {e}")),
        };
        frame.xyz[..self.markers * 3].fill(f32::NAN);
        for m in &f.labeled_markers {
            match self.map.get(&(m.model_id, m.marker_id)) {
                Some(&r) if !m.occluded() => {
                    let p = m.pos.map(|v| v * 1000.0);
                    let q = if self.y_up { [p[0], -p[2], p[1]] } else { p };
                    frame.xyz[3 * r..3 * r + 3].copy_from_slice(&q);
                }
                Some(_) => {}
                None => {
                    stats.unlabelled.fetch_add(1, Ordering::Relaxed);
                    once.say(Note::NotInMap, || {
                        format!(
                            "NatNet marker {}/{} is not in input.natnet_map; ignored (counted as before-labels)",
                            m.model_id, m.marker_id
                        )
                    });
                }
            }
        }
        // 0 means "unknown" to the pipeline: a stream whose clock starts at 0 starts at 1 us.
        frame.capture_us = ((f.timestamp.max(0.0) * 1e6) as u64).max(1);
        Decoded::Frame(f.frame as u32)
    }
}

/// The Vicon marker table: (subject, marker) -> rig index; `None` subject = any.
type ViconMap = Vec<(Option<String>, String, usize)>;

/// Vicon DataStream packets, from the TCP stream or one per datagram.
struct ViconInput {
    dec: vicon::Decoder,
    map: ViconMap,
    rig: Vec<String>,
}

impl ViconInput {
    fn new(map: ViconMap, rig: Vec<String>) -> Self {
        ViconInput {
            dec: vicon::Decoder::new(),
            map,
            rig,
        }
    }
}

impl Decode for ViconInput {
    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        frame: &mut InFrame,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> Decoded {
        let f = match self.dec.feed(d) {
            Ok(Some(f)) => f,
            Ok(None) => return Decoded::Skip,
            Err(e) => return Decoded::Malformed((&e).into(), format!("a Vicon packet: {e}")),
        };
        if !self.dec.has_subjects() {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            once.say(Note::NoSubjects, || {
                "Vicon: waiting for the subject table (frames before it count as before-labels)"
                    .into()
            });
            return Decoded::Skip;
        }
        frame.xyz[..self.rig.len() * 3].fill(f32::NAN);
        let mut matched = 0;
        for s in &f.subjects {
            for (name, pos) in &s.markers {
                if let Some(&(_, _, r)) = self
                    .map
                    .iter()
                    .find(|(sub, m, _)| m == name && sub.as_ref().is_none_or(|x| *x == s.name))
                {
                    matched += 1;
                    let Some(p) = pos else { continue };
                    let q = if f.y_up { [p[0], -p[2], p[1]] } else { *p };
                    for a in 0..3 {
                        frame.xyz[3 * r + a] = q[a] as f32;
                    }
                }
            }
        }
        if matched == 0 && f.subjects.iter().any(|s| !s.markers.is_empty()) {
            once.say(Note::NoRigMarker, || unmatched(&f, &self.rig));
        }
        let rate = f.rate_hz.unwrap_or(120.0);
        // 0 means "unknown" to the pipeline (its frames would be timed by arrival), and frame
        // 0's time is 0: the stream's clock starts at 1 us instead, so every frame is on one
        // clock.
        frame.capture_us = ((f.frame_id as f64 * 1e6 / rate) as u64).max(1);
        Decoded::Frame(f.frame_id)
    }
}

/// What to say when a Vicon stream's markers match none of the rig's, naming some of each.
fn unmatched(f: &vicon::Frame, rig: &[String]) -> String {
    let few = |v: Vec<String>| {
        let n = v.len();
        let mut t: Vec<String> = v.into_iter().take(6).collect();
        if n > 6 {
            t.push(format!("... ({n} in all)"));
        }
        t.join(", ")
    };
    let theirs: Vec<String> = f
        .subjects
        .iter()
        .flat_map(|s| {
            s.markers
                .iter()
                .map(move |(m, _)| format!("{}:{m}", s.name))
        })
        .collect();
    format!(
        "Vicon: none of the streamed markers is a rig marker, so no weight moves: the stream has {}; the rig expects {}; map them with input.vicon_map (lines subject,marker,rig_label) (the status line shows the rig markers seen)",
        few(theirs),
        few(rig.to_vec())
    )
}

/// The Vicon DataStream client: connects to `server` (again, with backoff, when it refuses,
/// goes away or sends nothing for 3 s), asks for the object types expressd needs, and hands
/// each packet to the shared path; each connection is a new origin, since a restarted server
/// numbers its frames anew.
async fn vicon_tcp<R: Producer<Item = InFrame>>(
    server: String,
    mut dec: ViconInput,
    mut ingest: Ingest<R>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut backoff = Duration::from_millis(250);
    let mut session = 0u64;
    'connect: loop {
        if *stop.borrow() {
            return;
        }
        let conn = tokio::time::timeout(
            Duration::from_secs(2),
            tokio::net::TcpStream::connect(&server),
        )
        .await;
        let mut sock = match conn {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => {
                ingest.once.say(Note::Unreachable, || {
                    format!("Vicon server {server}: {e}; retrying with backoff")
                });
                tokio::select! { _ = tokio::time::sleep(backoff) => {}, _ = stop.changed() => return }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
            Err(_) => {
                ingest.once.say(Note::Unreachable, || {
                    format!("Vicon server {server}: no answer in 2 s; retrying with backoff")
                });
                continue;
            }
        };
        let _ = sock.set_nodelay(true);
        let peer = sock
            .peer_addr()
            .unwrap_or_else(|_| SocketAddr::from(([0, 0, 0, 0], 0)));
        session += 1;
        dec.dec = vicon::Decoder::new();
        let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
        let mut tmp = vec![0u8; 1 << 16];
        let mut requested = false;
        loop {
            let n = tokio::select! {
                r = tokio::time::timeout(Duration::from_secs(3), sock.read(&mut tmp)) => match r {
                    Ok(Ok(0)) | Ok(Err(_)) => {
                        ingest.once.say(Note::Gone, || format!("Vicon server {server} went away; reconnecting"));
                        continue 'connect;
                    }
                    Ok(Ok(n)) => n,
                    Err(_) => {
                        ingest.once.say(Note::Silent, || format!("Vicon server {server} sends nothing (is it a DataStream server, and streaming?)"));
                        continue 'connect;
                    }
                },
                _ = stop.changed() => return,
            };
            buf.extend_from_slice(&tmp[..n]);
            loop {
                let len = match vicon::packet_len(&buf) {
                    Ok(Some(l)) => l,
                    Ok(None) => break,
                    Err(e @ vicon::ViconError::Magic(_)) => {
                        ingest.once.say(Note::NotVicon, || format!("{server}: {e}"));
                        tokio::select! { _ = tokio::time::sleep(Duration::from_secs(5)) => {}, _ = stop.changed() => return }
                        continue 'connect;
                    }
                    Err(e) => {
                        let r = Reject::from(&e);
                        ingest.stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
                        ingest.once.say(Note::Malformed(r), || {
                            format!("{server}: {e} ({}; counted); reconnecting", r.name())
                        });
                        continue 'connect;
                    }
                };
                let p: Vec<u8> = buf.drain(..len).collect();
                ingest.packet(&mut dec, &p, peer, session);
                if !requested {
                    if let Some(offered) = dec.dec.offered.clone() {
                        let missing: Vec<u32> = vicon::REQUIRED
                            .iter()
                            .copied()
                            .filter(|t| !offered.contains(t))
                            .collect();
                        if !missing.is_empty() {
                            ingest.once.say(Note::MissingTypes, || format!("Vicon server {server} does not offer object types {missing:?}, which expressd needs"));
                        }
                        let wants: std::collections::BTreeSet<u32> = vicon::REQUEST_SET
                            .iter()
                            .copied()
                            .filter(|t| offered.contains(t))
                            .collect();
                        if sock
                            .write_all(&vicon::client_request(&wants))
                            .await
                            .is_err()
                        {
                            continue 'connect;
                        }
                        requested = true;
                        backoff = Duration::from_millis(250);
                    }
                }
            }
        }
    }
}

/// The `input.labels` file's labels, if one is named (a file that cannot be read is an error).
fn labels_file(cfg: &Config) -> Result<Option<Vec<String>>> {
    let Some(p) = &cfg.input.labels else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(p).map_err(|e| Error::read(p, e))?;
    let labels: Vec<String> = text
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    if labels.is_empty() {
        return Err(Error::input(p, "", "names no marker (one label per line)"));
    }
    Ok(Some(labels))
}

/// A marker map file's lines, `first,second,rig_label` (blank lines and `#` comments
/// skipped): each line's number, its first two fields and its rig marker's index. `form`
/// names the fields for the error a line of another shape gets.
fn map_lines(
    path: &std::path::Path,
    rig: &[String],
    form: &str,
) -> Result<Vec<(usize, String, String, usize)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::read(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let place = format!("line {}", i + 1);
        let f: Vec<&str> = line.split(',').map(|x| x.trim()).collect();
        if f.len() != 3 {
            return Err(Error::input(
                path,
                place,
                format!("expected {form}; found {line:?}"),
            ));
        }
        let r = rig
            .iter()
            .position(|l| l == f[2])
            .ok_or_else(|| Error::input(path, &place, format!("{:?} is not a rig marker", f[2])))?;
        out.push((i + 1, f[0].to_string(), f[1].to_string(), r));
    }
    Ok(out)
}

/// The NatNet marker table: (model id, marker id) -> rig marker index; without a map file,
/// model 1's markers 1, 2, ... are the rig's in order.
fn natnet_map(cfg: &Config, rig: &[String]) -> Result<HashMap<(u16, u16), usize>> {
    let Some(path) = &cfg.input.natnet_map else {
        return Ok((0..rig.len()).map(|k| ((1u16, k as u16 + 1), k)).collect());
    };
    let form = "model_id,marker_id,label";
    let mut map = HashMap::new();
    for (line, a, b, r) in map_lines(path, rig, form)? {
        let (Ok(m), Ok(k)) = (a.parse::<u16>(), b.parse::<u16>()) else {
            return Err(Error::input(
                path,
                format!("line {line}"),
                format!("expected {form}; found ids {a:?},{b:?}"),
            ));
        };
        map.insert((m, k), r);
    }
    Ok(map)
}

/// The Vicon marker table; without a map file, any subject's markers named as the rig's.
fn vicon_map(cfg: &Config, rig: &[String]) -> Result<ViconMap> {
    let Some(path) = &cfg.input.vicon_map else {
        return Ok(rig
            .iter()
            .enumerate()
            .map(|(i, l)| (None, l.clone(), i))
            .collect());
    };
    Ok(map_lines(path, rig, "subject,marker,label")?
        .into_iter()
        .map(|(_, s, m, r)| (Some(s), m, r))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::next_datagram;
    use std::time::Duration;

    #[test]
    fn a_stopping_input_reads_what_is_already_queued_and_then_ends() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let sock = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            let to = sock.local_addr().unwrap();
            let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let (stop_tx, mut stop) = tokio::sync::watch::channel(false);
            let mut buf = vec![0u8; 64];
            let mut draining = None;
            // Running: a datagram is read as it comes.
            tx.send_to(&[7], to).unwrap();
            let (n, _) = next_datagram(&sock, &mut buf, &mut stop, &mut draining)
                .await
                .unwrap();
            assert_eq!((n, buf[0]), (1, 7));
            // 50 arrive, then the stop: all 50 are still read, in order, and then it ends.
            for k in 0..50u8 {
                tx.send_to(&[k, k], to).unwrap();
            }
            stop_tx.send(true).unwrap();
            for k in 0..50u8 {
                let got = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await;
                assert_eq!(got.map(|(n, _)| (n, buf[0])), Some((2, k)), "datagram {k}");
            }
            // Nothing more queued: it ends at once rather than waiting for more.
            let end = tokio::time::timeout(
                Duration::from_secs(2),
                next_datagram(&sock, &mut buf, &mut stop, &mut draining),
            )
            .await
            .expect("ends without waiting");
            assert!(end.is_none());
            // Later datagrams are not read: the drain was of what had arrived.
            tx.send_to(&[99], to).unwrap();
            std::thread::sleep(Duration::from_millis(20));
            assert!(next_datagram(&sock, &mut buf, &mut stop, &mut draining)
                .await
                .is_none());
        });
    }
}
