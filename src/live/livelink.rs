//! Live Link Face out (SPEC section 10): the datagram Unreal's built-in AppleARKitFaceSupport
//! receiver reads from Epic's iPhone app, so a MetaHuman takes expressd's weights with no
//! plugin. Big-endian; one frame per datagram:
//!
//! ```text
//! u8  version = 6
//! i32 length, device id (a 36-character UUID, stable per daemon and actor)
//! i32 length, subject name (the actor's name)
//! i32 frame number, f32 subframe, i32 rate numerator, i32 rate denominator
//! u8  count = 61
//! 61 x f32: the 52 ARKit shapes in Apple's order, head yaw, pitch, roll,
//!           left eye yaw, pitch, roll, right eye yaw, pitch, roll (radians)
//! ```
//!
//! The header is written once; each frame overwrites the frame time and the values in place,
//! so encoding allocates nothing.
//!
//! And in: [`decode`] reads the same packets from Epic's iPhone app (or any sender of the
//! format) strictly, for `[input] format = "livelink"`.

use super::reject::Reject;
use crate::shapes::{ARKIT, COUNT};

/// The packet version Unreal accepts (`BLEND_SHAPE_PACKET_VER`).
pub const VERSION: u8 = 6;
/// Values per packet: 52 shapes, the head's three angles and each eye's three.
pub const VALUES: usize = 61;
/// Live Link Face's port.
pub const PORT: u16 = 11111;
/// The eye rotation (radians) an eyeLook shape at 1 stands for: 30 degrees, about where
/// ARKit's eye tracking saturates.
pub const EYE_RANGE_RAD: f32 = std::f32::consts::PI / 6.0;

/// The stage frame head angles are taken in: the rig's head frame is x across the face, y up,
/// z forward; the stage is Z up with the actor facing +Y at rest (as the performer stands,
/// and as `input.up_axis` turns a Y-up stage). Columns: the head's x, y, z in stage axes.
const HEAD_AT_REST: [[f64; 3]; 3] = [[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]];

/// Head yaw, pitch and roll (radians) of a head rotation `q` (x, y, z, w; head frame to
/// stage), relative to the head at rest: the rotation `R` that takes the resting head to `q` is
/// split as `R = Ry(yaw) Rx(pitch) Rz(roll)` in the head's own axes (yaw about its up axis,
/// pitch about the axis across the face, roll about the forward axis).
pub fn head_angles(q: [f32; 4]) -> [f32; 3] {
    let [x, y, z, w] = q.map(|v| v as f64);
    let n = (x * x + y * y + z * z + w * w).sqrt();
    if !n.is_finite() || n <= 1e-9 {
        return [0.0; 3];
    }
    let (x, y, z, w) = (x / n, y / n, z / n, w / n);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    // rel = REST^T r
    let mut rel = [[0.0f64; 3]; 3];
    for (i, row) in rel.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| HEAD_AT_REST[k][i] * r[k][j]).sum();
        }
    }
    let pitch = (-rel[1][2]).clamp(-1.0, 1.0).asin();
    // Face straight up or down (pitch ±90 degrees): yaw and roll turn about one axis, and
    // their row and column above are zero; the turn is all yaw.
    if rel[1][0].hypot(rel[1][1]) < 1e-9 {
        let sb = -rel[1][2].signum();
        let yaw = (sb * rel[0][1]).atan2(rel[0][0]);
        return [yaw as f32, pitch as f32, 0.0];
    }
    let yaw = rel[0][2].atan2(rel[2][2]);
    let roll = rel[1][0].atan2(rel[1][1]);
    [yaw as f32, pitch as f32, roll as f32]
}

/// The head rotation (x, y, z, w; head frame to stage) whose [`head_angles`] are `yaw`, `pitch`
/// and `roll` (radians): the resting head turned by `Ry(yaw) Rx(pitch) Rz(roll)` in its own axes.
pub fn head_rotation([yaw, pitch, roll]: [f32; 3]) -> [f32; 4] {
    use nalgebra::{Rotation3, UnitQuaternion, Vector3};
    let rest =
        Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_fn(|i, j| HEAD_AT_REST[i][j]));
    let q = UnitQuaternion::from_rotation_matrix(&rest)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw as f64)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), pitch as f64)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll as f64);
    [q.i as f32, q.j as f32, q.k as f32, q.w as f32]
}

