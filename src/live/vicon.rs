//! Vicon DataStream ("CGStream") packets, decoded from bytes apart from any socket, from the
//! facts in `shared/VICON.md` (read from the MIT-licensed SDK source and checked against Vicon's
//! own client; never the SDK itself). What was verified: the objects listed there, and the
//! golden session in `shared/data/vicon`. Not verified: how a real Shogun/Nexus server orders
//! objects or re-sends statics.
//!
//! `packet := u32 0x1A2B0001, u32 length, object*`; `object := u32 type, u32 length, payload`.
//! Unknown objects and trailing bytes are skipped by length; lengths are capped. Objects fall
//! into a static group (StreamInfo, ApplicationInfo, SubjectInfo, SubjectHealth, ObjectQuality)
//! and a dynamic one (FrameInfo, Timecode, LatencyInfo, LabeledRecons, UnlabeledRecons,
//! FrameRateInfo): a packet without objects of a group keeps the group's previous values; a
//! packet with some starts it afresh, except for the types in Contents' "unchanged" set.
//! A frame's markers are each subject's marker list joined with LabeledRecons on (subject,
//! marker); a marker with no record is occluded.

use std::collections::{BTreeMap, BTreeSet};

/// First u32 of every packet.
pub const MAGIC: u32 = 0x1A2B_0001;
/// Longest packet accepted, bytes.
pub const MAX_PACKET: usize = 8 << 20;

/// Object type ids.
#[allow(missing_docs)]
pub mod ids {
    pub const OBJECT_ENUMS: u32 = 100_001;
    pub const REQUEST_FRAME: u32 = 100_002;
    pub const KEEP_ALIVE: u32 = 100_003;
    pub const CONTENTS: u32 = 100_004;
    pub const START_MULTICAST: u32 = 100_005;
    pub const STOP_MULTICAST: u32 = 100_006;
    pub const FILTER: u32 = 100_007;
    pub const REQUEST_NEXT_FRAME: u32 = 100_008;
    pub const STREAM_INFO: u32 = 1;
    pub const SUBJECT_INFO: u32 = 2;
    pub const FRAME_INFO: u32 = 5;
    pub const LABELED_RECONS: u32 = 6;
    pub const UNLABELED_RECONS: u32 = 7;
    pub const TIMECODE: u32 = 23;
    pub const LATENCY_INFO: u32 = 26;
    pub const SUBJECT_HEALTH: u32 = 29;
    pub const HARDWARE_FRAME_INFO: u32 = 36;
    pub const APPLICATION_INFO: u32 = 37;
    pub const FRAME_RATE_INFO: u32 = 39;
    pub const OBJECT_QUALITY: u32 = 40;
    pub const PING: u32 = 42;
}

/// What expressd asks a server for (VICON.md), intersected with what it offers.
pub const REQUEST_SET: [u32; 8] = [
    ids::CONTENTS,
    ids::STREAM_INFO,
    ids::SUBJECT_INFO,
    ids::FRAME_INFO,
    ids::LABELED_RECONS,
    ids::APPLICATION_INFO,
    ids::TIMECODE,
    ids::LATENCY_INFO,
];
/// Types without which expressd cannot work.
pub const REQUIRED: [u32; 4] = [
    ids::STREAM_INFO,
    ids::SUBJECT_INFO,
    ids::FRAME_INFO,
    ids::LABELED_RECONS,
];

const STATIC: [u32; 5] = [
    ids::STREAM_INFO,
    ids::APPLICATION_INFO,
    ids::SUBJECT_INFO,
    ids::SUBJECT_HEALTH,
    ids::OBJECT_QUALITY,
];
const DYNAMIC: [u32; 6] = [
    ids::FRAME_INFO,
    ids::TIMECODE,
    ids::LATENCY_INFO,
    ids::LABELED_RECONS,
    ids::UNLABELED_RECONS,
    ids::FRAME_RATE_INFO,
];

/// Why a packet was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ViconError {
    /// The first u32 is not 0x1A2B0001: not a Vicon server (often a wrong port).
    Magic(u32),
    /// Length past the cap.
    TooLong(usize),
    /// The packet ends inside a field.
    Truncated(&'static str),
    /// StreamInfo's frame period is zero or negative.
    ZeroPeriod,
}

