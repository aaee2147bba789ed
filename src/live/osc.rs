//! OSC out (SPEC section 7): the `vmc` profile (VMC protocol blend shapes, Apply, time, head
//! pose) and the `compact` profile (one message of all weights), bundled and split so no
//! datagram exceeds `max_datagram`, or unbundled. Messages are built once; each frame only
//! overwrites their float arguments and encodes them into reused buffers with `encode_into`,
//! so sending a frame allocates nothing. Also OSC control in.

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
    /// Datagram groups: each a packet (a bundle, or a single message). For VMC, `/VMC/Ext/OK`
    /// is the first message of the first bundle (unbundled: the first packet), taken out for
    /// the frames that do not carry it.
    packets: Vec<OscPacket>,
    /// For each shape, (packet, element) of its message.
    slots: Vec<(usize, usize)>,
    time_slot: (usize, usize),
    /// The messages that carry the head's pose (the bone, the root).
    head_slots: Vec<(usize, usize)>,
    names_packet: OscPacket,
    bufs: Vec<Vec<u8>>,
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
        let mut slots = Vec::new();
        let mut time_slot = (0, 0);
        let mut head_slots = Vec::new();
        for (r, p) in roles.iter().zip(&positions) {
            match r {
                0 | 4 => slots.push(*p),
                2 => time_slot = *p,
                3 => head_slots.push(*p),
                _ => {}
            }
        }
        let mut names_args = Vec::with_capacity(names.len());
        names_args.extend(names.iter().map(|n| OscType::String(n.clone())));
        let bufs = packets
            .iter()
            .map(|p| Vec::with_capacity(size(p) + 64))
            .collect();
        Encoder {
            vmc,
            bundle,
            names: names.to_vec(),
            packets,
            slots,
            time_slot,
            head_slots,
            names_packet: msg("/expressd/names", names_args),
            bufs,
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

    fn message(&mut self, at: (usize, usize)) -> Option<&mut OscMessage> {
        match &mut self.packets[at.0] {
            OscPacket::Bundle(b) => match b.content.get_mut(at.1) {
                Some(OscPacket::Message(m)) => Some(m),
                _ => None,
            },
            OscPacket::Message(m) => Some(m),
        }
    }

    /// Encodes a frame without `/VMC/Ext/OK`; returns the datagrams (valid until the next
    /// call).
    pub fn encode(&mut self, f: &FrameInfo) -> &[Vec<u8>] {
        self.encode_with(f, false)
    }

    /// Encodes a frame, VMC's `/VMC/Ext/OK ,i 1` first when `ok` (the sender asks once a
    /// second); returns the datagrams (valid until the next call). Allocates nothing.
    pub fn encode_with(&mut self, f: &FrameInfo, ok: bool) -> &[Vec<u8>] {
        if self.vmc {
            for k in 0..self.slots.len().min(f.weights.len()) {
                let at = self.slots[k];
                if let Some(m) = self.message(at) {
                    m.args[1] = OscType::Float(f.weights[k]);
                }
            }
            let ts = self.time_slot;
            if let Some(m) = self.message(ts) {
                m.args[0] = OscType::Float(f.time_s);
            }
            if let Some(h) = f.head {
                for k in 0..self.head_slots.len() {
                    let hs = self.head_slots[k];
                    if let Some(m) = self.message(hs) {
                        for (i, v) in h.iter().enumerate() {
                            m.args[1 + i] = OscType::Float(*v);
                        }
                    }
                }
            }
        } else if let Some(&at) = self.slots.first() {
            let w: &[f32] = f.weights;
            if let Some(m) = self.message(at) {
                m.args[0] = OscType::Int(f.stream_id as i32);
                m.args[1] = OscType::Int(f.frame_number as i32);
                m.args[2] = OscType::Long(f.capture_time_us as i64);
                for (k, v) in w.iter().enumerate() {
                    if let Some(a) = m.args.get_mut(3 + k) {
                        *a = OscType::Float(*v);
                    }
                }
            }
        }
        // A bundled frame without OK takes it out of the first bundle for this encoding (the
        // bundle's vector keeps its capacity, so this allocates nothing); unbundled, its
        // datagram is left out.
        let drop_ok = self.vmc && !ok;
        let held = match (drop_ok && self.bundle, self.packets.first_mut()) {
            (true, Some(OscPacket::Bundle(b))) if !b.content.is_empty() => {
                Some(b.content.remove(0))
            }
            _ => None,
        };
        for (p, buf) in self.packets.iter().zip(self.bufs.iter_mut()) {
            buf.clear();
            let _ = rosc::encoder::encode_into(p, buf);
        }
        if let (Some(m), Some(OscPacket::Bundle(b))) = (held, self.packets.first_mut()) {
            b.content.insert(0, m);
        }
        if drop_ok && !self.bundle {
            &self.bufs[1..]
        } else {
            &self.bufs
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
}
