//! OSC out (SPEC section 7): the `vmc` profile (VMC protocol blend shapes, Apply, time, head
//! pose) and the `compact` profile (one message of all weights), bundled and split so no
//! datagram exceeds `max_datagram`, or unbundled. A frame's datagrams are encoded once; each
//! frame only writes its numbers into their bytes, so sending a frame allocates nothing. Also
//! OSC control in.

use rosc::{OscBundle, OscMessage, OscPacket, OscTime, OscType};

/// VMC blend-shape value.
pub const VMC_BLEND_VAL: &str = "/VMC/Ext/Blend/Val";
/// VMC apply.
pub const VMC_BLEND_APPLY: &str = "/VMC/Ext/Blend/Apply";
/// VMC time.
pub const VMC_TIME: &str = "/VMC/Ext/T";
/// VMC bone position.
pub const VMC_BONE_POS: &str = "/VMC/Ext/Bone/Pos";
/// VMC root (the whole model's) position.
pub const VMC_ROOT_POS: &str = "/VMC/Ext/Root/Pos";

/// Where a VMC frame carries the head's pose: as the `Head` bone (`/VMC/Ext/Bone/Pos`), as
/// the model's root (`/VMC/Ext/Root/Pos root`, for receivers that move a head-only model by its
/// root), both, or neither.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadPose {
    /// As the `Head` bone.
    pub bone: bool,
    /// As the model's root.
    pub root: bool,
}

impl From<bool> for HeadPose {
    /// The head bone only (or nothing).
    fn from(bone: bool) -> Self {
        HeadPose { bone, root: false }
    }
}
/// VMC "the sender is here" (`,i 1`, once a second).
pub const VMC_OK: &str = "/VMC/Ext/OK";

const IMMEDIATE: OscTime = OscTime {
    seconds: 0,
    fractional: 1,
};

/// What one output frame carries.
#[derive(Debug, Clone, Copy)]
pub struct FrameInfo<'a> {
    /// Weights in rig shape order.
    pub weights: &'a [f32],
    /// Seconds since the stream started.
    pub time_s: f32,
    /// Head position (m) and rotation quaternion (x, y, z, w), when known.
    pub head: Option<[f32; 7]>,
    /// Stream id.
    pub stream_id: u32,
    /// Frame number.
    pub frame_number: u32,
    /// Capture time, microseconds.
    pub capture_time_us: u64,
}

/// Builds and encodes the datagrams of each output frame.
///
/// VMC frames go out as `/VMC/Ext/OK` (when asked for, once a second), `/VMC/Ext/T`, the
/// shapes' `/VMC/Ext/Blend/Val`, the head's `/VMC/Ext/Bone/Pos` and/or `/VMC/Ext/Root/Pos`,
/// and `/VMC/Ext/Blend/Apply` last: in one bundle when it fits `max_datagram`, else split over several, Apply in the
/// last.
#[derive(Debug)]
pub struct Encoder {
    vmc: bool,
    bundle: bool,
    names: Vec<String>,
    /// The frame's datagrams with `/VMC/Ext/OK` (unbundled, it is the first datagram, left out
    /// of the frames that do not carry it; the compact profile has none).
    with_ok: Layout,
    /// Bundled VMC: the datagrams without it.
    without_ok: Option<Layout>,
    /// The head's pose last given (a frame without one sends it again).
    head: [f32; 7],
    names_packet: OscPacket,
}

/// A frame's datagrams, encoded once, and where each value's bytes are in them: a frame
/// writes its values there (OSC's numbers are fixed-size, so nothing else moves).
#[derive(Debug)]
struct Layout {
    bufs: Vec<Vec<u8>>,
    /// (datagram, byte offset) of each shape's float (compact: its first float).
    shapes: Vec<(usize, usize)>,
    time: Option<(usize, usize)>,
    /// Of each head message's seven floats.
    heads: Vec<(usize, usize)>,
    /// Compact: of its stream id, frame number and capture time.
    ids: Option<(usize, usize)>,
}

