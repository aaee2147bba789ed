//! OptiTrack NatNet (Motive): FrameOfData (message 7) and the server-info message (1), decoded
//! from bytes, apart from any socket. Versions 3.0, 3.1 and 4.x: the layout depends on the
//! version, which comes from the server-info message (or is configured), never guessed.
//!
//! Layout (little-endian): `u16 message id, u16 byte count`, then for FrameOfData: frame
//! number; marker sets (name, markers); "other" markers; rigid bodies (id, position, rotation,
//! mean error, params); skeletons (id, rigid bodies); labeled markers (id = model id << 16 |
//! marker id, position in metres, size, params with bit 0 = occluded, residual); force plates;
//! devices; timecode; timestamp; three high-resolution clocks; params. NatNet 4.1 puts an i32
//! byte count after every section's count and adds an asset section; readers skip by it.
//!
//! The decoder never panics: every read is bounds-checked, every count capped by what the
//! datagram can hold.

/// FrameOfData message id.
pub const NAT_FRAMEOFDATA: u16 = 7;
/// Server-info message id.
pub const NAT_SERVERINFO: u16 = 1;
/// Connect message id (a client asks the server for its server-info message).
pub const NAT_CONNECT: u16 = 0;
/// The port Motive takes commands on.
pub const COMMAND_PORT: u16 = 1510;

/// A NatNet protocol version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Version(pub u8, pub u8);

/// Why a datagram could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NatNetError {
    /// It ends before a field it promises.
    Truncated(&'static str),
    /// Not the message asked for.
    WrongMessage(u16),
    /// A count larger than the datagram could hold.
    Count(&'static str, i64),
    /// The byte count in the header disagrees with the datagram.
    Length,
}

impl std::fmt::Display for NatNetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NatNetError::Truncated(w) => write!(f, "datagram ends inside {w}"),
            NatNetError::WrongMessage(m) => write!(f, "message id {m}, not the one expected"),
            NatNetError::Count(w, n) => write!(f, "{w} count {n} is impossible for this datagram"),
            NatNetError::Length => write!(f, "header byte count disagrees with the datagram"),
        }
    }
}

/// A rigid body.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBody {
    /// Streaming id.
    pub id: i32,
    /// Position, metres.
    pub pos: [f32; 3],
    /// Rotation quaternion (x, y, z, w).
    pub quat: [f32; 4],
    /// Mean marker error, metres.
    pub mean_error: f32,
    /// Tracked this frame.
    pub tracked: bool,
}

/// A labeled marker.
#[derive(Debug, Clone, PartialEq)]
pub struct LabeledMarker {
    /// Model (asset) id: high 16 bits of the id.
    pub model_id: u16,
    /// Marker id within the model: low 16 bits.
    pub marker_id: u16,
    /// Position, metres.
    pub pos: [f32; 3],
    /// Marker size, metres.
    pub size: f32,
    /// Flags; bit 0 = occluded.
    pub params: i16,
    /// Residual (3.0 and later), metres.
    pub residual: f32,
}

impl LabeledMarker {
    /// Whether Motive marked it occluded (its position is then a prediction, not a measurement).
    pub fn occluded(&self) -> bool {
        self.params & 1 != 0
    }
}

/// A skeleton.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    /// Id.
    pub id: i32,
    /// Its bones.
    pub bodies: Vec<RigidBody>,
}

/// A decoded FrameOfData.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Frame number.
    pub frame: i32,
    /// Marker sets: name and positions.
    pub marker_sets: Vec<(String, Vec<[f32; 3]>)>,
    /// Unlabeled ("other") markers.
    pub other_markers: Vec<[f32; 3]>,
    /// Rigid bodies.
    pub rigid_bodies: Vec<RigidBody>,
    /// Skeletons.
    pub skeletons: Vec<Skeleton>,
    /// Labeled markers.
    pub labeled_markers: Vec<LabeledMarker>,
    /// SMPTE timecode and subframe.
    pub timecode: (u32, u32),
    /// Seconds since Motive started.
    pub timestamp: f64,
    /// Camera mid-exposure, data received and transmit clocks (3.0 and later).
    pub clocks: [u64; 3],
    /// Frame params (bit 0 recording, bit 1 tracked models changed).
    pub params: i16,
}

