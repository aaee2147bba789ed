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
    if n.is_nan() || n <= 1e-9 {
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
    let yaw = rel[0][2].atan2(rel[2][2]);
    let roll = rel[1][0].atan2(rel[1][1]);
    [yaw as f32, pitch as f32, roll as f32]
}

/// Each eye's yaw, pitch and roll (radians; left eye, then right) from the eyeLook shapes
/// (ARKit order): yaw is positive toward the actor's left, pitch positive looking up, roll 0.
pub fn eye_angles(arkit: &[f32; COUNT]) -> [f32; 6] {
    // ARKit indices: 1 lookDownLeft, 2 lookInLeft, 3 lookOutLeft, 4 lookUpLeft, 8-11 the right's.
    let left_yaw = (arkit[3] - arkit[2]) * EYE_RANGE_RAD;
    let left_pitch = (arkit[4] - arkit[1]) * EYE_RANGE_RAD;
    let right_yaw = (arkit[9] - arkit[10]) * EYE_RANGE_RAD;
    let right_pitch = (arkit[11] - arkit[8]) * EYE_RANGE_RAD;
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
            rate: rate(rate_hz),
        }
    }

    /// How many of the 52 ARKit shapes the actor's shapes supply (the rest are sent as 0).
    pub fn matched(&self) -> usize {
        self.from.iter().flatten().count()
    }

    /// Encodes one frame: `frame` counted at the output rate, `weights` in the output's shape
    /// order, `head` the head's rotation (x, y, z, w) when known. The datagram is valid until
    /// the next call.
    pub fn encode(&mut self, frame: u32, weights: &[f32], head: Option<[f32; 4]>) -> &[u8] {
        let values = self.values(weights, head);
        let t = self.time_at;
        self.buf[t..t + 4].copy_from_slice(&(frame as i32).to_be_bytes());
        self.buf[t + 4..t + 8].copy_from_slice(&0f32.to_be_bytes());
        self.buf[t + 8..t + 12].copy_from_slice(&self.rate.0.to_be_bytes());
        self.buf[t + 12..t + 16].copy_from_slice(&self.rate.1.to_be_bytes());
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
        let head = head.map_or([0.0; 3], head_angles);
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
}