impl Layout {
    /// Encodes `packets` and finds each role's value bytes (`at`: role and (packet, element),
    /// roles as in [`Encoder::new`]; `floats`: the compact message's float count).
    fn new(packets: &[OscPacket], at: &[(u8, (usize, usize))], floats: usize) -> Layout {
        let bufs: Vec<Vec<u8>> = packets
            .iter()
            .map(|p| rosc::encoder::encode(p).unwrap_or_default())
            .collect();
        // Each element's end: a bundle is "#bundle\0", a time tag, then (size, bytes) pairs.
        let ends: Vec<Vec<usize>> = packets
            .iter()
            .zip(&bufs)
            .map(|(p, b)| match p {
                OscPacket::Bundle(_) => {
                    let (mut pos, mut ends) = (16, Vec::new());
                    while pos + 4 <= b.len() {
                        let size = i32::from_be_bytes([b[pos], b[pos + 1], b[pos + 2], b[pos + 3]]);
                        pos += 4 + size.max(0) as usize;
                        ends.push(pos);
                    }
                    ends
                }
                OscPacket::Message(_) => vec![b.len()],
            })
            .collect();
        let mut l = Layout {
            bufs,
            shapes: Vec::new(),
            time: None,
            heads: Vec::new(),
            ids: None,
        };
        for &(role, (p, e)) in at {
            let end = ends[p][e];
            match role {
                0 => l.shapes.push((p, end - 4)),
                2 => l.time = Some((p, end - 4)),
                3 => l.heads.push((p, end - 28)),
                4 => {
                    l.shapes
                        .extend((0..floats).map(|k| (p, end - 4 * (floats - k))));
                    l.ids = Some((p, end - 4 * floats - 16));
                }
                _ => {}
            }
        }
        l
    }

    fn put(&mut self, (p, o): (usize, usize), bytes: &[u8]) {
        self.bufs[p][o..o + bytes.len()].copy_from_slice(bytes);
    }
}

fn msg(addr: &str, args: Vec<OscType>) -> OscPacket {
    OscPacket::Message(OscMessage {
        addr: addr.to_string(),
        args,
    })
}

fn size(p: &OscPacket) -> usize {
    rosc::encoder::encode(p).map(|v| v.len()).unwrap_or(0)
}

impl Encoder {
    /// An encoder for shapes named `names` (output names, rig order).
    pub fn new(
        names: &[String],
        vmc: bool,
        bundle: bool,
        head_pose: impl Into<HeadPose>,
        max_datagram: usize,
    ) -> Self {
        let head_pose = head_pose.into();
        let mut messages: Vec<OscPacket> = Vec::new();
        let mut roles: Vec<u8> = Vec::new(); // 0 shape, 1 apply, 2 time, 3 head, 4 compact, 5 OK
        if vmc {
            messages.push(msg(VMC_OK, vec![OscType::Int(1)]));
            roles.push(5);
            messages.push(msg(VMC_TIME, vec![OscType::Float(0.0)]));
            roles.push(2);
            for n in names {
                messages.push(msg(
                    VMC_BLEND_VAL,
                    vec![OscType::String(n.clone()), OscType::Float(0.0)],
                ));
                roles.push(0);
            }
            for (on, addr, name) in [
                (head_pose.bone, VMC_BONE_POS, "Head"),
                (head_pose.root, VMC_ROOT_POS, "root"),
            ] {
                if !on {
                    continue;
                }
                let mut args = vec![OscType::String(name.into())];
                args.extend([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0].map(OscType::Float));
                messages.push(msg(addr, args));
                roles.push(3);
            }
            messages.push(msg(VMC_BLEND_APPLY, vec![]));
            roles.push(1);
        } else {
            let mut args = vec![OscType::Int(0), OscType::Int(0), OscType::Long(0)];
            args.extend(names.iter().map(|_| OscType::Float(0.0)));
            messages.push(msg("/expressd/weights", args));
            roles.push(4);
        }
        // Group into datagrams: greedily fill bundles up to max_datagram (Apply ends the last).
        let mut packets = Vec::new();
        let mut positions = Vec::with_capacity(messages.len());
        if bundle {
            let empty = 16; // "#bundle\0" + time tag
            let mut cur: Vec<OscPacket> = Vec::new();
            let mut cur_size = empty;
            for m in messages {
                let s = 4 + size(&m);
                if !cur.is_empty() && cur_size + s > max_datagram {
                    packets.push(OscPacket::Bundle(OscBundle {
                        timetag: IMMEDIATE,
                        content: std::mem::take(&mut cur),
                    }));
                    cur_size = empty;
                }
                positions.push((packets.len(), cur.len()));
                cur.push(m);
                cur_size += s;
            }
            packets.push(OscPacket::Bundle(OscBundle {
                timetag: IMMEDIATE,
                content: cur,
            }));
        } else {
            for m in messages {
                positions.push((packets.len(), 0));
                packets.push(m);
            }
        }
        let at: Vec<(u8, (usize, usize))> = roles.iter().copied().zip(positions).collect();
        let with_ok = Layout::new(&packets, &at, names.len());
        // Bundled VMC without OK: the first bundle without its first message.
        let without_ok = match packets.first_mut() {
            Some(OscPacket::Bundle(b)) if vmc && !b.content.is_empty() => {
                b.content.remove(0);
                let at: Vec<(u8, (usize, usize))> = at
                    .iter()
                    .filter(|(role, _)| *role != 5)
                    .map(|&(role, (p, e))| (role, (p, if p == 0 { e - 1 } else { e })))
                    .collect();
                Some(Layout::new(&packets, &at, names.len()))
            }
            _ => None,
        };
        let mut names_args = Vec::with_capacity(names.len());
        names_args.extend(names.iter().map(|n| OscType::String(n.clone())));
        Encoder {
            vmc,
            bundle,
            names: names.to_vec(),
            with_ok,
            without_ok,
            head: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            names_packet: msg("/expressd/names", names_args),
        }
    }