struct R<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> R<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], NatNetError> {
        let s = self
            .b
            .get(self.at..self.at.checked_add(n).ok_or(NatNetError::Truncated(what))?)
            .ok_or(NatNetError::Truncated(what))?;
        self.at += n;
        Ok(s)
    }
    fn i32(&mut self, w: &'static str) -> Result<i32, NatNetError> {
        Ok(i32::from_le_bytes(
            self.take(4, w)?
                .try_into()
                .map_err(|_| NatNetError::Truncated(w))?,
        ))
    }
    fn u32(&mut self, w: &'static str) -> Result<u32, NatNetError> {
        Ok(self.i32(w)? as u32)
    }
    fn i16(&mut self, w: &'static str) -> Result<i16, NatNetError> {
        Ok(i16::from_le_bytes(
            self.take(2, w)?
                .try_into()
                .map_err(|_| NatNetError::Truncated(w))?,
        ))
    }
    fn f32(&mut self, w: &'static str) -> Result<f32, NatNetError> {
        Ok(f32::from_le_bytes(
            self.take(4, w)?
                .try_into()
                .map_err(|_| NatNetError::Truncated(w))?,
        ))
    }
    fn f64(&mut self, w: &'static str) -> Result<f64, NatNetError> {
        Ok(f64::from_le_bytes(
            self.take(8, w)?
                .try_into()
                .map_err(|_| NatNetError::Truncated(w))?,
        ))
    }
    fn u64(&mut self, w: &'static str) -> Result<u64, NatNetError> {
        Ok(u64::from_le_bytes(
            self.take(8, w)?
                .try_into()
                .map_err(|_| NatNetError::Truncated(w))?,
        ))
    }
    fn xyz(&mut self, w: &'static str) -> Result<[f32; 3], NatNetError> {
        Ok([self.f32(w)?, self.f32(w)?, self.f32(w)?])
    }
    fn cstr(&mut self, w: &'static str) -> Result<String, NatNetError> {
        let rest = &self.b[self.at.min(self.b.len())..];
        let end = rest
            .iter()
            .position(|&c| c == 0)
            .ok_or(NatNetError::Truncated(w))?;
        let s = String::from_utf8_lossy(&rest[..end]).into_owned();
        self.at += end + 1;
        Ok(s)
    }
    /// A count, capped by the bytes left at `min_item` bytes each.
    fn count(&mut self, w: &'static str, min_item: usize) -> Result<usize, NatNetError> {
        let n = self.i32(w)? as i64;
        let left = self.b.len().saturating_sub(self.at);
        if n < 0 || (n as usize).saturating_mul(min_item.max(1)) > left {
            return Err(NatNetError::Count(w, n));
        }
        Ok(n as usize)
    }
    /// NatNet 4.1: the byte count that follows a section's count.
    fn section_bytes(&mut self, v: Version, w: &'static str) -> Result<(), NatNetError> {
        if v >= Version(4, 1) {
            self.i32(w)?;
        }
        Ok(())
    }
}

fn rigid_body(r: &mut R, v: Version) -> Result<RigidBody, NatNetError> {
    let id = r.i32("rigid body id")?;
    let pos = r.xyz("rigid body position")?;
    let quat = [
        r.f32("rigid body rotation")?,
        r.f32("rigid body rotation")?,
        r.f32("rigid body rotation")?,
        r.f32("rigid body rotation")?,
    ];
    if v < Version(3, 0) {
        // Before 3.0 each rigid body repeated its markers.
        let n = r.count("rigid body markers", 12)?;
        r.take(n * 12, "rigid body marker positions")?;
        if v >= Version(2, 0) {
            r.take(n * 4, "rigid body marker ids")?;
            r.take(n * 4, "rigid body marker sizes")?;
        }
    }
    let mean_error = if v >= Version(2, 0) {
        r.f32("rigid body mean error")?
    } else {
        0.0
    };
    let params = if v >= Version(2, 6) {
        r.i16("rigid body params")?
    } else {
        1
    };
    Ok(RigidBody {
        id,
        pos,
        quat,
        mean_error,
        tracked: params & 1 != 0,
    })
}