/// One Live Link Face packet, as read by [`decode`].
#[derive(Debug, Clone, PartialEq)]
pub struct Packet<'a> {
    /// The sender's device id (Epic's app: a UUID).
    pub device_id: &'a str,
    /// The subject name (the phone's name in the app's settings).
    pub subject: &'a str,
    /// The sender's frame time: frame number,
    pub frame: i32,
    /// the fraction of a frame,
    pub subframe: f32,
    /// and its rate (numerator, denominator).
    pub rate: (i32, i32),
    /// The 52 ARKit shapes in Apple's order, head yaw, pitch, roll, each eye's yaw, pitch, roll.
    pub values: [f32; VALUES],
}

/// Reads a Live Link Face packet strictly: version 6, both strings whole UTF-8, 61 finite
/// values, nothing after them. Never panics; a refusal says its cause and what was wrong.
pub fn decode(d: &[u8]) -> Result<Packet<'_>, (Reject, String)> {
    let Some(&version) = d.first() else {
        return Err((Reject::Short, "an empty datagram".into()));
    };
    if version != VERSION {
        return Err((
            Reject::Version,
            format!("Live Link Face packet version {version} (this reader takes {VERSION})"),
        ));
    }
    let mut at = 1usize;
    let mut string = |what: &str| -> Result<&str, (Reject, String)> {
        let len = d.get(at..at + 4).ok_or_else(|| {
            (
                Reject::Truncated,
                format!("it ends before the {what}'s length"),
            )
        })?;
        let n = i32::from_be_bytes([len[0], len[1], len[2], len[3]]);
        if n < 0 || n as usize > d.len() {
            return Err((
                Reject::Impossible,
                format!("a {what} of {n} bytes in a {}-byte datagram", d.len()),
            ));
        }
        let bytes = d.get(at + 4..at + 4 + n as usize).ok_or_else(|| {
            (
                Reject::Truncated,
                format!("its {what} of {n} bytes is cut off at byte {}", d.len()),
            )
        })?;
        at += 4 + n as usize;
        std::str::from_utf8(bytes).map_err(|_| (Reject::Labels, format!("its {what} is not UTF-8")))
    };
    let device_id = string("device id")?;
    let subject = string("subject name")?;
    let need = at + 16 + 1 + 4 * VALUES;
    if d.len() < at + 17 {
        return Err((
            Reject::Truncated,
            format!("it ends inside the frame time ({} bytes)", d.len()),
        ));
    }
    let word = |i: usize| [d[i], d[i + 1], d[i + 2], d[i + 3]];
    let frame = i32::from_be_bytes(word(at));
    let subframe = f32::from_be_bytes(word(at + 4));
    let rate = (
        i32::from_be_bytes(word(at + 8)),
        i32::from_be_bytes(word(at + 12)),
    );
    let count = d[at + 16] as usize;
    if count != VALUES {
        return Err((
            Reject::Count,
            format!("{count} values (Live Link Face sends {VALUES})"),
        ));
    }
    if d.len() != need {
        return Err((
            if d.len() < need {
                Reject::Truncated
            } else {
                Reject::Length
            },
            format!("{} bytes where its header makes {need}", d.len()),
        ));
    }
    let mut values = [0f32; VALUES];
    for (k, v) in values.iter_mut().enumerate() {
        *v = f32::from_be_bytes(word(at + 17 + 4 * k));
        if !v.is_finite() {
            return Err((
                Reject::NotFinite,
                format!("value {k} ({}) is not finite", value_name(k)),
            ));
        }
    }
    Ok(Packet {
        device_id,
        subject,
        frame,
        subframe,
        rate,
        values,
    })
}

