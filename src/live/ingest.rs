//! Marker input: the four network inputs (MKF1, NatNet and Vicon DataStream datagrams over
//! UDP, and Vicon DataStream over TCP) behind one [`Decode`] trait and one path. A decoder
//! turns a datagram (or a packet off the TCP stream) into an input frame in rig order and says
//! which frame number it carries, or why it refused it; [`Ingest`] does the rest the same way
//! for every format: the source allowlist, frame order and restarts ([`super::sequence`]),
//! counting by cause, naming each condition once, and handing the frame to the synthesis
//! thread without waiting.

use super::actors::{ActorView, Roster};
use super::config::Config;
use super::mkf1;
use super::pipeline::{InFrame, MAX_ACTORS, MAX_MARKERS};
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
    ClockStep,
    NoCaptureClock,
    NotInMap,
    NoRigMarker,
    NoSubjects,
    Unreachable,
    Gone,
    Silent,
    Stalled,
    NotVicon,
    MissingTypes,
    Unclaimed,
    OutOfRange,
}

/// Where a decoder puts the frames of one datagram: one per actor it carries markers for.
pub(crate) struct Frames {
    /// A frame buffer per slot (made when an actor first has a frame).
    frames: Vec<Option<Box<InFrame>>>,
    /// The slots filled by this datagram, with their frame numbers.
    ready: Vec<(usize, u32)>,
}

impl Frames {
    fn new() -> Self {
        Frames {
            frames: (0..MAX_ACTORS).map(|_| None).collect(),
            ready: Vec::new(),
        }
    }

    /// The frame buffer of `slot`, to fill in (markers in the actor's rig order, capture time,
    /// and the timecode when the format has one: none until the decoder sets it).
    pub(crate) fn frame(&mut self, slot: usize) -> &mut InFrame {
        let f = self.frames[slot].get_or_insert_with(|| Box::new(InFrame::empty()));
        f.timecode = f64::NAN;
        f
    }

    /// The frame a decoder filled for `slot`.
    fn filled(&mut self, slot: usize) -> &mut InFrame {
        self.frames[slot].get_or_insert_with(|| Box::new(InFrame::empty()))
    }

    /// `slot`'s frame, numbered `n`, is complete.
    pub(crate) fn done(&mut self, slot: usize, n: u32) {
        self.ready.push((slot, n));
    }
}

/// One network input format.
pub(crate) trait Decode {
    /// The actors changed (at start and on reloads): which stream is whose, and their rigs.
    fn roster(&mut self, roster: &[Arc<ActorView>]);

    /// Decodes `d`, from `src`, into a frame for each actor it carries; a malformed datagram
    /// is `Err` with its cause and what was wrong.
    fn decode(
        &mut self,
        d: &[u8],
        src: SocketAddr,
        out: &mut Frames,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> std::result::Result<(), (Reject, String)>;

    /// A datagram the input sends back after a decode (NatNet asks its server for its
    /// description), written into `out`, and where to.
    fn reply(&mut self, _out: &mut Vec<u8>) -> Option<SocketAddr> {
        None
    }
}

/// Everything the inputs share: where frames go, the order they must come in, what has been
/// said, and the counters.
pub(crate) struct Ingest<R> {
    /// One ring per synthesis thread.
    rings: Vec<R>,
    stats: Arc<Stats>,
    start: Instant,
    allow: Vec<String>,
    hold_s: f64,
    /// The frame order of each actor's stream (by slot).
    seq: Vec<Option<Sequence>>,
    once: Once<Note>,
    frames: Frames,
    roster_rx: tokio::sync::watch::Receiver<Roster>,
    roster: Roster,
}

impl<R: Producer<Item = InFrame>> Ingest<R> {
    pub(crate) fn new(
        cfg: &Config,
        rings: Vec<R>,
        roster_rx: tokio::sync::watch::Receiver<Roster>,
        stats: Arc<Stats>,
        start: Instant,
    ) -> Self {
        let roster = roster_rx.borrow().clone();
        Ingest {
            rings,
            stats,
            start,
            allow: cfg.input.allow.clone(),
            hold_s: cfg.resample.hold_ms * 1e-3,
            seq: (0..MAX_ACTORS).map(|_| None).collect(),
            once: Once::new(),
            frames: Frames::new(),
            roster_rx,
            roster,
        }
    }

    /// Takes a new roster, when a reload made one (or always, with `force`); whether it did.
    fn take_roster(&mut self, force: bool) -> bool {
        if !force && !self.roster_rx.has_changed().unwrap_or(false) {
            return false;
        }
        self.roster = self.roster_rx.borrow_and_update().clone();
        for (slot, s) in self.seq.iter_mut().enumerate() {
            if !self.roster.iter().any(|v| v.slot == slot) {
                *s = None;
            }
        }
        true
    }