/// Decodes a FrameOfData datagram (header included) for protocol version `v`.
pub fn decode_frame(d: &[u8], v: Version) -> Result<Frame, NatNetError> {
    let mut r = R { b: d, at: 0 };
    let id = r.i16("the message id")? as u16;
    if id != NAT_FRAMEOFDATA {
        return Err(NatNetError::WrongMessage(id));
    }
    let n = r.i16("the byte count")? as u16 as usize;
    if n + 4 > d.len() {
        return Err(NatNetError::Length);
    }
    let mut r = R {
        b: &d[..n + 4],
        at: 4,
    };
    let mut f = Frame {
        frame: r.i32("the frame number")?,
        ..Default::default()
    };
    let sets = r.count("marker sets", 5)?;
    r.section_bytes(v, "marker set bytes")?;
    for _ in 0..sets {
        let name = r.cstr("a marker set name")?;
        let k = r.count("marker set markers", 12)?;
        let mut pts = Vec::with_capacity(k);
        for _ in 0..k {
            pts.push(r.xyz("a marker set marker")?);
        }
        f.marker_sets.push((name, pts));
    }
    let others = r.count("other markers", 12)?;
    r.section_bytes(v, "other marker bytes")?;
    for _ in 0..others {
        f.other_markers.push(r.xyz("an other marker")?);
    }
    let bodies = r.count("rigid bodies", 32)?;
    r.section_bytes(v, "rigid body bytes")?;
    for _ in 0..bodies {
        f.rigid_bodies.push(rigid_body(&mut r, v)?);
    }
    if v >= Version(2, 1) {
        let sk = r.count("skeletons", 8)?;
        r.section_bytes(v, "skeleton bytes")?;
        for _ in 0..sk {
            let id = r.i32("skeleton id")?;
            let nb = r.count("skeleton bones", 32)?;
            let mut bodies = Vec::with_capacity(nb);
            for _ in 0..nb {
                bodies.push(rigid_body(&mut r, v)?);
            }
            f.skeletons.push(Skeleton { id, bodies });
        }
    }
    if v >= Version(4, 1) {
        // Assets (4.1): skipped by their byte count.
        let _assets = r.count("assets", 0)?;
        let bytes = r.i32("asset bytes")?;
        if bytes < 0 {
            return Err(NatNetError::Count("asset bytes", bytes as i64));
        }
        r.take(bytes as usize, "the asset section")?;
    }
    if v >= Version(2, 3) {
        let lm = r.count("labeled markers", 16)?;
        r.section_bytes(v, "labeled marker bytes")?;
        for _ in 0..lm {
            let id = r.u32("labeled marker id")?;
            let pos = r.xyz("labeled marker position")?;
            let size = r.f32("labeled marker size")?;
            let params = if v >= Version(2, 6) {
                r.i16("labeled marker params")?
            } else {
                0
            };
            let residual = if v >= Version(3, 0) {
                r.f32("labeled marker residual")?
            } else {
                0.0
            };
            f.labeled_markers.push(LabeledMarker {
                model_id: (id >> 16) as u16,
                marker_id: (id & 0xffff) as u16,
                pos,
                size,
                params,
                residual,
            });
        }
    }
    if v >= Version(2, 9) {
        for what in ["force plates", "devices"] {
            if what == "devices" && v < Version(2, 11) {
                break;
            }
            let np = r.count(what, 8)?;
            r.section_bytes(v, "force plate or device bytes")?;
            for _ in 0..np {
                r.i32("plate or device id")?;
                let ch = r.count("channels", 4)?;
                for _ in 0..ch {
                    let frames = r.count("channel frames", 4)?;
                    r.take(frames * 4, "channel samples")?;
                }
            }
        }
    }
    f.timecode = (r.u32("the timecode")?, r.u32("the timecode subframe")?);
    f.timestamp = if v >= Version(2, 7) {
        r.f64("the timestamp")?
    } else {
        r.f32("the timestamp")? as f64
    };
    if v >= Version(3, 0) {
        f.clocks = [
            r.u64("the mid-exposure clock")?,
            r.u64("the data-received clock")?,
            r.u64("the transmit clock")?,
        ];
    }
    f.params = r.i16("the frame params")?;
    Ok(f)
}

/// The server-info message: application name and version, and the NatNet version it speaks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    /// Application name ("Motive").
    pub app: String,
    /// Application version.
    pub app_version: [u8; 4],
    /// NatNet version.
    pub natnet: [u8; 4],
    /// The frequency of the frames' camera and transmit clocks, Hz (NatNet 3.0 and later).
    pub clock_hz: Option<u64>,
}

impl ServerInfo {
    /// The protocol version frames will use.
    pub fn version(&self) -> Version {
        Version(self.natnet[0], self.natnet[1])
    }
}

/// Decodes a server-info datagram (message 1): a 256-byte name, then two 4-byte versions.
pub fn decode_server_info(d: &[u8]) -> Result<ServerInfo, NatNetError> {
    let mut r = R { b: d, at: 0 };
    let id = r.i16("the message id")? as u16;
    if id != NAT_SERVERINFO {
        return Err(NatNetError::WrongMessage(id));
    }
    r.i16("the byte count")?;
    let name = r.take(256, "the application name")?;
    let end = name.iter().position(|&c| c == 0).unwrap_or(name.len());
    let app = String::from_utf8_lossy(&name[..end]).into_owned();
    let av = r.take(4, "the application version")?;
    let nv = r.take(4, "the NatNet version")?;
    let clock_hz = if nv[0] >= 3 {
        r.u64("the clock frequency").ok().filter(|&hz| hz > 0)
    } else {
        None
    };
    Ok(ServerInfo {
        app,
        app_version: [av[0], av[1], av[2], av[3]],
        natnet: [nv[0], nv[1], nv[2], nv[3]],
        clock_hz,
    })
}