    /// Output names.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Whether this is the VMC profile.
    pub fn is_vmc(&self) -> bool {
        self.vmc
    }

    /// Whether messages are bundled.
    pub fn bundled(&self) -> bool {
        self.bundle
    }

    /// Encodes a frame without `/VMC/Ext/OK`; returns the datagrams (valid until the next
    /// call).
    pub fn encode(&mut self, f: &FrameInfo) -> &[Vec<u8>] {
        self.encode_with(f, false)
    }

    /// Encodes a frame, VMC's `/VMC/Ext/OK ,i 1` first when `ok` (the sender asks once a
    /// second); returns the datagrams (valid until the next call). Allocates nothing.
    pub fn encode_with(&mut self, f: &FrameInfo, ok: bool) -> &[Vec<u8>] {
        if let Some(h) = f.head {
            self.head = h;
        }
        let l = match (&mut self.without_ok, ok) {
            (Some(l), false) => l,
            _ => &mut self.with_ok,
        };
        for k in 0..l.shapes.len().min(f.weights.len()) {
            let at = l.shapes[k];
            l.put(at, &f.weights[k].to_be_bytes());
        }
        if let Some(at) = l.time {
            l.put(at, &f.time_s.to_be_bytes());
        }
        for k in 0..l.heads.len() {
            let (p, o) = l.heads[k];
            for (i, v) in self.head.iter().enumerate() {
                l.put((p, o + 4 * i), &v.to_be_bytes());
            }
        }
        if let Some((p, o)) = l.ids {
            l.put((p, o), &(f.stream_id as i32).to_be_bytes());
            l.put((p, o + 4), &(f.frame_number as i32).to_be_bytes());
            l.put((p, o + 8), &(f.capture_time_us as i64).to_be_bytes());
        }
        // Unbundled, OK is the first datagram: left out.
        if self.vmc && !ok && !self.bundle {
            &l.bufs[1..]
        } else {
            &l.bufs
        }
    }

    /// The `/expressd/names` datagram (compact profile, sent once a second).
    pub fn names_datagram(&self) -> Vec<u8> {
        rosc::encoder::encode(&self.names_packet).unwrap_or_default()
    }
}

/// A control message.
#[derive(Debug, Clone, PartialEq)]
pub enum Control {
    /// `/expressd/intensity ,f`: the current emotion's intensity.
    Intensity(f32),
    /// `/expressd/expression ,s`: switch emotion.
    Expression(String),
    /// `/expressd/mix ,sf`: one emotion's intensity.
    Mix(String, f32),
    /// `/expressd/calibrate`: the current pose becomes neutral.
    Calibrate,
}

fn number(a: &OscType) -> Option<f32> {
    match a {
        OscType::Float(v) => Some(*v),
        OscType::Double(v) => Some(*v as f32),
        OscType::Int(v) => Some(*v as f32),
        _ => None,
    }
    .filter(|v| v.is_finite())
}