    /// Takes a new roster, when a reload made one, and tells the decoder.
    fn refresh(&mut self, dec: &mut impl Decode, first: bool) {
        if self.take_roster(first) {
            dec.roster(&self.roster);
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
        self.frames.ready.clear();
        if let Err((r, what)) = dec.decode(d, src, &mut self.frames, &self.stats, &mut self.once) {
            self.stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
            self.once.say(Note::Malformed(r), || {
                format!(
                    "malformed datagram from {src}: {what} ({}; counted)",
                    r.name()
                )
            });
            return;
        }
        for k in 0..self.frames.ready.len() {
            let (slot, n) = self.frames.ready[k];
            self.accept(slot, n, origin);
        }
    }

    /// Checks a decoded frame's order in its actor's stream and delivers it.
    fn accept(&mut self, slot: usize, n: u32, origin: u64) {
        let Some(view) = self.roster.iter().find(|v| v.slot == slot).cloned() else {
            return;
        };
        let now = self.start.elapsed().as_secs_f64();
        let many = self.roster.len() > 1;
        let seq = self.seq[slot].get_or_insert_with(|| Sequence::new(self.hold_s));
        let restart = match seq.accept(origin, n, now) {
            Verdict::Take => false,
            Verdict::Restart(r) => {
                self.stats.restarts.fetch_add(1, Ordering::Relaxed);
                view.stats.restarts.fetch_add(1, Ordering::Relaxed);
                self.once.say(Note::Restart(r), || {
                    format!(
                        "new input sequence from frame {n}{}: {} (counted as restarts)",
                        for_actor(many, &view),
                        r.name()
                    )
                });
                true
            }
            Verdict::Reordered => {
                self.stats.reordered.fetch_add(1, Ordering::Relaxed);
                view.stats.reordered.fetch_add(1, Ordering::Relaxed);
                false
            }
            Verdict::Duplicate => {
                self.stats.duplicates.fetch_add(1, Ordering::Relaxed);
                view.stats.duplicates.fetch_add(1, Ordering::Relaxed);
                return;
            }
            Verdict::Late => {
                self.stats.late.fetch_add(1, Ordering::Relaxed);
                view.stats.late.fetch_add(1, Ordering::Relaxed);
                return;
            }
            Verdict::FarAhead => {
                self.stats.far_ahead.fetch_add(1, Ordering::Relaxed);
                return;
            }
        };
        let f = self.frames.filled(slot);
        let mut restart = restart;
        if f.capture_us != 0 {
            if let Some(step) = seq.clock(f.capture_us as f64 * 1e-6, now, restart) {
                // The sender's clock stepped: the frame starts a new clock, as a restart does.
                restart = true;
                self.stats.clock_steps.fetch_add(1, Ordering::Relaxed);
                self.once.say(Note::ClockStep, || {
                    format!(
                        "the sender's capture clock stepped by {step:+.3} s at frame {n}{}; following it (counted as clock steps)",
                        for_actor(many, &view)
                    )
                });
            }
        }
        if f.transit_s.is_nan() {
            self.once.say(Note::NoCaptureClock, || {
                "the input's capture times cannot be compared with this machine's clock (none, another clock, or more than 10 s apart): capture-to-send age is receive-based only".to_string()
            });
        }
        f.restart = restart;
        f.recv_s = now;
        f.frame_number = n;
        f.actor = slot as u32;
        self.deliver(&view);
    }

    /// Hands an actor's frame to its synthesis thread: counted in; a full ring drops it and
    /// counts it, and never waits.
    fn deliver(&mut self, view: &ActorView) {
        let stats = &self.stats;
        stats.frames_in.fetch_add(1, Ordering::Relaxed);
        view.stats.frames_in.fetch_add(1, Ordering::Relaxed);
        let frame = self.frames.filled(view.slot);
        // How many of the rig's markers this frame carries, for the status line.
        let m = view.markers.len().min(MAX_MARKERS);
        let seen = frame.xyz[..3 * m]
            .chunks_exact(3)
            .filter(|p| p[0].is_finite())
            .count();
        view.stats
            .markers_seen
            .store(seen as u64, Ordering::Relaxed);
        // The monitor's view of the markers, about 30 times a second.
        view.stats.publish_markers(
            &frame.xyz[..3 * m],
            (frame.recv_s * 1e9) as u64,
            SCOPE_EVERY_NS,
        );
        let n = self.rings.len();
        let ring = &mut self.rings[view.thread % n];
        if ring.try_push(*frame).is_err() {
            stats.drop_input_ring.fetch_add(1, Ordering::Relaxed);
            view.stats.drop_input_ring.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Which actor a line is about (" for actor NAME"), when the stage has more than one.
fn for_actor(many: bool, view: &ActorView) -> String {
    if many {
        format!(" for actor {}", view.name())
    } else {
        String::new()
    }
}

/// Capture to now, seconds, for a capture time in microseconds since the Unix epoch (MKF1's
/// `capture_time_us`, which `expressd replay` and most senders fill from the wall clock): NaN
/// when it is unknown (0) or not comparable with this machine's clock (more than 2 ms in the
/// future, or over 10 s old: another clock, or a clock not kept in step).
fn wall_transit(capture_us: u64) -> f64 {
    if capture_us == 0 {
        return f64::NAN;
    }
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let d = now - capture_us as f64 * 1e-6;
    if (-0.002..=10.0).contains(&d) {
        d.max(0.0)
    } else {
        f64::NAN
    }
}

/// How often the input task publishes an actor's markers for the monitor (the page shows
/// at most 30 frames a second).
const SCOPE_EVERY_NS: u64 = 33_000_000;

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

/// The marker maps the configuration names, read and checked at start (and by `serve
/// --check`): every label a map names must be a marker of some actor's rig. Each actor takes
/// the lines whose labels its rig has.
pub(crate) struct Maps {
    labels: Option<Vec<String>>,
    /// `model_id,marker_id,label` lines; none = model 1's markers are the rig's in order.
    natnet: Option<Vec<(u16, u16, String)>>,
    /// `subject,marker,label` lines; none = a marker named like a rig marker is that marker.
    vicon: Option<Vec<(String, String, String)>>,
}

impl Maps {
    pub(crate) fn load(cfg: &Config, rigs: &[&[String]]) -> Result<Maps> {
        let natnet = match &cfg.input.natnet_map {
            None => None,
            Some(path) => {
                let form = "model_id,marker_id,label";
                let mut v = Vec::new();
                for (line, a, b, label) in map_lines(path, rigs, form)? {
                    let (Ok(m), Ok(k)) = (a.parse::<u16>(), b.parse::<u16>()) else {
                        return Err(Error::input(
                            path,
                            format!("line {line}"),
                            format!("expected {form}; found ids {a:?},{b:?}"),
                        ));
                    };
                    v.push((m, k, label));
                }
                Some(v)
            }
        };
        let vicon = match &cfg.input.vicon_map {
            None => None,
            Some(path) => Some(
                map_lines(path, rigs, "subject,marker,label")?
                    .into_iter()
                    .map(|(_, s, m, l)| (s, m, l))
                    .collect(),
            ),
        };
        Ok(Maps {
            labels: labels_file(cfg)?,
            natnet,
            vicon,
        })
    }

    /// The NatNet table of an actor's rig: (model id, marker id) -> rig marker index.
    fn natnet_table(&self, rig: &[String]) -> HashMap<(u16, u16), usize> {
        match &self.natnet {
            None => (0..rig.len()).map(|k| ((1u16, k as u16 + 1), k)).collect(),
            Some(lines) => lines
                .iter()
                .filter_map(|(m, k, l)| Some(((*m, *k), rig.iter().position(|r| r == l)?)))
                .collect(),
        }
    }

    /// The Vicon table of an actor's rig: (subject, marker) -> rig index; `None` subject = any.
    fn vicon_table(&self, rig: &[String]) -> ViconMap {
        match &self.vicon {
            None => rig
                .iter()
                .enumerate()
                .map(|(i, l)| (None, l.clone(), i))
                .collect(),
            Some(lines) => lines
                .iter()
                .filter_map(|(s, m, l)| {
                    Some((Some(s.clone()), m.clone(), rig.iter().position(|r| r == l)?))
                })
                .collect(),
        }
    }
}

/// Starts the configured input on the runtime: it runs until `stop` changes (after reading
/// what is already queued). `own` are the actors' own ports, bound at start ([`bind_own`]).
pub(crate) fn spawn<R: Producer<Item = InFrame> + Send + 'static>(
    cfg: &Config,
    sock: tokio::net::UdpSocket,
    own: Vec<OwnSocket>,
    maps: Maps,
    mut ingest: Ingest<R>,
    stop: tokio::sync::watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    use super::config::{InputFormat, UpAxis};
    let maps = Arc::new(maps);
    let version = super::config::parse_version(&cfg.input.natnet_version)
        .unwrap_or(super::natnet::Version(3, 0));
    let y_up = cfg.input.up_axis == UpAxis::Y;
    match (cfg.input.format, &cfg.input.server) {
        (InputFormat::Vicon, Some(server)) => {
            let mut dec = ViconInput::new(maps);
            ingest.refresh(&mut dec, true);
            tokio::spawn(vicon_tcp(server.clone(), dec, ingest, stop))
        }
        (InputFormat::Vicon, None) => {
            let make = move || ViconInput::new(maps.clone());
            let ports = Ports::new(sock, own, make, &mut ingest);
            tokio::spawn(udp(ports, ingest, stop))
        }
        (InputFormat::Natnet, _) => {
            let server = cfg.input.natnet_server;
            let make = move || NatNetInput {
                version,
                y_up,
                maps: maps.clone(),
                actor: None,
                assets: Vec::new(),
                smpte: Default::default(),
                server,
                clock_hz: None,
                asked: None,
                ask: None,
            };
            tokio::spawn(udp(Ports::new(sock, own, make, &mut ingest), ingest, stop))
        }
        (InputFormat::Livelink, _) => {
            let ports = Ports::new(sock, own, LiveLinkInput::default, &mut ingest);
            tokio::spawn(udp(ports, ingest, stop))
        }
        (InputFormat::Mkf1, _) => {
            let make = move || Mkf1Input {
                labels: maps.labels.clone(),
                descs: HashMap::new(),
                claims: Claims::default(),
                actors: (0..MAX_ACTORS).map(|_| None).collect(),
                many: false,
                xyz: vec![0.0; MAX_MARKERS * 3],
            };
            tokio::spawn(udp(Ports::new(sock, own, make, &mut ingest), ingest, stop))
        }
    }
}

/// An actor's own input socket: its slot, the address configured, the socket.
pub(crate) type OwnSocket = (usize, SocketAddr, tokio::net::UdpSocket);

/// Binds the own input port of every actor that has one (`[[actor]] bind`), at start: one that
/// cannot be bound is an error naming the actor.
pub(crate) fn bind_own(roster: &[Arc<ActorView>]) -> Result<Vec<OwnSocket>> {
    let mut v = Vec::new();
    for a in roster {
        let Some(want) = a.cfg.bind else { continue };
        let sock = bind_port(want)
            .map_err(|e| Error::Usage(format!("actor {}: bind {want}: {e}", a.name())))?;
        if let Ok(at) = sock.local_addr() {
            let _ = a.input.set(at);
        }
        v.push((a.slot, want, sock));
    }
    Ok(v)
}

fn bind_port(at: SocketAddr) -> std::io::Result<tokio::net::UdpSocket> {
    let s = std::net::UdpSocket::bind(at)?;
    s.set_nonblocking(true)?;
    let s = tokio::net::UdpSocket::from_std(s)?;
    super::grow_input_buffer(&s);
    Ok(s)
}

/// An actor's own input port (`[[actor]] bind`): its socket, and a decoder that sees no other
/// actor (so on its port it takes the first stream heard, or the stream or subject it names).
struct OwnPort<D> {
    slot: usize,
    /// The address configured (the socket's own may differ: port 0).
    want: SocketAddr,
    sock: tokio::net::UdpSocket,
    dec: D,
}

/// The sockets of a datagram input: the shared `input.bind` one, whose decoder sees the actors
/// without a port of their own, and the actors' own.
struct Ports<D, F> {
    main: tokio::net::UdpSocket,
    dec: D,
    own: Vec<OwnPort<D>>,
    make: F,
    /// The socket to look at first next time (the one after the last read).
    turn: usize,
}

impl<D: Decode, F: Fn() -> D> Ports<D, F> {
    /// The input's sockets for the roster at start.
    fn new<R: Producer<Item = InFrame>>(
        main: tokio::net::UdpSocket,
        own: Vec<OwnSocket>,
        make: F,
        ingest: &mut Ingest<R>,
    ) -> Self {
        let own = own
            .into_iter()
            .map(|(slot, want, sock)| OwnPort {
                slot,
                want,
                sock,
                dec: make(),
            })
            .collect();
        let mut p = Ports {
            main,
            dec: make(),
            own,
            make,
            turn: 0,
        };
        ingest.take_roster(true);
        p.follow(ingest);
        p
    }

    /// Follows the roster (at start and after each reload): each decoder gets its actors, the
    /// ports of new actors are bound (kept while the actor and its address stay), and the ports
    /// of actors gone are closed. A port that cannot be bound is said; the others go on.
    fn follow<R: Producer<Item = InFrame>>(&mut self, ingest: &Ingest<R>) {
        let roster = ingest.roster.clone();
        self.own.retain(|o| {
            roster
                .iter()
                .any(|v| v.slot == o.slot && v.cfg.bind == Some(o.want))
        });
        for v in roster.iter() {
            let Some(want) = v.cfg.bind else { continue };
            if let Some(o) = self.own.iter_mut().find(|o| o.slot == v.slot) {
                o.dec.roster(std::slice::from_ref(v));
                if let Ok(at) = o.sock.local_addr() {
                    let _ = v.input.set(at);
                }
                continue;
            }
            match bind_port(want) {
                Ok(sock) => {
                    let at = sock.local_addr().unwrap_or(want);
                    let _ = v.input.set(at);
                    tracing::info!("actor {}: input on {at}", v.name());
                    let mut dec = (self.make)();
                    dec.roster(std::slice::from_ref(v));
                    self.own.push(OwnPort {
                        slot: v.slot,
                        want,
                        sock,
                        dec,
                    });
                }
                Err(e) => tracing::warn!(
                    "reload: actor {}: bind {want}: {e}; no frames reach it until its port is free and the configuration is reloaded",
                    v.name()
                ),
            }
        }
        let shared: Vec<Arc<ActorView>> = roster
            .iter()
            .filter(|v| v.cfg.bind.is_none())
            .cloned()
            .collect();
        self.dec.roster(&shared);
    }

    /// The next datagram on any of the sockets, into `buf`: its length, source and socket
    /// (`None` = the shared one, else an index into `own`).
    async fn recv(&mut self, buf: &mut [u8]) -> (usize, SocketAddr, Option<usize>) {
        std::future::poll_fn(|cx| {
            // Starting after the socket read last, so a busy one cannot keep the others waiting.
            let count = 1 + self.own.len();
            for j in 0..count {
                let k = (self.turn + j) % count;
                let sock = if k == 0 {
                    &self.main
                } else {
                    &self.own[k - 1].sock
                };
                loop {
                    let mut rb = tokio::io::ReadBuf::new(&mut *buf);
                    match sock.poll_recv_from(cx, &mut rb) {
                        std::task::Poll::Ready(Ok(src)) => {
                            let n = rb.filled().len();
                            self.turn = k + 1;
                            return std::task::Poll::Ready((n, src, k.checked_sub(1)));
                        }
                        // An ICMP error from an earlier send, say: look again.
                        std::task::Poll::Ready(Err(_)) => continue,
                        std::task::Poll::Pending => break,
                    }
                }
            }
            std::task::Poll::Pending
        })
        .await
    }

    /// A datagram already queued on any socket (after a stop), without waiting.
    fn try_recv(&self, buf: &mut [u8]) -> Option<(usize, SocketAddr, Option<usize>)> {
        let socks = std::iter::once(&self.main).chain(self.own.iter().map(|o| &o.sock));
        for (k, sock) in socks.enumerate() {
            loop {
                match sock.try_recv_from(buf) {
                    Ok((n, src)) => return Some((n, src, k.checked_sub(1))),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    Err(_) => {}
                }
            }
        }
        None
    }
}

/// The datagram inputs: one loop for every format, over the shared port and the actors' own.
async fn udp<R: Producer<Item = InFrame>, D: Decode, F: Fn() -> D>(
    mut ports: Ports<D, F>,
    mut ingest: Ingest<R>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 65_536];
    let mut roster_rx = ingest.roster_rx.clone();
    let mut roster_open = true;
    let mut reply = Vec::new();
    let mut left = None;
    loop {
        let got = match left.as_mut() {
            // Stopping: what the kernel had queued, up to DRAIN datagrams.
            Some(0) => break,
            Some(n) => {
                *n -= 1;
                match ports.try_recv(&mut buf) {
                    Some(x) => Some(x),
                    None => break,
                }
            }
            None => tokio::select! {
                x = ports.recv(&mut buf) => Some(x),
                _ = stop.changed() => { left = Some(DRAIN); None }
                r = roster_rx.changed(), if roster_open => {
                    roster_open = r.is_ok();
                    None
                }
            },
        };
        // The datagram first, by the decoder of the socket it came to (a reload may reorder
        // the actors' ports), then the new roster.
        if let Some((n, src, port)) = got.filter(|&(_, src, _)| ingest.allowed(src)) {
            let origin = sequence::origin_of(src);
            let (sock, dec) = match port.and_then(|k| ports.own.get_mut(k)) {
                Some(o) => (&o.sock, &mut o.dec),
                None => (&ports.main, &mut ports.dec),
            };
            ingest.packet(dec, &buf[..n], src, origin);
            if let Some(to) = dec.reply(&mut reply) {
                // A datagram that cannot go now is asked again later.
                let _ = sock.try_send_to(&reply, to);
            }
        }
        if ingest.take_roster(false) {
            ports.follow(&ingest);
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

/// An actor on MKF1 input: its rig, and its stream's marker set with each label's rig index.
/// Which actor takes each stream (or subject) of an input: the ones actors claim by id or
/// name, and the first one heard that none claims, for the actor that names none.
#[derive(Default)]
struct Claims<K> {
    /// Key -> the slot of the actor that claims it.
    claims: HashMap<K, usize>,
    /// The actor that takes the first key heard, and that key once heard.
    first: Option<usize>,
    first_key: Option<K>,
}

impl<K: Eq + std::hash::Hash + Clone> Claims<K> {
    /// Takes the roster's claims: each actor's key, or none for the first heard. The first
    /// key heard stays its actor's while that actor is still the one and no actor claims it.
    fn set(&mut self, actors: impl Iterator<Item = (Option<K>, usize)>) {
        self.claims.clear();
        let first = self.first.take();
        for (key, slot) in actors {
            match key {
                Some(k) => {
                    self.claims.insert(k, slot);
                }
                None => self.first = Some(slot),
            }
        }
        if self.first != first
            || self
                .first_key
                .as_ref()
                .is_some_and(|k| self.claims.contains_key(k))
        {
            self.first_key = None;
        }
    }

    /// The slot of the actor that takes `key`, and whether `key` has just become the first
    /// heard.
    fn slot_of<Q>(&mut self, key: &Q) -> Option<(usize, bool)>
    where
        K: std::borrow::Borrow<Q>,
        Q: Eq + std::hash::Hash + ToOwned<Owned = K> + ?Sized,
    {
        if let Some(&s) = self.claims.get(key) {
            return Some((s, false));
        }
        let first = self.first?;
        match &self.first_key {
            None => {
                self.first_key = Some(key.to_owned());
                Some((first, true))
            }
            Some(k) if k.borrow() == key => Some((first, false)),
            Some(_) => None,
        }
    }

    /// Every key heard or claimed, with its actor's slot.
    fn pairs(&self) -> impl Iterator<Item = (&K, usize)> {
        let first = self.first.zip(self.first_key.as_ref());
        self.claims
            .iter()
            .map(|(k, &s)| (k, s))
            .chain(first.map(|(s, k)| (k, s)))
    }
}

struct Mkf1Actor {
    name: String,
    rig: Vec<String>,
    map: Option<(u32, Vec<Option<usize>>)>,
}

/// MKF1 frames and MKD1 descriptions (SPEC section 7), each stream an actor's.
struct Mkf1Input {
    /// The `input.labels` file's labels (the same marker set for every stream).
    labels: Option<Vec<String>>,
    /// Each stream's latest description: marker set id and labels.
    descs: HashMap<u32, (u32, Vec<String>)>,
    /// The actor of each stream id (`stream_id = -1`: the first heard).
    claims: Claims<u32>,
    actors: Vec<Option<Mkf1Actor>>,
    /// More than one actor (messages then name the actor).
    many: bool,
    xyz: Vec<f32>,
}

impl Mkf1Input {
    fn slot_of(&mut self, stream: u32) -> Option<usize> {
        let (slot, first) = self.claims.slot_of(&stream)?;
        if first {
            self.map_stream(stream, slot);
        }
        Some(slot)
    }

    /// Gives `slot`'s actor the marker set of `stream` as now known (none if not).
    fn map_stream(&mut self, stream: u32, slot: usize) {
        let m = self.map_for(stream, slot);
        if let Some(a) = self.actors[slot].as_mut() {
            a.map = m;
        }
    }

    /// The marker set of `stream` in the rig order of `slot`'s actor, if known.
    fn map_for(&self, stream: u32, slot: usize) -> Option<(u32, Vec<Option<usize>>)> {
        let rig = &self.actors[slot].as_ref()?.rig;
        if let Some(l) = &self.labels {
            return Some((mkf1::marker_set_id(l), rig_index(l, rig)));
        }
        let (id, labels) = self.descs.get(&stream)?;
        Some((*id, rig_index(labels, rig)))
    }
}

impl Decode for Mkf1Input {
    fn roster(&mut self, roster: &[Arc<ActorView>]) {
        self.many = roster.len() > 1;
        self.actors.iter_mut().for_each(|a| *a = None);
        for v in roster {
            self.actors[v.slot] = Some(Mkf1Actor {
                name: v.name().to_string(),
                rig: v.markers.clone(),
                map: None,
            });
        }
        self.claims
            .set(roster.iter().map(|v| (v.cfg.stream_id, v.slot)));
        let streams: Vec<(u32, usize)> = self.claims.pairs().map(|(&k, s)| (k, s)).collect();
        for (stream, slot) in streams {
            self.map_stream(stream, slot);
        }
        if self.labels.is_some() {
            for v in roster {
                self.map_stream(0, v.slot);
            }
        }
    }

    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        out: &mut Frames,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> std::result::Result<(), (Reject, String)> {
        if d.starts_with(mkf1::MAGIC_DESC) {
            let desc =
                mkf1::decode_description(d).map_err(|r| (r, "an MKD1 description".to_string()))?;
            let changed = self
                .descs
                .get(&desc.stream_id)
                .is_none_or(|(id, _)| *id != desc.marker_set_id);
            if changed {
                self.descs
                    .insert(desc.stream_id, (desc.marker_set_id, desc.labels.clone()));
            }
            let Some(slot) = self.slot_of(desc.stream_id) else {
                return Ok(());
            };
            if changed {
                self.map_stream(desc.stream_id, slot);
            }
            if let Some(a) = self.actors[slot].as_ref() {
                let known = rig_index(&desc.labels, &a.rig)
                    .iter()
                    .filter(|x| x.is_some())
                    .count();
                if known < a.rig.len() {
                    let who = if self.many {
                        format!(" (actor {})", a.name)
                    } else {
                        String::new()
                    };
                    once.say(Note::PartialRig, || {
                        format!(
                            "stream {}{who} names {} markers, {known} of them the rig's {}",
                            desc.stream_id,
                            desc.labels.len(),
                            a.rig.len()
                        )
                    });
                }
            }
            return Ok(());
        }
        let h = mkf1::decode_frame(d, &mut self.xyz).map_err(|r| (r, "an MKF1 frame".into()))?;
        let Some(slot) = self.slot_of(h.stream_id) else {
            stats.unclaimed.fetch_add(1, Ordering::Relaxed);
            once.say(Note::Unclaimed, || {
                format!(
                    "frames of stream {}, which no actor claims, are ignored (counted as unclaimed; said for the first such stream)",
                    h.stream_id
                )
            });
            return Ok(());
        };
        let Some(a) = self.actors[slot].as_ref() else {
            return Ok(());
        };
        let Some((_, idx)) = a.map.as_ref().filter(|(id, _)| *id == h.marker_set_id) else {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            once.say(Note::BeforeLabels, || {
                "marker frames arrive before their labels (waiting for MKD1 or input.labels; counted as before-labels)".into()
            });
            return Ok(());
        };
        if h.marker_count != idx.len() {
            return Err((
                Reject::Count,
                format!(
                    "{} markers under a marker set of {} labels",
                    h.marker_count,
                    idx.len()
                ),
            ));
        }
        let m = a.rig.len();
        let frame = out.frame(slot);
        frame.xyz[..m * 3].fill(f32::NAN);
        for (k, r) in idx.iter().enumerate() {
            if let Some(r) = r {
                frame.xyz[3 * r..3 * r + 3].copy_from_slice(&self.xyz[3 * k..3 * k + 3]);
            }
        }
        frame.capture_us = h.capture_time_us;
        frame.transit_s = wall_transit(h.capture_time_us);
        out.done(slot, h.frame_number);
        Ok(())
    }
}

/// (model id, marker id) -> rig marker index.
type NatNetMap = HashMap<(u16, u16), usize>;

/// OptiTrack NatNet frames of data (and the server information that gives their version):
/// the labeled markers are one actor's (model 1, or `input.natnet_map`); each other actor takes
/// the asset (marker set) it names, its markers in the rig's order.
struct NatNetInput {
    version: super::natnet::Version,
    y_up: bool,
    maps: Arc<Maps>,
    /// The actor of the labeled markers: its slot, its rig's marker count, and (model id,
    /// marker id) -> rig marker index.
    actor: Option<(usize, usize, NatNetMap)>,
    /// The actors of assets: asset name, slot, the rig's marker count.
    assets: Vec<(String, usize, usize)>,
    /// The stream's timecode, its rate learnt.
    smpte: super::natnet::SmpteClock,
    /// Motive's command address (`input.natnet_server`); none = the frames' sender, port 1510.
    server: Option<SocketAddr>,
    /// The frequency of the frames' clocks, from the server-info message.
    clock_hz: Option<u64>,
    /// When the server was last asked for its server-info message.
    asked: Option<Instant>,
    /// Where to ask it now.
    ask: Option<SocketAddr>,
}

/// How often a NatNet server that has not answered is asked again for its server-info message.
const NATNET_ASK_EVERY: Duration = Duration::from_secs(5);

impl Decode for NatNetInput {
    fn reply(&mut self, out: &mut Vec<u8>) -> Option<SocketAddr> {
        let to = self.ask.take()?;
        out.clear();
        out.extend_from_slice(&super::natnet::encode_connect());
        Some(to)
    }

    fn roster(&mut self, roster: &[Arc<ActorView>]) {
        self.actor = roster
            .iter()
            .find(|v| v.cfg.natnet_asset.is_none())
            .map(|v| (v.slot, v.markers.len(), self.maps.natnet_table(&v.markers)));
        self.assets = roster
            .iter()
            .filter_map(|v| Some((v.cfg.natnet_asset.clone()?, v.slot, v.markers.len())))
            .collect();
    }

    fn decode(
        &mut self,
        d: &[u8],
        src: SocketAddr,
        out: &mut Frames,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> std::result::Result<(), (Reject, String)> {
        use super::natnet;
        if d.len() < 2 {
            return Err((Reject::Short, "shorter than a NatNet message id".into()));
        }
        let id = u16::from_le_bytes([d[0], d[1]]);
        if id == natnet::NAT_SERVERINFO {
            if let Ok(info) = natnet::decode_server_info(d) {
                self.version = info.version();
                let first = self.clock_hz.is_none();
                self.clock_hz = info.clock_hz.or(self.clock_hz);
                let v = info.app_version;
                let clock = match self.clock_hz {
                    Some(hz) if first => format!(
                        "; its frames' clocks count at {hz} Hz: capture-to-send age from the cameras' mid-exposure on"
                    ),
                    _ => String::new(),
                };
                tracing::info!(
                    "NatNet server {} {}.{}.{} speaks NatNet {}.{}{clock}",
                    info.app,
                    v[0],
                    v[1],
                    v[2],
                    self.version.0,
                    self.version.1
                );
            }
            return Ok(());
        }
        if id != natnet::NAT_FRAMEOFDATA {
            stats.unclaimed.fetch_add(1, Ordering::Relaxed);
            return Ok(());
        }
        let f = natnet::decode_frame(d, self.version)
            .map_err(|e| ((&e).into(), format!("a NatNet frame: {e}")))?;
        // Until the server has described itself, ask it (as Motive's own clients do).
        if self.clock_hz.is_none() && self.asked.is_none_or(|t| t.elapsed() >= NATNET_ASK_EVERY) {
            self.asked = Some(Instant::now());
            self.ask = Some(
                self.server
                    .unwrap_or(SocketAddr::new(src.ip(), natnet::COMMAND_PORT)),
            );
        }
        // Motive's own capture-to-send time (the network hop after it is not in it).
        let latency = self
            .clock_hz
            .and_then(|hz| natnet::capture_latency_s(&f, hz))
            .filter(|l| *l < 10.0)
            .unwrap_or(f64::NAN);
        // 0 means "unknown" to the pipeline: a stream whose clock starts at 0 starts at 1 us.
        let capture_us = ((f.timestamp.max(0.0) * 1e6) as u64).max(1);
        let timecode = self.smpte.read(f.timecode);
        let y_up = self.y_up;
        let stage = |p: [f32; 3]| {
            let p = p.map(|v| v * 1000.0);
            if y_up {
                [p[0], -p[2], p[1]]
            } else {
                p
            }
        };
        let mut taken = false;
        if let Some((slot, markers, map)) = &self.actor {
            let frame = out.frame(*slot);
            frame.xyz[..markers * 3].fill(f32::NAN);
            for m in &f.labeled_markers {
                match map.get(&(m.model_id, m.marker_id)) {
                    Some(&r) if !m.occluded() => {
                        frame.xyz[3 * r..3 * r + 3].copy_from_slice(&stage(m.pos));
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
            taken = true;
            finish(frame, capture_us, timecode, latency);
            out.done(*slot, f.frame as u32);
        }
        for (name, slot, markers) in &self.assets {
            let Some((_, pts)) = f.marker_sets.iter().find(|(n, _)| n == name) else {
                continue;
            };
            if pts.len() != *markers {
                once.say(Note::PartialRig, || {
                    format!(
                        "NatNet asset {name:?} has {} markers and the rig {markers}: the asset's markers are the rig's in order, so {}",
                        pts.len(),
                        if pts.len() < *markers {
                            format!("the rig's last {} are never seen", markers - pts.len())
                        } else {
                            format!("the asset's last {} are ignored", pts.len() - markers)
                        }
                    )
                });
            }
            let frame = out.frame(*slot);
            frame.xyz[..markers * 3].fill(f32::NAN);
            for (k, p) in pts.iter().take(*markers).enumerate() {
                // Motive sends an occluded marker of an asset at the origin.
                if p.iter().all(|v| v.is_finite()) && *p != [0.0; 3] {
                    frame.xyz[3 * k..3 * k + 3].copy_from_slice(&stage(*p));
                }
            }
            taken = true;
            finish(frame, capture_us, timecode, latency);
            out.done(*slot, f.frame as u32);
        }
        if !taken {
            stats.unclaimed.fetch_add(1, Ordering::Relaxed);
            once.say(Note::Unclaimed, || {
                let names: Vec<&str> = f.marker_sets.iter().map(|(n, _)| n.as_str()).collect();
                format!(
                    "NatNet frames carry no actor's asset (their assets: {}); ignored (counted as unclaimed)",
                    if names.is_empty() { "none".to_string() } else { names.join(", ") }
                )
            });
        }
        Ok(())
    }
}

/// The capture time, timecode and Motive's own capture-to-send time of a NatNet frame (NaN
/// until the server's info message has given its clocks' frequency: then the age is
/// receive-based).
fn finish(
    frame: &mut InFrame,
    capture_us: u64,
    timecode: Option<super::pipeline::Timecode>,
    latency_s: f64,
) {
    frame.capture_us = capture_us;
    frame.transit_s = latency_s;
    if let Some((tc, rate)) = timecode {
        frame.timecode = tc;
        frame.timecode_rate = rate;
    }
}

/// Live Link Face packets (Epic's iPhone app): each subject an actor's, its ARKit weights and
/// head angles the frame. The packets' frame times are not used for order or timing: senders'
/// counters are not dependable (pylivelinkface's, from the wall clock, step back every few
/// frames) and the phone's clock is not this machine's, so frames are numbered in arrival
/// order and timed by arrival.
#[derive(Default)]
struct LiveLinkInput {
    /// The actor of each subject (no `livelink_subject`: the first heard).
    claims: Claims<String>,
    /// Frames numbered so far, per slot.
    count: HashMap<usize, u32>,
}

impl Decode for LiveLinkInput {
    fn roster(&mut self, roster: &[Arc<ActorView>]) {
        let subjects = roster
            .iter()
            .map(|v| (v.cfg.livelink_subject.clone(), v.slot));
        self.claims.set(subjects);
        self.count
            .retain(|slot, _| roster.iter().any(|v| v.slot == *slot));
    }

    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        out: &mut Frames,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> std::result::Result<(), (Reject, String)> {
        use super::livelink;
        let p = livelink::decode(d)
            .map_err(|(r, what)| (r, format!("a Live Link Face packet: {what}")))?;
        let Some((slot, _)) = self.claims.slot_of(p.subject) else {
            stats.unclaimed.fetch_add(1, Ordering::Relaxed);
            once.say(Note::Unclaimed, || {
                format!(
                    "Live Link Face subject {:?} is no actor's; its frames are ignored (counted as unclaimed; said for the first such subject)",
                    p.subject
                )
            });
            return Ok(());
        };
        let frame = out.frame(slot);
        let c = crate::shapes::COUNT;
        frame.xyz[..c + 3].copy_from_slice(&p.values[..c + 3]);
        // An ARKit weight is 0..1; the app sends no other. One past it is cut to it (added
        // to, the expression would otherwise start from beyond a full shape), and named.
        let mut past = None;
        for (k, w) in frame.xyz[..c].iter_mut().enumerate() {
            if !(0.0..=1.0).contains(w) {
                past.get_or_insert((k, *w));
                *w = w.clamp(0.0, 1.0);
            }
        }
        if let Some((k, w)) = past {
            stats.out_of_range.fetch_add(1, Ordering::Relaxed);
            once.say(Note::OutOfRange, || {
                format!(
                    "Live Link Face subject {:?} sends {} = {w}, outside 0..1: such weights are cut to 0..1 (packets counted as out-of-range; said once)",
                    p.subject,
                    livelink::value_name(k)
                )
            });
        }
        frame.xyz[c + 3..super::pipeline::WEIGHTS_IN].fill(0.0);
        frame.capture_us = 0;
        frame.transit_s = f64::NAN;
        let n = self.count.entry(slot).or_insert(0);
        *n = n.wrapping_add(1);
        out.done(slot, *n);
        Ok(())
    }
}

/// The Vicon marker table: (subject, marker) -> rig index; `None` subject = any.
type ViconMap = Vec<(Option<String>, String, usize)>;

/// An actor on Vicon input: its subject (none = any), its table and its rig.
struct ViconActor {
    slot: usize,
    subject: Option<String>,
    map: ViconMap,
    rig: Vec<String>,
}

/// Vicon DataStream packets, from the TCP stream or one per datagram; each subject an actor's.
struct ViconInput {
    dec: vicon::Decoder,
    maps: Arc<Maps>,
    actors: Vec<ViconActor>,
}

impl ViconInput {
    fn new(maps: Arc<Maps>) -> Self {
        ViconInput {
            dec: vicon::Decoder::new(),
            maps,
            actors: Vec::new(),
        }
    }
}

impl Decode for ViconInput {
    fn roster(&mut self, roster: &[Arc<ActorView>]) {
        self.actors = roster
            .iter()
            .map(|v| ViconActor {
                slot: v.slot,
                subject: v.cfg.vicon_subject.clone(),
                map: self.maps.vicon_table(&v.markers),
                rig: v.markers.clone(),
            })
            .collect();
    }

    fn decode(
        &mut self,
        d: &[u8],
        _src: SocketAddr,
        out: &mut Frames,
        stats: &Stats,
        once: &mut Once<Note>,
    ) -> std::result::Result<(), (Reject, String)> {
        let f = match self.dec.feed(d) {
            Ok(Some(f)) => f,
            Ok(None) => return Ok(()),
            Err(e) => return Err(((&e).into(), format!("a Vicon packet: {e}"))),
        };
        if !self.dec.has_subjects() {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            once.say(Note::NoSubjects, || {
                "Vicon: waiting for the subject table (frames before it count as before-labels)"
                    .into()
            });
            return Ok(());
        }
        if self.actors.iter().all(|a| a.subject.is_some()) {
            for s in &f.subjects {
                if !self
                    .actors
                    .iter()
                    .any(|a| a.subject.as_deref() == Some(s.name.as_str()))
                {
                    stats.unclaimed.fetch_add(1, Ordering::Relaxed);
                    once.say(Note::Unclaimed, || {
                        format!("Vicon subject {:?} is no actor's; its frames are ignored (counted as unclaimed; said for the first such subject)", s.name)
                    });
                }
            }
        }
        let rate = f.rate_hz.unwrap_or(120.0);
        // 0 means "unknown" to the pipeline (its frames would be timed by arrival), and frame
        // 0's time is 0: the stream's clock starts at 1 us instead, so every frame is on one
        // clock.
        let capture_us = ((f.frame_id as f64 * 1e6 / rate) as u64).max(1);
        for a in &self.actors {
            let mine = |name: &str| a.subject.as_deref().is_none_or(|s| s == name);
            if !f.subjects.iter().any(|s| mine(&s.name)) {
                continue;
            }
            let frame = out.frame(a.slot);
            frame.xyz[..a.rig.len() * 3].fill(f32::NAN);
            let mut matched = 0;
            for s in f.subjects.iter().filter(|s| mine(&s.name)) {
                for (name, pos) in &s.markers {
                    if let Some(&(_, _, r)) = a
                        .map
                        .iter()
                        .find(|(sub, m, _)| m == name && sub.as_ref().is_none_or(|x| *x == s.name))
                    {
                        matched += 1;
                        let Some(p) = pos else { continue };
                        let q = if f.y_up { [p[0], -p[2], p[1]] } else { *p };
                        for k in 0..3 {
                            frame.xyz[3 * r + k] = q[k] as f32;
                        }
                    }
                }
            }
            if matched == 0
                && f.subjects
                    .iter()
                    .any(|s| mine(&s.name) && !s.markers.is_empty())
            {
                once.say(Note::NoRigMarker, || unmatched(&f, &a.rig));
            }
            frame.capture_us = capture_us;
            if let Some((tc, rate)) = f.timecode {
                frame.timecode = tc;
                frame.timecode_rate = rate;
            }
            // The server's own figure, capture to its send (the network hop after it is not
            // in it: well under a millisecond on a stage's switch).
            frame.transit_s = f
                .latency_s
                .filter(|l| (0.0..10.0).contains(l))
                .unwrap_or(f64::NAN);
            out.done(a.slot, f.frame_id);
        }
        Ok(())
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

/// How long a Vicon server that has been streaming may send nothing before the client
/// takes the connection for dead (a server stalled, or a half-open connection whose far end
/// is gone), closes it and connects again: 1 s is 30 frames at the slowest capture rate.
const VICON_SILENCE: Duration = Duration::from_secs(1);

/// The Vicon DataStream client: connects to `server` (again, with backoff, when it refuses,
/// goes away, sends nothing for 3 s after connecting, or stops for [`VICON_SILENCE`] once
/// streaming), asks for the object types expressd needs, and hands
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
        let mut streaming = false;
        loop {
            let quiet = if streaming {
                VICON_SILENCE
            } else {
                Duration::from_secs(3)
            };
            let n = tokio::select! {
                r = tokio::time::timeout(quiet, sock.read(&mut tmp)) => match r {
                    Ok(Ok(0)) | Ok(Err(_)) => {
                        ingest.once.say(Note::Gone, || format!("Vicon server {server} went away; reconnecting"));
                        continue 'connect;
                    }
                    Ok(Ok(n)) => n,
                    Err(_) if streaming => {
                        ingest.stats.reconnects.fetch_add(1, Ordering::Relaxed);
                        ingest.once.say(Note::Stalled, || format!("Vicon server {server} stopped sending for {} s with its connection open; closing it and connecting again (counted as reconnects)", VICON_SILENCE.as_secs_f64()));
                        continue 'connect;
                    }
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
                ingest.refresh(&mut dec, false);
                ingest.packet(&mut dec, &p, peer, session);
                streaming |= requested;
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
/// skipped): each line's number, its fields. Every label must be a marker of one of `rigs`.
/// `form` names the fields for the error a line of another shape gets.
fn map_lines(
    path: &std::path::Path,
    rigs: &[&[String]],
    form: &str,
) -> Result<Vec<(usize, String, String, String)>> {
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
        if !rigs.iter().any(|r| r.iter().any(|l| l == f[2])) {
            return Err(Error::input(
                path,
                &place,
                format!("{:?} is not a rig marker", f[2]),
            ));
        }
        out.push((i + 1, f[0].to_string(), f[1].to_string(), f[2].to_string()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::{next_datagram, Claims};
    use std::time::Duration;

    #[test]
    fn the_first_stream_heard_is_the_unnamed_actors_until_the_roster_moves_it() {
        let mut c = Claims::<String>::default();
        // Slot 0 claims "ana"; slot 1 takes the first other subject heard.
        c.set([(Some("ana".to_string()), 0), (None, 1)].into_iter());
        assert_eq!(c.slot_of("ana"), Some((0, false)));
        assert_eq!(c.slot_of("x"), Some((1, true)));
        assert_eq!(c.slot_of("x"), Some((1, false)));
        assert_eq!(c.slot_of("y"), None);
        // The same roster again keeps "x" with slot 1.
        c.set([(Some("ana".to_string()), 0), (None, 1)].into_iter());
        assert_eq!(c.slot_of("y"), None);
        // An actor that claims "x" takes it, and the next subject heard is slot 1's.
        c.set([(Some("x".to_string()), 2), (None, 1)].into_iter());
        assert_eq!(c.slot_of("x"), Some((2, false)));
        assert_eq!(c.slot_of("y"), Some((1, true)));
        // Another actor becoming the unnamed one starts again from the next heard.
        c.set([(None, 3)].into_iter());
        assert_eq!(c.slot_of("z"), Some((3, true)));
        let mut pairs: Vec<_> = c.pairs().map(|(k, s)| (k.clone(), s)).collect();
        pairs.sort();
        assert_eq!(pairs, [("z".to_string(), 3)]);
    }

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