/// The connect message a NatNet client sends to the server's command port (1510): the server
/// answers with its server-info message. Says it is NatNet 3.0, as Motive's own client does.
pub fn encode_connect() -> Vec<u8> {
    let mut d = Vec::with_capacity(268);
    d.extend_from_slice(&NAT_CONNECT.to_le_bytes());
    d.extend_from_slice(&264u16.to_le_bytes());
    let mut name = [0u8; 256];
    name[..8].copy_from_slice(b"expressd");
    d.extend_from_slice(&name);
    d.extend_from_slice(&[3, 0, 0, 0, 3, 0, 0, 0]);
    d
}

/// Motive's own capture-to-send time of a frame: from the cameras' mid-exposure to its
/// transmit, on the clock whose frequency the server-info message gives (NatNet 3.0 and later).
pub fn capture_latency_s(f: &Frame, clock_hz: u64) -> Option<f64> {
    let [mid, _, sent] = f.clocks;
    (mid > 0 && sent >= mid && clock_hz > 0).then(|| (sent - mid) as f64 / clock_hz as f64)
}

/// Reads NatNet's SMPTE timecode (hours, minutes, seconds and frames packed a byte each, and
/// a subframe: the capture frame within the timecode frame). The stream does not say the
/// timecode's rate, so it is learnt: once a whole second has gone by, the rate is the highest
/// frame number seen plus one (24, 25 or 30; a 29.97 timecode reads as 30/1), and the
/// subframes per frame the highest subframe plus one. A stream with no timecode generator
/// sends 0.
#[derive(Debug, Clone, Default)]
pub struct SmpteClock {
    second: Option<u32>,
    turns: u32,
    max_frame: u32,
    max_sub: u32,
}

impl SmpteClock {
    /// The timecode of a frame, once its rate is known: frames since midnight (the subframe
    /// as the fraction) and the rate.
    pub fn read(&mut self, (tc, sub): (u32, u32)) -> Option<super::pipeline::Timecode> {
        if tc == 0 && sub == 0 {
            return None;
        }
        let (h, m, s, f) = (tc >> 24 & 255, tc >> 16 & 255, tc >> 8 & 255, tc & 255);
        if h > 23 || m > 59 || s > 59 || sub > 1000 {
            return None;
        }
        self.max_frame = self.max_frame.max(f);
        self.max_sub = self.max_sub.max(sub);
        if self.second != Some(s) {
            self.turns += u32::from(self.second.is_some());
            self.second = Some(s);
        }
        if self.turns < 2 {
            return None;
        }
        let (rate, per) = (self.max_frame + 1, self.max_sub + 1);
        let frames = ((h * 60 + m) * 60 + s) as u64 * rate as u64 + f as u64;
        Some((frames as f64 + sub as f64 / per as f64, (rate as i32, 1)))
    }
}