impl std::fmt::Display for ViconError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ViconError::Magic(m) => write!(f, "first word {m:#010x} is not 0x1a2b0001: not a Vicon DataStream server (wrong port?)"),
            ViconError::TooLong(n) => write!(f, "packet length {n} exceeds {MAX_PACKET}"),
            ViconError::Truncated(w) => write!(f, "packet ends inside {w}"),
            ViconError::ZeroPeriod => write!(f, "StreamInfo gives a frame period of zero"),
        }
    }
}

/// One packet's objects: (type, payload).
pub fn split_packet(p: &[u8]) -> Result<Vec<(u32, &[u8])>, ViconError> {
    let mut r = Rd { b: p, at: 0 };
    let magic = r.u32("the magic")?;
    if magic != MAGIC {
        return Err(ViconError::Magic(magic));
    }
    let len = r.u32("the packet length")? as usize;
    if len > MAX_PACKET {
        return Err(ViconError::TooLong(len));
    }
    let body = p
        .get(8..8 + len)
        .ok_or(ViconError::Truncated("the packet body"))?;
    let mut r = Rd { b: body, at: 0 };
    let mut out = Vec::new();
    while r.left() >= 8 {
        let t = r.u32("an object type")?;
        let n = r.u32("an object length")? as usize;
        out.push((t, r.take(n, "an object payload")?));
    }
    Ok(out)
}

/// Bytes of a whole packet at the front of `buf`, if it has arrived (for TCP streams).
pub fn packet_len(buf: &[u8]) -> Result<Option<usize>, ViconError> {
    if buf.len() < 8 {
        return Ok(None);
    }
    let magic = u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]);
    if magic != MAGIC {
        return Err(ViconError::Magic(magic));
    }
    let len = u32::from_le_bytes([buf[4], buf[5], buf[6], buf[7]]) as usize;
    if len > MAX_PACKET {
        return Err(ViconError::TooLong(len));
    }
    Ok((buf.len() >= 8 + len).then_some(8 + len))
}

struct Rd<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Rd<'a> {
    fn left(&self) -> usize {
        self.b.len().saturating_sub(self.at)
    }
    fn take(&mut self, n: usize, w: &'static str) -> Result<&'a [u8], ViconError> {
        if n > self.left() {
            return Err(ViconError::Truncated(w));
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, w: &'static str) -> Result<u8, ViconError> {
        Ok(self.take(1, w)?[0])
    }
    fn u16(&mut self, w: &'static str) -> Result<u16, ViconError> {
        let s = self.take(2, w)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self, w: &'static str) -> Result<u32, ViconError> {
        let s = self.take(4, w)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn i64(&mut self, w: &'static str) -> Result<i64, ViconError> {
        let s = self.take(8, w)?;
        Ok(i64::from_le_bytes([
            s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7],
        ]))
    }
    fn f64(&mut self, w: &'static str) -> Result<f64, ViconError> {
        Ok(f64::from_bits(self.i64(w)? as u64))
    }
    fn string(&mut self, w: &'static str) -> Result<String, ViconError> {
        let n = self.u32(w)? as usize;
        Ok(String::from_utf8_lossy(self.take(n, w)?).into_owned())
    }
    /// A count, capped by the bytes left at `min` bytes per item.
    fn count(&mut self, min: usize, w: &'static str) -> Result<usize, ViconError> {
        let n = self.u32(w)? as usize;
        if n.saturating_mul(min.max(1)) > self.left() {
            return Err(ViconError::Truncated(w));
        }
        Ok(n)
    }
}

/// Decodes a set<u32> (ObjectEnums).
pub fn decode_set(p: &[u8]) -> Result<BTreeSet<u32>, ViconError> {
    let mut r = Rd { b: p, at: 0 };
    let n = r.count(4, "a set")?;
    (0..n).map(|_| r.u32("a set item")).collect()
}

/// A subject's description.
#[derive(Debug, Clone, PartialEq)]
pub struct Subject {
    /// Subject id.
    pub id: u32,
    /// Name.
    pub name: String,
    /// Segment names.
    pub segments: Vec<String>,
    /// Markers (id, name), in the subject's order.
    pub markers: Vec<(u32, String)>,
}

fn decode_subject(p: &[u8]) -> Result<Subject, ViconError> {
    let mut r = Rd { b: p, at: 0 };
    let id = r.u32("a subject id")?;
    let name = r.string("a subject name")?;
    let ns = r.count(36, "segments")?;
    let mut segments = Vec::with_capacity(ns);
    for _ in 0..ns {
        r.u32("a segment parent")?;
        r.u32("a segment id")?;
        r.take(24, "segment bounds")?;
        segments.push(r.string("a segment name")?);
    }
    let nm = r.count(8, "markers")?;
    let mut markers = Vec::with_capacity(nm);
    for _ in 0..nm {
        let mid = r.u32("a marker id")?;
        markers.push((mid, r.string("a marker name")?));
    }
    let na = r.count(8, "attachments")?;
    r.take(na * 8, "attachments")?;
    Ok(Subject {
        id,
        name,
        segments,
        markers,
    })
}

/// A subject's markers in one frame: name and position (mm), `None` = occluded.
#[derive(Debug, Clone, PartialEq)]
pub struct SubjectFrame {
    /// Subject name.
    pub name: String,
    /// Markers in the subject's order.
    pub markers: Vec<(String, Option<[f64; 3]>)>,
}

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Frame id (SDK-based tools show id + 1).
    pub frame_id: u32,
    /// Rate from StreamInfo, Hz (`None` until it arrives).
    pub rate_hz: Option<f64>,
    /// Y-up (ApplicationInfo 1) rather than Z-up; positions are as sent.
    pub y_up: bool,
    /// Subjects.
    pub subjects: Vec<SubjectFrame>,
    /// LatencyInfo's total: capture to the server's send, seconds (when the server sends it).
    pub latency_s: Option<f64>,
    /// The Timecode, counted in frames since midnight at its standard's rate (with the
    /// subframes as a fraction), and that rate (numerator, denominator); `None` when the
    /// server sends none (or standard "none").
    pub timecode: Option<super::pipeline::Timecode>,
}

