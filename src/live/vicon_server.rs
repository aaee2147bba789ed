//! A fake Vicon DataStream server, written from `shared/VICON.md` with its own encoder (kept
//! apart from the decoder in [`super::vicon`], so the tests check one against the other):
//! sends ObjectEnums, honours the client's request set, pushes frames from a take at its
//! rate, re-sends statics on a schedule and marks them "unchanged" in between, omits records
//! of occluded markers, echoes Ping, and can drop the connection. `expressd replay --format
//! vicon` serves a take with it.

use super::vicon::ids;
use crate::formats::Take;
use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Types the fake server offers.
pub const OFFERED: [u32; 8] = [
    ids::STREAM_INFO,
    ids::SUBJECT_INFO,
    ids::FRAME_INFO,
    ids::LABELED_RECONS,
    ids::TIMECODE,
    ids::LATENCY_INFO,
    ids::APPLICATION_INFO,
    ids::CONTENTS,
];

/// Fake-server settings.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Subject name.
    pub subject: String,
    /// Re-send statics every this many frames (otherwise "unchanged").
    pub statics_every: u64,
    /// Drop the connection after this many frames.
    pub drop_after: Option<u64>,
    /// Start again at the end of the take.
    pub looping: bool,
    /// Playback speed.
    pub speed: f64,
    /// Rename marker `k` to this from frame `at` on (a SubjectInfo change mid-stream).
    pub rename: Option<(u64, usize, String)>,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            subject: "Face".into(),
            statics_every: 120,
            drop_after: None,
            looping: false,
            speed: 1.0,
            rename: None,
        }
    }
}