/// Parses a control datagram (a message or a bundle of them): each message's actor
/// (`/expressd/<actor>/intensity`; `None` for the unprefixed forms, which act on every actor)
/// and what it asks. Unknown or malformed ones are `Err`.
pub fn parse_control(d: &[u8]) -> Result<Vec<(Option<String>, Control)>, String> {
    let (_, p) = rosc::decoder::decode_udp(d).map_err(|e| format!("not OSC: {e}"))?;
    let mut out = Vec::new();
    let mut stack = vec![p];
    while let Some(p) = stack.pop() {
        match p {
            OscPacket::Bundle(b) => stack.extend(b.content),
            OscPacket::Message(m) => {
                let unknown = || format!("unknown control message {}", m.addr);
                let rest = m.addr.strip_prefix("/expressd/").ok_or_else(unknown)?;
                let (actor, what) = match rest.split_once('/') {
                    Some((a, w)) if crate::live::config::valid_name(a) => (Some(a.to_string()), w),
                    Some(_) => return Err(unknown()),
                    None => (None, rest),
                };
                let c = match (what, m.args.as_slice()) {
                    ("intensity", [a]) => Control::Intensity(
                        number(a).ok_or("intensity needs a number")?.clamp(0.0, 1.0),
                    ),
                    ("expression", [OscType::String(s)]) => Control::Expression(s.clone()),
                    ("mix", [OscType::String(s), a]) => Control::Mix(
                        s.clone(),
                        number(a).ok_or("mix needs a number")?.clamp(0.0, 1.0),
                    ),
                    ("calibrate", _) => Control::Calibrate,
                    _ => return Err(unknown()),
                };
                out.push((actor, c));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vmc_bundles_fit_the_datagram_size_and_apply_comes_last() {
        let names: Vec<String> = crate::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let mut e = Encoder::new(&names, true, true, true, 512);
        let w = vec![0.25f32; 52];
        let frame = FrameInfo {
            weights: &w,
            time_s: 1.5,
            head: Some([0.0, 1.2, 0.0, 0.0, 0.0, 0.0, 1.0]),
            stream_id: 0,
            frame_number: 0,
            capture_time_us: 0,
        };
        let dgrams = e.encode(&frame).to_vec();
        assert!(dgrams.len() > 1);
        let mut addrs = Vec::new();
        for d in &dgrams {
            assert!(d.len() <= 512);
            let (_, p) = rosc::decoder::decode_udp(d).unwrap();
            if let OscPacket::Bundle(b) = p {
                for c in b.content {
                    if let OscPacket::Message(m) = c {
                        addrs.push(m.addr);
                    }
                }
            }
        }
        assert_eq!(addrs.iter().filter(|a| *a == VMC_BLEND_VAL).count(), 52);
        assert_eq!(addrs.last().unwrap(), VMC_BLEND_APPLY);
        assert_eq!(
            parse_control(
                &rosc::encoder::encode(&msg("/expressd/intensity", vec![OscType::Float(0.4)]))
                    .unwrap()
            )
            .unwrap(),
            vec![(None, Control::Intensity(0.4))]
        );
        assert_eq!(
            parse_control(
                &rosc::encoder::encode(&msg(
                    "/expressd/ana/mix",
                    vec![OscType::String("sad".into()), OscType::Float(0.25)]
                ))
                .unwrap()
            )
            .unwrap(),
            vec![(Some("ana".into()), Control::Mix("sad".into(), 0.25))]
        );
        for bad in [
            "/expressd/ana/nothing",
            "/expressd/a b/intensity",
            "/other/intensity",
        ] {
            assert!(
                parse_control(
                    &rosc::encoder::encode(&msg(bad, vec![OscType::Float(0.4)])).unwrap()
                )
                .is_err(),
                "{bad}"
            );
        }
    }

    /// Every message of `dgrams`, in order, bundles opened.
    fn addresses(dgrams: &[Vec<u8>]) -> Vec<String> {
        let mut addrs = Vec::new();
        for d in dgrams {
            match rosc::decoder::decode_udp(d).unwrap().1 {
                OscPacket::Bundle(b) => addrs.extend(b.content.into_iter().map(|c| match c {
                    OscPacket::Message(m) => m.addr,
                    OscPacket::Bundle(_) => "bundle".into(),
                })),
                OscPacket::Message(m) => addrs.push(m.addr),
            }
        }
        addrs
    }

    #[test]
    fn a_vmc_frame_is_ok_time_values_head_apply_and_one_bundle_when_it_fits() {
        let names: Vec<String> = crate::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let w = vec![0.5f32; 52];
        let frame = FrameInfo {
            weights: &w,
            time_s: 2.0,
            head: Some([0.0, 1.2, 0.0, 0.0, 0.0, 0.0, 1.0]),
            stream_id: 0,
            frame_number: 0,
            capture_time_us: 0,
        };
        let mut want: Vec<String> = vec![VMC_OK.into(), VMC_TIME.into()];
        want.extend((0..52).map(|_| VMC_BLEND_VAL.to_string()));
        want.extend([VMC_BONE_POS.to_string(), VMC_BLEND_APPLY.to_string()]);
        for (bundle, max) in [(true, 9000), (true, 1472), (true, 300), (false, 1472)] {
            let mut e = Encoder::new(&names, true, bundle, true, max);
            // Twice each way: taking OK out for a frame puts it back for the next.
            for ok in [true, false, true, false] {
                let d = e.encode_with(&frame, ok).to_vec();
                assert!(d.iter().all(|d| d.len() <= max), "{bundle} {max}");
                let got = addresses(&d);
                let want = if ok { &want[..] } else { &want[1..] };
                assert_eq!(got, want, "bundle {bundle}, max {max}, ok {ok}");
                if bundle && max == 9000 {
                    assert_eq!(d.len(), 1, "one bundle per frame");
                }
                if bundle && max == 1472 {
                    assert_eq!(d.len(), 2);
                }
            }
        }
    }

    /// Every value of every frame lands in its bytes: a frame's datagrams decode to the
    /// messages it gave (VMC bundled and split, unbundled, compact; with and without OK; a
    /// frame without a head repeats the last head given), one frame after another.
    #[test]
    fn each_frame_carries_its_own_values() {
        let names: Vec<String> = crate::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let messages = |d: &[Vec<u8>]| -> Vec<OscMessage> {
            let mut out = Vec::new();
            for d in d {
                match rosc::decoder::decode_udp(d).unwrap().1 {
                    OscPacket::Bundle(b) => out.extend(b.content.into_iter().map(|c| match c {
                        OscPacket::Message(m) => m,
                        OscPacket::Bundle(_) => panic!("a bundle in a bundle"),
                    })),
                    OscPacket::Message(m) => out.push(m),
                }
            }
            out
        };
        for (vmc, bundle, max) in [
            (true, true, 9000),
            (true, true, 300),
            (true, false, 1472),
            (false, true, 1472),
        ] {
            let mut e = Encoder::new(&names, vmc, bundle, true, max);
            let mut head = [0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
            for k in 0..6u32 {
                let w: Vec<f32> = (0..52)
                    .map(|i| (i as f32 * 0.013 + k as f32 * 0.1) % 1.0)
                    .collect();
                let given = (k % 3 != 2).then(|| [0.01 * k as f32, 1.2, -0.3, 0.1, 0.2, 0.3, 0.9]);
                if let Some(h) = given {
                    head = h;
                }
                let frame = FrameInfo {
                    weights: &w,
                    time_s: 0.5 + k as f32,
                    head: given,
                    stream_id: 7 + k,
                    frame_number: 100 + k,
                    capture_time_us: 5_000_000_000 + k as u64,
                };
                let ok = k % 2 == 0;
                let got = messages(e.encode_with(&frame, ok));
                let case = format!("vmc {vmc} bundle {bundle} max {max} frame {k}");
                let floats = |m: &OscMessage| -> Vec<f32> {
                    m.args.iter().filter_map(|a| a.clone().float()).collect()
                };
                if !vmc {
                    assert_eq!(got.len(), 1, "{case}");
                    let a = &got[0].args;
                    assert_eq!(a[0], OscType::Int(7 + k as i32), "{case}");
                    assert_eq!(a[1], OscType::Int(100 + k as i32), "{case}");
                    assert_eq!(a[2], OscType::Long(5_000_000_000 + k as i64), "{case}");
                    assert_eq!(floats(&got[0]), w, "{case}");
                    continue;
                }
                assert_eq!(got[0].addr == VMC_OK, ok, "{case}");
                let rest = &got[usize::from(ok)..];
                assert_eq!(rest[0].addr, VMC_TIME, "{case}");
                assert_eq!(floats(&rest[0]), vec![0.5 + k as f32], "{case}");
                let vals: Vec<(String, f32)> = rest
                    .iter()
                    .filter(|m| m.addr == VMC_BLEND_VAL)
                    .map(|m| (m.args[0].clone().string().unwrap(), floats(m)[0]))
                    .collect();
                let want: Vec<(String, f32)> =
                    names.iter().cloned().zip(w.iter().copied()).collect();
                assert_eq!(vals, want, "{case}");
                let bone = rest.iter().find(|m| m.addr == VMC_BONE_POS).unwrap();
                assert_eq!(bone.args[0], OscType::String("Head".into()), "{case}");
                assert_eq!(floats(bone), head.to_vec(), "{case}");
                assert_eq!(rest.last().unwrap().addr, VMC_BLEND_APPLY, "{case}");
            }
        }
    }
}