/// The name of a packet's `k`-th value.
pub fn value_name(k: usize) -> &'static str {
    const ANGLES: [&str; 9] = [
        "headYaw",
        "headPitch",
        "headRoll",
        "leftEyeYaw",
        "leftEyePitch",
        "leftEyeRoll",
        "rightEyeYaw",
        "rightEyePitch",
        "rightEyeRoll",
    ];
    ARKIT
        .get(k)
        .copied()
        .or_else(|| ANGLES.get(k - COUNT).copied())
        .unwrap_or("?")
}

/// Each eye's yaw, pitch and roll (radians; left eye, then right) from the eyeLook shapes
/// (ARKit order): yaw is positive toward the actor's left, pitch positive looking up, roll 0.
/// An eye turns at most `EYE_RANGE_RAD` each way, whatever the weights (a weight past 1, or
/// one of 3e38 that a packet carried, gives the full turn, not an infinite one).
pub fn eye_angles(arkit: &[f32; COUNT]) -> [f32; 6] {
    // ARKit indices: 1 lookDownLeft, 2 lookInLeft, 3 lookOutLeft, 4 lookUpLeft, 8-11 the right's.
    let turn = |to: f32, from: f32| (to - from).clamp(-1.0, 1.0) * EYE_RANGE_RAD;
    let left_yaw = turn(arkit[3], arkit[2]);
    let left_pitch = turn(arkit[4], arkit[1]);
    let right_yaw = turn(arkit[9], arkit[10]);
    let right_pitch = turn(arkit[11], arkit[8]);
    [left_yaw, left_pitch, 0.0, right_yaw, right_pitch, 0.0]
}

/// A device id for `subject`: a UUID (version 8, RFC 9562's vendor form) hashed from this
/// machine's name and the subject, so it stays the same across restarts of the daemon.
pub fn device_id(subject: &str) -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let text = format!("expressd\n{}\n{subject}", host.trim());
    let a = fnv1a(text.as_bytes(), 0xcbf2_9ce4_8422_2325);
    let b = fnv1a(text.as_bytes(), 0x84222325_cbf29ce4);
    let mut u = ((a as u128) << 64) | b as u128;
    u = (u & !(0xf << 76)) | (0x8 << 76); // version 8
    u = (u & !(0x3 << 62)) | (0x2 << 62); // variant 10
    let h = format!("{u:032x}");
    format!(
        "{}-{}-{}-{}-{}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    )
}