fn obj(out: &mut Vec<u8>, t: u32, payload: &[u8]) {
    out.extend_from_slice(&t.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
}

fn packet(objects: &[u8]) -> Vec<u8> {
    let mut p = Vec::with_capacity(objects.len() + 8);
    p.extend_from_slice(&super::vicon::MAGIC.to_le_bytes());
    p.extend_from_slice(&(objects.len() as u32).to_le_bytes());
    p.extend_from_slice(objects);
    p
}

fn set(items: &[u32]) -> Vec<u8> {
    let mut v: Vec<u32> = items.to_vec();
    v.sort_unstable();
    v.dedup();
    let mut out = (v.len() as u32).to_le_bytes().to_vec();
    for i in v {
        out.extend_from_slice(&i.to_le_bytes());
    }
    out
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// An ObjectEnums packet.
pub fn object_enums(types: &[u32]) -> Vec<u8> {
    let mut o = Vec::new();
    obj(&mut o, ids::OBJECT_ENUMS, &set(types));
    packet(&o)
}

/// A Ping packet.
pub fn ping(v: u64) -> Vec<u8> {
    let mut o = Vec::new();
    obj(&mut o, ids::PING, &v.to_le_bytes());
    packet(&o)
}

fn subject_info(id: u32, name: &str, markers: &[String]) -> Vec<u8> {
    let mut p = id.to_le_bytes().to_vec();
    string(&mut p, name);
    p.extend_from_slice(&1u32.to_le_bytes());
    p.extend_from_slice(&0u32.to_le_bytes());
    p.extend_from_slice(&1u32.to_le_bytes());
    for v in [-1f32, -1.0, -1.0, 1.0, 1.0, 1.0] {
        p.extend_from_slice(&v.to_le_bytes());
    }
    string(&mut p, "Head");
    p.extend_from_slice(&(markers.len() as u32).to_le_bytes());
    for (k, m) in markers.iter().enumerate() {
        p.extend_from_slice(&(k as u32 + 1).to_le_bytes());
        string(&mut p, m);
    }
    p.extend_from_slice(&(markers.len() as u32).to_le_bytes());
    for k in 0..markers.len() {
        p.extend_from_slice(&(k as u32 + 1).to_le_bytes());
        p.extend_from_slice(&1u32.to_le_bytes());
    }
    p
}

/// One frame's packet: Contents first, then the wanted objects.
#[allow(clippy::too_many_arguments)]
pub fn frame_packet(
    wants: &BTreeSet<u32>,
    frame_id: u32,
    rate: f64,
    subject: &str,
    labels: &[String],
    xyz: &[f32],
    statics: bool,
    ping: Option<u64>,
    latency_s: Option<f64>,
) -> Vec<u8> {
    let mut body = Vec::new();
    let mut contents: Vec<(u32, u32)> = Vec::new();
    let mut unchanged = Vec::new();
    let want = |t: u32| wants.contains(&t);
    if want(ids::STREAM_INFO) {
        contents.push((ids::STREAM_INFO, 1));
        if statics {
            obj(
                &mut body,
                ids::STREAM_INFO,
                &((135e6 / rate).round() as i64).to_le_bytes(),
            );
        } else {
            unchanged.push(ids::STREAM_INFO);
        }
    }
    if want(ids::APPLICATION_INFO) {
        contents.push((ids::APPLICATION_INFO, 1));
        if statics {
            obj(&mut body, ids::APPLICATION_INFO, &[0]);
        } else {
            unchanged.push(ids::APPLICATION_INFO);
        }
    }
    if want(ids::SUBJECT_INFO) {
        contents.push((ids::SUBJECT_INFO, 1));
        if statics {
            obj(
                &mut body,
                ids::SUBJECT_INFO,
                &subject_info(1, subject, labels),
            );
        } else {
            unchanged.push(ids::SUBJECT_INFO);
        }
    }
    if want(ids::FRAME_INFO) {
        contents.push((ids::FRAME_INFO, 1));
        obj(&mut body, ids::FRAME_INFO, &frame_id.to_le_bytes());
    }
    if want(ids::TIMECODE) {
        contents.push((ids::TIMECODE, 1));
        // Film timecode (standard 3) from 10:00:00:00, as every replay sends.
        let [h, m, s, f, sub, per] = super::replay::film_timecode(frame_id as u64, rate);
        let mut tc = vec![h as u8, m as u8, s as u8, f as u8];
        tc.extend_from_slice(&(sub as u16).to_le_bytes());
        tc.extend_from_slice(&(per as u16).to_le_bytes());
        tc.extend_from_slice(&3u32.to_le_bytes());
        tc.extend_from_slice(&0u32.to_le_bytes());
        tc.push(0);
        obj(&mut body, ids::TIMECODE, &tc);
    }
    if let Some(l) = latency_s.filter(|_| want(ids::LATENCY_INFO)) {
        // One stage: how late the frame leaves after its instant on the take's schedule.
        contents.push((ids::LATENCY_INFO, 1));
        let mut v = 1u32.to_le_bytes().to_vec();
        string(&mut v, "Replay");
        v.extend_from_slice(&l.to_le_bytes());
        obj(&mut body, ids::LATENCY_INFO, &v);
    }
    if want(ids::LABELED_RECONS) {
        contents.push((ids::LABELED_RECONS, 1));
        let mut r = Vec::new();
        let visible: Vec<usize> = (0..labels.len())
            .filter(|&k| xyz[3 * k].is_finite())
            .collect();
        r.extend_from_slice(&(visible.len() as u32).to_le_bytes());
        for k in visible {
            r.extend_from_slice(&1u32.to_le_bytes());
            r.extend_from_slice(&(k as u32 + 1).to_le_bytes());
            r.extend_from_slice(&7.0f64.to_le_bytes());
            for a in 0..3 {
                r.extend_from_slice(&(xyz[3 * k + a] as f64).to_le_bytes());
            }
            r.extend_from_slice(&[0u8; 72]);
            r.extend_from_slice(&(k as u32 + 100).to_le_bytes());
        }
        obj(&mut body, ids::LABELED_RECONS, &r);
    }
    if let Some(p) = ping {
        obj(&mut body, ids::PING, &p.to_le_bytes());
    }
    let mut c = (contents.len() as u32).to_le_bytes().to_vec();
    for (t, n) in &contents {
        c.extend_from_slice(&t.to_le_bytes());
        c.extend_from_slice(&n.to_le_bytes());
    }
    c.extend_from_slice(&set(&unchanged));
    let mut all = Vec::new();
    obj(&mut all, ids::CONTENTS, &c);
    all.extend_from_slice(&body);
    packet(&all)
}

/// Serves `take` to one client on `stream`; returns frames sent.
pub fn serve_client(
    mut stream: TcpStream,
    take: &Take,
    opts: &ServerOptions,
    stop: &AtomicBool,
    start_frame: u64,
) -> std::io::Result<u64> {
    stream.set_nodelay(true)?;
    stream.write_all(&object_enums(&OFFERED))?;
    // Waiting for the client's request, reads block up to 5 ms; while streaming they do not
    // block at all (a socket's read timeout is counted in the kernel's ticks, 4 ms here, and
    // waiting that long between frames held a 120 Hz take to 84-116 frames a second).
    stream.set_read_timeout(Some(Duration::from_millis(5)))?;
    let mut wants: BTreeSet<u32> = BTreeSet::new();
    let mut push = false;
    let mut buf = Vec::new();
    let mut tmp = [0u8; 4096];
    let mut pings: Vec<u64> = Vec::new();
    let read_client = |stream: &mut TcpStream,
                       buf: &mut Vec<u8>,
                       tmp: &mut [u8],
                       wants: &mut BTreeSet<u32>,
                       push: &mut bool,
                       pings: &mut Vec<u64>|
     -> std::io::Result<bool> {
        match stream.read(tmp) {
            Ok(0) => return Ok(false),
            Ok(n) => buf.extend_from_slice(&tmp[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
        while let Ok(Some(n)) = super::vicon::packet_len(buf) {
            let p: Vec<u8> = buf.drain(..n).collect();
            if let Ok(objects) = super::vicon::split_packet(&p) {
                for (t, payload) in objects {
                    match t {
                        ids::OBJECT_ENUMS => {
                            if let Ok(s) = super::vicon::decode_set(payload) {
                                *wants = s.into_iter().filter(|t| OFFERED.contains(t)).collect();
                                wants.insert(ids::CONTENTS);
                            }
                        }
                        ids::REQUEST_FRAME => *push = payload.first() == Some(&1),
                        ids::PING if payload.len() == 8 => {
                            pings.push(u64::from_le_bytes(payload.try_into().unwrap_or([0; 8])))
                        }
                        _ => {}
                    }
                }
            }
        }
        Ok(true)
    };
    let t0 = Instant::now();
    while !push {
        if stop.load(Ordering::Relaxed) || t0.elapsed() > Duration::from_secs(10) {
            return Ok(0);
        }
        if !read_client(
            &mut stream,
            &mut buf,
            &mut tmp,
            &mut wants,
            &mut push,
            &mut pings,
        )? {
            return Ok(0);
        }
    }
    let period = 1.0 / (take.rate_hz * opts.speed);
    let start = Instant::now();
    let mut labels = take.labels.clone();
    let mut sent = 0u64;
    let mut k = start_frame;
    loop {
        if stop.load(Ordering::Relaxed) || opts.drop_after.is_some_and(|d| sent >= d) {
            break;
        }
        let f = (k % take.frames() as u64) as usize;
        if k > start_frame && f == 0 && !opts.looping {
            break;
        }
        let due = Duration::from_secs_f64(sent as f64 * period);
        if let Some(w) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(w);
        }
        // What the client sent since the last frame, without waiting (writes still block).
        stream.set_nonblocking(true)?;
        let open = read_client(
            &mut stream,
            &mut buf,
            &mut tmp,
            &mut wants,
            &mut push,
            &mut pings,
        );
        stream.set_nonblocking(false)?;
        if !open? {
            break;
        }
        let mut statics = sent % opts.statics_every.max(1) == 0;
        if let Some((at, m, name)) = &opts.rename {
            if sent == *at {
                labels[*m] = name.clone();
                statics = true;
            }
        }
        let p = frame_packet(
            &wants,
            k as u32,
            take.rate_hz,
            &opts.subject,
            &labels,
            take.frame(f),
            statics,
            pings.pop(),
            Some(start.elapsed().saturating_sub(due).as_secs_f64()),
        );
        if stream.write_all(&p).is_err() {
            break;
        }
        sent += 1;
        k += 1;
    }
    Ok(sent)
}

/// Serves a take to clients on `listener`, one after another, until the take ends (or forever
/// with `looping`) or `stop`.
pub fn serve(
    listener: TcpListener,
    take: &Take,
    opts: &ServerOptions,
    stop: &AtomicBool,
) -> std::io::Result<u64> {
    listener.set_nonblocking(true)?;
    let mut total = 0;
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((s, peer)) => {
                match s
                    .set_nonblocking(false)
                    .and_then(|_| serve_client(s, take, opts, stop, total))
                {
                    Ok(n) => total += n,
                    // A client that went away mid-stream (its connection reset, as when a
                    // daemon stops with frames unread) ends only its own stream: the server
                    // waits for the next one.
                    Err(e) => {
                        tracing::warn!("Vicon client {peer}: {e}; waiting for the next client")
                    }
                }
                if !opts.looping && total as usize >= take.frames() {
                    break;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(10))
            }
            Err(e) => return Err(e),
        }
    }
    Ok(total)
}