/// Encodes a NatNet 3.0 FrameOfData holding labeled markers (model id 1, marker ids from 1,
/// positions in metres; NaN positions are sent as occluded at the origin), and, with `asset`,
/// the same markers as that asset's marker set (an occluded one at the origin, as Motive sends
/// it), with its SMPTE timecode (packed hours, minutes, seconds, frames; and the subframe;
/// 0 = none).
pub fn encode_frame_v3(
    frame: i32,
    timestamp: f64,
    timecode: (u32, u32),
    asset: Option<&str>,
    xyz_mm: &[f32],
    out: &mut Vec<u8>,
) {
    out.clear();
    out.extend_from_slice(&NAT_FRAMEOFDATA.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&frame.to_le_bytes());
    let metres = |v: f32| if v.is_finite() { v * 1e-3 } else { 0.0 };
    match asset {
        Some(name) => {
            out.extend_from_slice(&1i32.to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.push(0);
            out.extend_from_slice(&((xyz_mm.len() / 3) as i32).to_le_bytes());
            for p in xyz_mm.chunks_exact(3) {
                let gone = !p.iter().all(|v| v.is_finite());
                for v in p {
                    out.extend_from_slice(&(if gone { 0.0 } else { metres(*v) }).to_le_bytes());
                }
            }
        }
        None => out.extend_from_slice(&0i32.to_le_bytes()),
    }
    for _ in 0..2 {
        out.extend_from_slice(&0i32.to_le_bytes()); // other markers, rigid bodies
    }
    out.extend_from_slice(&0i32.to_le_bytes()); // skeletons
    let n = xyz_mm.len() / 3;
    out.extend_from_slice(&(n as i32).to_le_bytes());
    for (k, p) in xyz_mm.chunks_exact(3).enumerate() {
        let id = (1u32 << 16) | (k as u32 + 1);
        out.extend_from_slice(&id.to_le_bytes());
        let occluded = !p.iter().all(|v| v.is_finite());
        for v in p {
            out.extend_from_slice(&(if occluded { 0.0 } else { v * 1e-3 }).to_le_bytes());
        }
        out.extend_from_slice(&0.012f32.to_le_bytes());
        out.extend_from_slice(&(if occluded { 1i16 } else { 0i16 }).to_le_bytes());
        out.extend_from_slice(&0f32.to_le_bytes());
    }
    out.extend_from_slice(&0i32.to_le_bytes()); // force plates
    out.extend_from_slice(&0i32.to_le_bytes()); // devices
    out.extend_from_slice(&timecode.0.to_le_bytes());
    out.extend_from_slice(&timecode.1.to_le_bytes());
    out.extend_from_slice(&timestamp.to_le_bytes());
    for _ in 0..3 {
        out.extend_from_slice(&0u64.to_le_bytes());
    }
    out.extend_from_slice(&0i16.to_le_bytes());
    out.extend_from_slice(&0i32.to_le_bytes()); // end of data
    let len = (out.len() - 4) as u16;
    out[2..4].copy_from_slice(&len.to_le_bytes());
}

/// The clock `expressd replay --format natnet` stamps its frames' camera and transmit clocks
/// with, Hz (Motive's is the capture PC's performance counter, e.g. 3,312,787 Hz).
pub const REPLAY_CLOCK_HZ: u64 = 10_000_000;

/// Sets the camera mid-exposure, data received and transmit clocks of a frame made by
/// [`encode_frame_v3`] (they are its last fields but the params and the end marker).
pub fn stamp_clocks(frame: &mut [u8], clocks: [u64; 3]) {
    let Some(at) = frame.len().checked_sub(30) else {
        return;
    };
    for (k, c) in clocks.iter().enumerate() {
        frame[at + 8 * k..at + 8 * k + 8].copy_from_slice(&c.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_timecode_rate_is_learnt_from_a_whole_second() {
        let mut c = SmpteClock::default();
        let pack = |h: u32, m: u32, s: u32, f: u32| h << 24 | m << 16 | s << 8 | f;
        let mut got = Vec::new();
        // 30 fps timecode from 01:00:00:20 on a 120 Hz capture (subframes 0-3).
        for k in 0..240u32 {
            let f = 20 + k / 4;
            let tc = pack(1, 0, f / 30, f % 30);
            got.push(c.read((tc, k % 4)));
        }
        // Nothing until a whole second has been seen (from 01:00:01:00 to 01:00:02:00).
        let first = got.iter().position(|g| g.is_some()).unwrap();
        assert_eq!(first, 4 * 40);
        let (frames, rate) = got[first].unwrap();
        assert_eq!(rate, (30, 1));
        assert_eq!(frames, (3600 * 30 + 60) as f64);
        assert_eq!(got[first + 1].unwrap().0, (3600 * 30 + 60) as f64 + 0.25);
        assert_eq!(c.read((0, 0)), None);
    }

    #[test]
    fn encoder_round_trips_through_the_decoder() {
        let mut buf = Vec::new();
        encode_frame_v3(
            42,
            1.5,
            (0x0A01_0203, 4),
            Some("Ana"),
            &[100.0, 200.0, 300.0, f32::NAN, f32::NAN, f32::NAN],
            &mut buf,
        );
        let f = decode_frame(&buf, Version(3, 0)).unwrap();
        assert_eq!(f.frame, 42);
        assert_eq!(f.timestamp, 1.5);
        assert_eq!(f.timecode, (0x0A01_0203, 4));
        assert_eq!(f.marker_sets.len(), 1);
        assert_eq!(f.marker_sets[0].0, "Ana");
        assert!((f.marker_sets[0].1[0][2] - 0.3).abs() < 1e-6);
        assert_eq!(f.marker_sets[0].1[1], [0.0; 3]);
        assert_eq!(f.labeled_markers.len(), 2);
        assert!((f.labeled_markers[0].pos[1] - 0.2).abs() < 1e-6);
        assert!(f.labeled_markers[1].occluded());
        assert_eq!(
            (
                f.labeled_markers[1].model_id,
                f.labeled_markers[1].marker_id
            ),
            (1, 2)
        );
    }
}