/// The frame rate (numerator, denominator) and whether frames drop, of a Vicon timecode
/// standard: 0 PAL, 1 NTSC, 2 NTSC drop-frame, 3 film, 4 NTSC film, 5 ATSC.
fn timecode_standard(standard: u32) -> Option<((i32, i32), bool)> {
    Some(match standard {
        0 => ((25, 1), false),
        1 => ((30000, 1001), false),
        2 => ((30000, 1001), true),
        3 => ((24, 1), false),
        4 => ((24000, 1001), false),
        5 => ((30, 1), false),
        _ => return None,
    })
}

/// A Timecode object's frames since midnight (with the subframe fraction) and rate.
fn decode_timecode(p: &[u8]) -> Result<Option<super::pipeline::Timecode>, ViconError> {
    let mut r = Rd { b: p, at: 0 };
    let (h, m, s, f) = (
        r.u8("Timecode")? as u64,
        r.u8("Timecode")? as u64,
        r.u8("Timecode")? as u64,
        r.u8("Timecode")? as u64,
    );
    let sub = r.u16("Timecode")? as f64;
    let per = r.u16("Timecode")? as f64;
    let standard = r.u32("Timecode")?;
    let Some((rate, drop)) = timecode_standard(standard) else {
        return Ok(None);
    };
    if h > 23 || m > 59 || s > 59 {
        return Ok(None);
    }
    let nominal = (rate.0 as f64 / rate.1 as f64).round() as u64;
    let minutes = h * 60 + m;
    let mut frames = (minutes * 60 + s) * nominal + f;
    if drop {
        // Drop-frame counting skips frame numbers 0 and 1 each minute, except every tenth.
        frames -= 2 * (minutes - minutes / 10);
    }
    let frac = if per > 0.0 { (sub / per).min(1.0) } else { 0.0 };
    Ok(Some((frames as f64 + frac, rate)))
}

/// Decoder state across packets (statics and dynamics carried forward by the frame rules).
#[derive(Debug, Clone, Default)]
pub struct Decoder {
    statics: BTreeMap<u32, Vec<Vec<u8>>>,
    dynamics: BTreeMap<u32, Vec<Vec<u8>>>,
    /// Pings the server echoed.
    pub pings: Vec<u64>,
    /// The server's ObjectEnums, once seen.
    pub offered: Option<BTreeSet<u32>>,
}