fn fnv1a(bytes: &[u8], seed: u64) -> u64 {
    bytes.iter().fold(seed, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Builds each frame's Live Link Face datagram for one actor.
#[derive(Debug, Clone)]
pub struct Encoder {
    buf: Vec<u8>,
    /// Where the frame time starts in `buf` (the values follow it and the count).
    time_at: usize,
    /// For each ARKit shape, its index among the output's shapes.
    from: [Option<usize>; COUNT],
    arkit: [f32; COUNT],
    /// The head's angles last given (a frame without a head repeats them, as VMC's head
    /// does: the head holds rather than snapping to rest for a frame; at rest before any).
    head: [f32; 3],
    rate: (i32, i32),
}

impl Encoder {
    /// An encoder for `subject`, whose shapes are `names` (matched to ARKit's names without
    /// regard to case, so the `unreal` naming's `JawOpen` is `jawOpen`), at `rate_hz`.
    pub fn new(device_id: &str, subject: &str, names: &[String], rate_hz: f64) -> Self {
        let mut buf = Vec::with_capacity(1 + 8 + device_id.len() + subject.len() + 17 + 4 * VALUES);
        buf.push(VERSION);
        for s in [device_id, subject] {
            buf.extend_from_slice(&(s.len() as i32).to_be_bytes());
            buf.extend_from_slice(s.as_bytes());
        }
        let time_at = buf.len();
        buf.resize(time_at + 16, 0);
        buf.push(VALUES as u8);
        buf.resize(buf.len() + 4 * VALUES, 0);
        let mut from = [None; COUNT];
        for (k, a) in ARKIT.iter().enumerate() {
            from[k] = names.iter().position(|n| n.eq_ignore_ascii_case(a));
        }
        Encoder {
            buf,
            time_at,
            from,
            arkit: [0.0; COUNT],
            head: [0.0; 3],
            rate: rate(rate_hz),
        }
    }

    /// How many of the 52 ARKit shapes the actor's shapes supply (the rest are sent as 0).
    pub fn matched(&self) -> usize {
        self.from.iter().flatten().count()
    }

    /// Encodes one frame: `frame` counted at the output rate, `weights` in the output's shape
    /// order, `head` the head's rotation (x, y, z, w) when known (else the last head given is
    /// sent again, at rest before any). The datagram is valid until the next call.
    pub fn encode(&mut self, frame: u32, weights: &[f32], head: Option<[f32; 4]>) -> &[u8] {
        let rate = self.rate;
        self.encode_at(frame as f64, rate, weights, head)
    }

    /// Encodes one frame at a frame time of its own: `frames` counted at `rate` (numerator,
    /// denominator), the fraction of a frame as the subframe (the source timecode of the
    /// instant shown, when the input carries one).
    pub fn encode_at(
        &mut self,
        frames: f64,
        rate: (i32, i32),
        weights: &[f32],
        head: Option<[f32; 4]>,
    ) -> &[u8] {
        let values = self.values(weights, head);
        let t = self.time_at;
        let whole = frames.floor();
        let sub = (frames - whole) as f32;
        self.buf[t..t + 4].copy_from_slice(&(whole as i64 as i32).to_be_bytes());
        self.buf[t + 4..t + 8].copy_from_slice(&sub.to_be_bytes());
        self.buf[t + 8..t + 12].copy_from_slice(&rate.0.to_be_bytes());
        self.buf[t + 12..t + 16].copy_from_slice(&rate.1.to_be_bytes());
        let v = t + 17;
        for (i, x) in values.iter().enumerate() {
            self.buf[v + 4 * i..v + 4 * i + 4].copy_from_slice(&x.to_be_bytes());
        }
        &self.buf
    }
}

impl Encoder {
    /// The 61 values of a frame: the 52 ARKit shapes (from the output's shapes `weights`),
    /// the head's angles and the eyes'.
    pub fn values(&mut self, weights: &[f32], head: Option<[f32; 4]>) -> [f32; VALUES] {
        for (k, f) in self.from.iter().enumerate() {
            self.arkit[k] = f.and_then(|i| weights.get(i)).copied().unwrap_or(0.0);
        }
        if let Some(q) = head {
            self.head = head_angles(q);
        }
        let head = self.head;
        let eyes = eye_angles(&self.arkit);
        let mut out = [0.0; VALUES];
        out[..COUNT].copy_from_slice(&self.arkit);
        out[COUNT..COUNT + 3].copy_from_slice(&head);
        out[COUNT + 3..].copy_from_slice(&eyes);
        out
    }
}

/// A frame rate as Unreal's FFrameRate (numerator, denominator): whole rates over 1, the
/// NTSC ones (29.97, 59.94, ...) over 1001.
fn rate(hz: f64) -> (i32, i32) {
    if (hz - hz.round()).abs() < 1e-6 {
        (hz.round() as i32, 1)
    } else {
        ((hz * 1001.0 / 1000.0).round() as i32 * 1000, 1001)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{rotation_ypr, Rigid};
    use nalgebra::{Matrix3, Vector3};

    #[test]
    fn head_angles_undo_the_rotation_they_describe() {
        let rest = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0);
        for (y, p, r) in [
            (0.0, 0.0, 0.0),
            (0.07, -0.05, 0.03),
            (-0.6, 0.4, -0.2),
            (1.2, -0.9, 0.5),
        ] {
            let pose = Rigid {
                r: rest * rotation_ypr(y, p, r),
                t: Vector3::zeros(),
            };
            let q = pose.quaternion().map(|v| v as f32);
            let a = head_angles(q);
            for (got, want) in a.iter().zip([y, p, r]) {
                assert!(
                    (*got as f64 - want).abs() < 1e-5,
                    "{a:?} vs {:?}",
                    (y, p, r)
                );
            }
        }
        assert_eq!(head_angles([0.0; 4]), [0.0; 3]);
    }

    #[test]
    fn eyes_follow_the_look_shapes() {
        let mut w = [0.0; COUNT];
        w[3] = 1.0; // eyeLookOutLeft: the left eye looks to the actor's left
        w[9] = 0.5; // eyeLookInRight: the right eye too, half way
        w[11] = 0.2; // eyeLookUpRight
        let e = eye_angles(&w);
        assert_eq!(e[0], EYE_RANGE_RAD);
        assert_eq!(e[3], 0.5 * EYE_RANGE_RAD);
        assert_eq!(e[4], 0.2 * EYE_RANGE_RAD);
        assert_eq!((e[1], e[2], e[5]), (0.0, 0.0, 0.0));
        // Weights far past 1 (a packet may carry any finite number) turn an eye fully, and
        // the angles stay finite (the fuzz target found 3.4e38 and -3.4e38 giving infinity).
        w[4] = 3.4e38;
        w[1] = -3.4e38;
        w[8] = 2.0;
        let e = eye_angles(&w);
        assert_eq!((e[1], e[4]), (EYE_RANGE_RAD, -EYE_RANGE_RAD));
        assert_eq!(head_angles([f32::INFINITY, 0.0, 0.0, 1.0]), [0.0; 3]);
    }

    #[test]
    fn head_rotation_is_the_rotation_head_angles_read() {
        for a in [[0.0f32, 0.0, 0.0], [0.3, -0.2, 0.1], [-1.1, 0.7, -0.4]] {
            let back = head_angles(head_rotation(a));
            for (g, w) in back.iter().zip(a) {
                assert!((g - w).abs() < 1e-5, "{back:?} vs {a:?}");
            }
        }
    }

    /// A face turned straight up or down (pitch ±90 degrees, where yaw and roll turn about one
    /// axis) still reads as angles that compose back to its rotation: the stage's own axes (a
    /// head quaternion of identity) are such a pose.
    #[test]
    fn a_face_turned_straight_up_or_down_reads_back_as_its_rotation() {
        let same = |a: [f32; 4], b: [f32; 4]| {
            let d: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            d.abs() > 1.0 - 1e-6
        };
        let identity = [0.0, 0.0, 0.0, 1.0];
        let angles = head_angles(identity);
        assert!(
            same(head_rotation(angles), identity),
            "identity read as {angles:?}"
        );
        for (yaw, pitch) in [(0.4f32, 1.0f32), (-2.0, -1.0), (3.0, 1.0)] {
            let q = head_rotation([yaw, pitch * std::f32::consts::FRAC_PI_2, 0.3]);
            let back = head_rotation(head_angles(q));
            assert!(same(back, q), "{q:?} read back as {back:?}");
        }
    }

    #[test]
    fn decode_reads_what_the_encoder_writes_and_names_what_is_wrong() {
        let names: Vec<String> = ARKIT.iter().map(|s| s.to_string()).collect();
        let id = device_id("ana");
        let mut e = Encoder::new(&id, "iPhone", &names, 60.0);
        let w: Vec<f32> = (0..COUNT).map(|k| k as f32 / 100.0).collect();
        let good = e
            .encode(41, &w, Some(head_rotation([0.2, 0.1, -0.1])))
            .to_vec();
        let p = decode(&good).unwrap();
        assert_eq!(
            (p.device_id, p.subject, p.frame),
            (id.as_str(), "iPhone", 41)
        );
        assert_eq!((p.subframe, p.rate), (0.0, (60, 1)));
        assert_eq!(&p.values[..COUNT], &w[..]);
        assert!((p.values[COUNT] - 0.2).abs() < 1e-5);

        let cause = |d: &[u8]| decode(d).unwrap_err().0;
        let mut v5 = good.clone();
        v5[0] = 5;
        assert_eq!(cause(&v5), Reject::Version);
        assert_eq!(cause(&[]), Reject::Short);
        // The subject's length promises more than the datagram holds.
        assert_eq!(cause(&good[..45]), Reject::Truncated);
        let mut long = good.clone();
        long[41..45].copy_from_slice(&1000i32.to_be_bytes());
        assert_eq!(cause(&long), Reject::Impossible);
        let mut neg = good.clone();
        neg[1..5].copy_from_slice(&(-1i32).to_be_bytes());
        assert_eq!(cause(&neg), Reject::Impossible);
        let count_at = 1 + 4 + 36 + 4 + 6 + 16;
        let mut c60 = good.clone();
        c60[count_at] = 60;
        assert_eq!(cause(&c60), Reject::Count);
        assert_eq!(cause(&good[..good.len() - 1]), Reject::Truncated);
        let mut extra = good.clone();
        extra.push(0);
        assert_eq!(cause(&extra), Reject::Length);
        let mut nan = good.clone();
        nan[count_at + 1..count_at + 5].copy_from_slice(&f32::NAN.to_be_bytes());
        let (r, what) = decode(&nan).unwrap_err();
        assert_eq!(r, Reject::NotFinite);
        assert!(what.contains("eyeBlinkLeft"), "{what}");
        let mut bad_utf8 = good.clone();
        bad_utf8[45] = 0xff;
        assert_eq!(cause(&bad_utf8), Reject::Labels);
    }

    #[test]
    fn the_packet_is_laid_out_as_unreal_reads_it() {
        let id = device_id("ana");
        assert_eq!(id.len(), 36);
        assert_eq!(id, device_id("ana"));
        assert_ne!(id, device_id("bob"));
        assert_eq!(&id[14..15], "8");
        let names: Vec<String> = ["JawOpen", "mouthSmileLeft", "notArkit"]
            .map(String::from)
            .to_vec();
        let mut e = Encoder::new(&id, "ana", &names, 60.0);
        assert_eq!(e.matched(), 2);
        let p = e.encode(7, &[0.5, 0.25, 0.9], None).to_vec();
        assert_eq!(p.len(), 1 + 4 + 36 + 4 + 3 + 16 + 1 + 4 * VALUES);
        assert_eq!(p[0], 6);
        assert_eq!(&p[1..5], &36i32.to_be_bytes());
        assert_eq!(&p[5..41], id.as_bytes());
        assert_eq!(&p[41..45], &3i32.to_be_bytes());
        assert_eq!(&p[45..48], b"ana");
        assert_eq!(&p[48..52], &7i32.to_be_bytes());
        assert_eq!(&p[56..60], &60i32.to_be_bytes());
        assert_eq!(&p[60..64], &1i32.to_be_bytes());
        assert_eq!(p[64], 61);
        let f = |i: usize| f32::from_be_bytes(p[65 + 4 * i..69 + 4 * i].try_into().unwrap());
        assert_eq!(f(17), 0.5); // jawOpen
        assert_eq!(f(23), 0.25); // mouthSmileLeft
        assert_eq!((0..VALUES).filter(|&i| f(i) != 0.0).count(), 2);
        assert_eq!(rate(59.94), (60000, 1001));
    }

    #[test]
    fn a_frame_without_a_head_repeats_the_last_head() {
        let names = vec!["jawOpen".to_string()];
        let mut e = Encoder::new(&device_id("ana"), "ana", &names, 60.0);
        let head = |e: &mut Encoder, q| e.values(&[0.5], q)[COUNT..COUNT + 3].to_vec();
        assert_eq!(head(&mut e, None), [0.0; 3], "at rest before any head");
        let (a, b) = ([0.3f32, -0.2, 0.1], [-0.1f32, 0.05, 0.2]);
        let near = |got: Vec<f32>, want: [f32; 3]| {
            assert!(
                got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-5),
                "{got:?} vs {want:?}"
            )
        };
        near(head(&mut e, Some(head_rotation(a))), a);
        near(head(&mut e, None), a);
        near(head(&mut e, None), a);
        near(head(&mut e, Some(head_rotation(b))), b);
        near(head(&mut e, None), b);
    }
}