impl Decoder {
    /// A fresh decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether a subject table has arrived.
    pub fn has_subjects(&self) -> bool {
        self.statics
            .get(&ids::SUBJECT_INFO)
            .is_some_and(|v| !v.is_empty())
    }

    /// Feeds one packet; returns the frame it completes, if it carries one.
    pub fn feed(&mut self, packet: &[u8]) -> Result<Option<Frame>, ViconError> {
        let objects = split_packet(packet)?;
        let mut unchanged = BTreeSet::new();
        let mut has_contents = false;
        let mut fresh_static: BTreeMap<u32, Vec<Vec<u8>>> = BTreeMap::new();
        let mut fresh_dynamic: BTreeMap<u32, Vec<Vec<u8>>> = BTreeMap::new();
        for (t, p) in &objects {
            match *t {
                ids::OBJECT_ENUMS => self.offered = Some(decode_set(p)?),
                ids::CONTENTS => {
                    has_contents = true;
                    let mut r = Rd { b: p, at: 0 };
                    let n = r.count(8, "contents")?;
                    for _ in 0..n {
                        r.u32("a contents type")?;
                        r.u32("a contents count")?;
                    }
                    let k = r.count(4, "the unchanged set")?;
                    for _ in 0..k {
                        unchanged.insert(r.u32("an unchanged type")?);
                    }
                }
                ids::PING => {
                    let mut r = Rd { b: p, at: 0 };
                    self.pings.push(r.i64("a ping")? as u64);
                }
                t if STATIC.contains(&t) => fresh_static.entry(t).or_default().push(p.to_vec()),
                t if DYNAMIC.contains(&t) => fresh_dynamic.entry(t).or_default().push(p.to_vec()),
                _ => {}
            }
        }
        // Frame rules: no objects of a group keeps it whole; some start it afresh, with the
        // types in the unchanged set carried forward.
        let merge = |old: &mut BTreeMap<u32, Vec<Vec<u8>>>,
                     mut fresh: BTreeMap<u32, Vec<Vec<u8>>>,
                     unchanged: &BTreeSet<u32>| {
            if fresh.is_empty() {
                return;
            }
            for u in unchanged {
                if let Some(v) = old.get(u) {
                    fresh.entry(*u).or_insert_with(|| v.clone());
                }
            }
            *old = fresh;
        };
        merge(&mut self.statics, fresh_static, &unchanged);
        merge(&mut self.dynamics, fresh_dynamic, &unchanged);
        if !has_contents {
            return Ok(None);
        }
        let Some(fi) = self.dynamics.get(&ids::FRAME_INFO).and_then(|v| v.first()) else {
            return Ok(None);
        };
        let frame_id = Rd { b: fi, at: 0 }.u32("FrameInfo")?;
        let rate_hz = match self.statics.get(&ids::STREAM_INFO).and_then(|v| v.first()) {
            Some(p) => {
                let period = Rd { b: p, at: 0 }.i64("StreamInfo")?;
                if period <= 0 {
                    return Err(ViconError::ZeroPeriod);
                }
                Some(135e6 / period as f64)
            }
            None => None,
        };
        let y_up = self
            .statics
            .get(&ids::APPLICATION_INFO)
            .and_then(|v| v.first())
            .and_then(|p| Rd { b: p, at: 0 }.u8("ApplicationInfo").ok())
            == Some(1);
        let latency_s = match self
            .dynamics
            .get(&ids::LATENCY_INFO)
            .and_then(|v| v.first())
        {
            Some(p) => {
                let mut r = Rd { b: p, at: 0 };
                let n = r.count(12, "LatencyInfo")?;
                let mut total = 0.0;
                for _ in 0..n {
                    r.string("a latency stage's name")?;
                    total += r.f64("a latency stage's seconds")?;
                }
                total.is_finite().then_some(total)
            }
            None => None,
        };
        let timecode = match self.dynamics.get(&ids::TIMECODE).and_then(|v| v.first()) {
            // An unreadable timecode is no timecode: the frame's markers still count.
            Some(p) => decode_timecode(p).ok().flatten(),
            None => None,
        };
        let mut recons: BTreeMap<(u32, u32), [f64; 3]> = BTreeMap::new();
        for p in self
            .dynamics
            .get(&ids::LABELED_RECONS)
            .into_iter()
            .flatten()
        {
            let mut r = Rd { b: p, at: 0 };
            let n = r.count(116, "LabeledRecons")?;
            for _ in 0..n {
                let s = r.u32("a recon subject")?;
                let m = r.u32("a recon marker")?;
                r.f64("a recon radius")?;
                let pos = [
                    r.f64("a recon position")?,
                    r.f64("a recon position")?,
                    r.f64("a recon position")?,
                ];
                r.take(72, "a recon covariance")?;
                r.u32("a recon trajectory")?;
                recons.insert((s, m), pos);
            }
        }
        let mut subjects = Vec::new();
        for p in self.statics.get(&ids::SUBJECT_INFO).into_iter().flatten() {
            let s = decode_subject(p)?;
            subjects.push(SubjectFrame {
                name: s.name.clone(),
                markers: s
                    .markers
                    .iter()
                    .map(|(id, name)| (name.clone(), recons.get(&(s.id, *id)).copied()))
                    .collect(),
            });
        }
        Ok(Some(Frame {
            frame_id,
            rate_hz,
            y_up,
            subjects,
            latency_s,
            timecode,
        }))
    }
}

/// Parses the golden transcript format: lines `S>C hex` / `C>S hex`.
pub fn parse_transcript(text: &str) -> Vec<(bool, Vec<u8>)> {
    text.lines()
        .filter_map(|l| {
            let (dir, hex) = l.trim().split_once(' ')?;
            let bytes: Option<Vec<u8>> = (0..hex.len() / 2)
                .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok())
                .collect();
            Some((dir == "S>C", bytes?))
        })
        .collect()
}

/// The client's request: ObjectEnums holding `wants` (Contents always), then RequestFrame(1),
/// as two packets.
pub fn client_request(wants: &BTreeSet<u32>) -> Vec<u8> {
    let mut w: BTreeSet<u32> = wants.clone();
    w.insert(ids::CONTENTS);
    let mut out = Vec::new();
    for (t, payload) in [
        (ids::OBJECT_ENUMS, {
            let mut p = (w.len() as u32).to_le_bytes().to_vec();
            for x in &w {
                p.extend_from_slice(&x.to_le_bytes());
            }
            p
        }),
        (ids::REQUEST_FRAME, vec![1u8]),
    ] {
        out.extend_from_slice(&MAGIC.to_le_bytes());
        out.extend_from_slice(&((payload.len() + 8) as u32).to_le_bytes());
        out.extend_from_slice(&t.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        out.extend_from_slice(&payload);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tc(h: u8, m: u8, s: u8, f: u8, sub: u16, per: u16, standard: u32) -> Vec<u8> {
        let mut p = vec![h, m, s, f];
        p.extend_from_slice(&sub.to_le_bytes());
        p.extend_from_slice(&per.to_le_bytes());
        p.extend_from_slice(&standard.to_le_bytes());
        p.extend_from_slice(&0u32.to_le_bytes());
        p.push(0);
        p
    }

    #[test]
    fn timecodes_count_frames_since_midnight_at_their_standards_rate() {
        let at = |p: Vec<u8>| decode_timecode(&p).unwrap();
        assert_eq!(at(tc(10, 0, 0, 0, 0, 5, 3)), Some((864_000.0, (24, 1))));
        assert_eq!(at(tc(0, 0, 1, 12, 2, 5, 0)), Some((37.4, (25, 1))));
        assert_eq!(at(tc(0, 1, 0, 2, 0, 1, 1)), Some((1802.0, (30000, 1001))));
        // Drop-frame: 00:01:00;02 is the 1,800th frame (00 and 01 were skipped).
        assert_eq!(at(tc(0, 1, 0, 2, 0, 1, 2)), Some((1800.0, (30000, 1001))));
        // ... but not in the tenth minute: 00:10:00;00 is frame 17,982.
        assert_eq!(
            at(tc(0, 10, 0, 0, 0, 1, 2)),
            Some((17_982.0, (30000, 1001)))
        );
        assert_eq!(at(tc(1, 2, 3, 4, 0, 1, 0xFFFF_FFFF)), None);
        assert_eq!(at(tc(24, 0, 0, 0, 0, 1, 0)), None);
        assert!(decode_timecode(&[1, 2, 3]).is_err());
    }
}
