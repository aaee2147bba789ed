//! Live Link Face out (SPEC section 10), through the real binary: an actor sends the same
//! frames as VMC and as Live Link Face; every Live Link Face packet is decoded by a strict
//! byte-level reader of the SPEC's layout written here, and by PyPI's `pylivelinkface`, and
//! compared with the VMC frame of the same instant.

mod common;

use common::{Served, StageAssets};
use expressd::shapes::ARKIT;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// One Live Link Face packet, read strictly: every length checked, nothing left over.
#[derive(Debug, Clone)]
struct Packet {
    device: String,
    subject: String,
    frame: i32,
    subframe: f32,
    rate: (i32, i32),
    values: Vec<f32>,
}

fn read_packet(d: &[u8]) -> Result<Packet, String> {
    let mut at = 0usize;
    let mut take = |n: usize, what: &str| -> Result<&[u8], String> {
        let s = d
            .get(at..at + n)
            .ok_or_else(|| format!("truncated at {what} (byte {at} of {})", d.len()))?;
        at += n;
        Ok(s)
    };
    let version = take(1, "version")?[0];
    if version != 6 {
        return Err(format!("version {version}"));
    }
    let mut string = |what: &str| -> Result<String, String> {
        let n = i32::from_be_bytes(take(4, what)?.try_into().unwrap());
        if n < 0 {
            return Err(format!("{what} length {n}"));
        }
        String::from_utf8(take(n as usize, what)?.to_vec()).map_err(|e| format!("{what}: {e}"))
    };
    let device = string("device id")?;
    let subject = string("subject")?;
    let i32_at = |s: &[u8]| i32::from_be_bytes(s.try_into().unwrap());
    let frame = i32_at(take(4, "frame")?);
    let subframe = f32::from_be_bytes(take(4, "subframe")?.try_into().unwrap());
    let rate = (i32_at(take(4, "rate")?), i32_at(take(4, "rate")?));
    let count = take(1, "count")?[0] as usize;
    if count != 61 {
        return Err(format!("{count} values"));
    }
    let values = (0..count)
        .map(|_| take(4, "values").map(|s| f32::from_be_bytes(s.try_into().unwrap())))
        .collect::<Result<Vec<f32>, String>>()?;
    if at != d.len() {
        return Err(format!("{} bytes after the values", d.len() - at));
    }
    Ok(Packet {
        device,
        subject,
        frame,
        subframe,
        rate,
        values,
    })
}

/// A VMC frame: its time, head rotation and weights by name.
#[derive(Debug, Default, Clone)]
struct Vmc {
    t: f32,
    head: Option<[f32; 4]>,
    weights: Vec<(String, f32)>,
}

/// Every datagram arriving on `sock` until `until`.
fn datagrams(sock: UdpSocket, until: Instant) -> Vec<Vec<u8>> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut out = Vec::new();
    let mut buf = vec![0u8; 65_536];
    while Instant::now() < until {
        if let Ok(n) = sock.recv(&mut buf) {
            out.push(buf[..n].to_vec());
        }
    }
    out
}

fn vmc_frames(dgrams: &[Vec<u8>]) -> Vec<Vmc> {
    let mut frames = Vec::new();
    let mut cur = Vmc::default();
    for d in dgrams {
        for m in common::osc_messages(d) {
            use rosc::OscType::{Float, String as S};
            match (m.addr.as_str(), m.args.as_slice()) {
                ("/VMC/Ext/Blend/Val", [S(n), Float(v)]) => cur.weights.push((n.clone(), *v)),
                ("/VMC/Ext/Bone/Pos", [S(_), _, _, _, Float(x), Float(y), Float(z), Float(w)]) => {
                    cur.head = Some([*x, *y, *z, *w])
                }
                ("/VMC/Ext/T", [Float(t)]) => cur.t = *t,
                ("/VMC/Ext/Blend/Apply", []) => frames.push(std::mem::take(&mut cur)),
                _ => {}
            }
        }
    }
    frames
}

/// The head at rest in stage axes (x across the face, y up, z forward; stage Z up, facing +Y).
fn rest() -> Matrix3<f64> {
    Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0)
}

#[test]
fn live_link_face_carries_the_vmc_frames() {
    let a = StageAssets::get();
    let vmc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let llf = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[log]\nstatus_interval_s = 0.5\n\
         [[actor]]\nname = \"ana\"\nexpression = \"happy\"\nintensity = 0.8\n\
         [[actor.output]]\ntargets = [\"{}\"]\nrate_hz = 60.0\n\
         [[actor.output]]\nprofile = \"livelink\"\ntargets = [\"{}\"]\nrate_hz = 60.0\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
        vmc.local_addr().unwrap(),
        llf.local_addr().unwrap(),
    );
    let mut d = Served::start_text(&text, &[]);
    let until = Instant::now() + Duration::from_secs(5);
    let (rv, rl) = (
        std::thread::spawn(move || datagrams(vmc, until)),
        std::thread::spawn(move || datagrams(llf, until)),
    );
    let _replay = d.replay_loop(&a.take);
    let vmc = vmc_frames(&rv.join().unwrap());
    let llf: Vec<Vec<u8>> = rl.join().unwrap();
    d.drain();
    let log = d.stop();
    assert!(
        vmc.len() > 150 && llf.len() > 150,
        "{} VMC, {} LLF: {log}",
        vmc.len(),
        llf.len()
    );

    let packets: Vec<Packet> = llf
        .iter()
        .map(|p| {
            read_packet(p).unwrap_or_else(|e| panic!("a packet the SPEC's layout refuses: {e}"))
        })
        .collect();
    let first = &packets[0];
    assert_eq!(first.device.len(), 36, "{first:?}");
    assert!(
        first.device.split('-').map(str::len).eq([8, 4, 4, 4, 12]),
        "a UUID: {}",
        first.device
    );
    // Frame times count up by one per packet at the output rate.
    for w in packets.windows(2) {
        assert_eq!(
            w[1].frame,
            w[0].frame + 1,
            "{:?} then {:?}",
            w[0].frame,
            w[1].frame
        );
    }
    for p in &packets {
        assert_eq!(
            (p.subject.as_str(), p.rate, p.subframe),
            ("ana", (60, 1), 0.0)
        );
        assert_eq!(p.device, first.device);
    }

    // Each VMC frame and the Live Link Face packet of the same tick (60 Hz out of 120: the
    // frame sent at tick k is number k / 2).
    let by_frame: std::collections::HashMap<i32, &Packet> =
        packets.iter().map(|p| (p.frame, p)).collect();
    let mut matched = 0;
    let mut moving = 0;
    let mut turned = 0;
    for f in &vmc {
        let tick = (f.t as f64 * 120.0).round() as i32;
        let Some(p) = by_frame.get(&(tick / 2)) else {
            continue;
        };
        matched += 1;
        let mut arkit = [0f32; 52];
        for (name, v) in &f.weights {
            if let Some(k) = ARKIT.iter().position(|n| n == name) {
                arkit[k] = *v;
            }
        }
        assert_eq!(&p.values[..52], &arkit[..], "weights at t = {}", f.t);
        if arkit.iter().any(|&v| v > 0.01) {
            moving += 1;
        }
        // The eyes, from the eyeLook shapes at 30 degrees for a whole shape.
        let r = std::f32::consts::PI / 6.0;
        let eyes = [
            (arkit[3] - arkit[2]) * r,
            (arkit[4] - arkit[1]) * r,
            0.0,
            (arkit[9] - arkit[10]) * r,
            (arkit[11] - arkit[8]) * r,
            0.0,
        ];
        for (got, want) in p.values[55..].iter().zip(eyes) {
            assert!(
                (got - want).abs() < 1e-6,
                "eyes {:?} vs {eyes:?}",
                &p.values[55..]
            );
        }
        // The head: the angles, composed again (yaw about the head's up axis, then pitch
        // across, then roll forward, from the head at rest), give VMC's rotation.
        let Some([x, y, z, w]) = f.head else {
            assert_eq!(&p.values[52..55], &[0.0; 3]);
            continue;
        };
        // Before the first head (the first ticks, when the replay had not begun), VMC sends
        // no rotation and Live Link Face the head at rest.
        if [x, y, z, w] == [0.0, 0.0, 0.0, 1.0] && p.values[52..55] == [0.0; 3] {
            continue;
        }
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            w as f64, x as f64, y as f64, z as f64,
        ));
        let (yaw, pitch, roll) = (
            p.values[52] as f64,
            p.values[53] as f64,
            p.values[54] as f64,
        );
        let composed = rest()
            * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
            * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
        let want = q.to_rotation_matrix();
        // Rotation between the two, as an angle (|R1 - R2| = 2 sqrt 2 sin(angle / 2)):
        // within 1e-4 rad.
        let between = 2.0 * ((want.matrix() - composed).norm() / 8f64.sqrt()).asin();
        assert!(between < 1e-4, "head off by {between} rad at t = {}", f.t);
        if yaw.abs() + pitch.abs() + roll.abs() > 0.005 {
            turned += 1;
        }
    }
    assert!(
        matched * 10 >= vmc.len() * 9,
        "{matched} of {} VMC frames found",
        vmc.len()
    );
    assert!(
        moving * 2 > matched,
        "only {moving} of {matched} frames move"
    );
    assert!(
        turned * 2 > matched,
        "the head turns in only {turned} of {matched} frames"
    );

    // PyPI's pylivelinkface reads the same packets (it assumes a 36-byte device id).
    if !common::python_has("pylivelinkface") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("packets.bin");
    let some: Vec<&Vec<u8>> = llf.iter().step_by(llf.len() / 20).collect();
    let mut blob = Vec::new();
    for p in &some {
        blob.extend_from_slice(&(p.len() as u32).to_le_bytes());
        blob.extend_from_slice(p);
    }
    std::fs::write(&file, blob).unwrap();
    let script = r#"
import json, struct, sys
from pylivelinkface import PyLiveLinkFace
data = open(sys.argv[1], "rb").read()
at, out = 0, []
while at < len(data):
    n = struct.unpack("<I", data[at:at + 4])[0]
    ok, face = PyLiveLinkFace.decode(data[at + 4:at + 4 + n])
    at += 4 + n
    out.append({"ok": ok, "name": face.name, "uuid": face.uuid, "fps": face.fps,
                "den": face._denominator, "frame": face._frames, "values": list(face._blend_shapes)})
print(json.dumps(out))
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let faces: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(faces.len(), some.len());
    for (face, raw) in faces.iter().zip(&some) {
        let p = read_packet(raw).unwrap();
        assert_eq!(face["ok"], true, "{face}");
        assert_eq!(face["name"], "ana");
        // pylivelinkface reads the device id's length byte (36, "$") as its first character.
        assert_eq!(face["uuid"].as_str().unwrap(), format!("${}", p.device));
        assert_eq!(
            (face["fps"].as_i64(), face["den"].as_i64()),
            (Some(60), Some(1))
        );
        assert_eq!(face["frame"].as_i64(), Some(p.frame as i64));
        let values: Vec<f32> = face["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(values, p.values);
    }
}

/// `profile = "livelink"` with no targets sends to Live Link Face's port on this machine, and
/// the start line says so; written targets are kept.
#[test]
fn a_live_link_output_defaults_to_port_11111() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("expressd.toml");
    for (text, want) in [
        (
            "[output]\nprofile = \"livelink\"\n",
            "sending livelink at 60 Hz to 127.0.0.1:11111",
        ),
        (
            "[output]\nprofile = \"livelink\"\ntargets = [\"127.0.0.1:9\"]\n",
            "sending livelink at 60 Hz to 127.0.0.1:9;",
        ),
    ] {
        std::fs::write(
            &cfg,
            format!("{text}[input]\nbind = \"127.0.0.1:0\"\n[control]\nlisten = \"\"\n[state]\nkeep = false\n"),
        )
        .unwrap();
        let mut child = std::process::Command::new(common::bin())
            .args(["serve", "--config"])
            .arg(&cfg)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let line = std::io::BufRead::lines(std::io::BufReader::new(err))
            .map_while(Result::ok)
            .find(|l| l.starts_with("expressd: listening"));
        let _ = child.kill();
        let _ = child.wait();
        let line = line.expect("a start line");
        assert!(line.contains(want), "{line}");
    }
}

/// Live Link Face in: packets written by PyPI's `pylivelinkface` (Epic's app's format, not
/// expressd's encoder) for two subjects, each an actor's, come out of the daemon as VMC: the
/// actor at intensity 0 sends exactly the weights the phone sent; the actor at intensity 1
/// sends them with the built-in weight-space model's expression added (the trajectory an engine
/// of the same model and seed makes, one step per tick, clamped to [0, 1]); both send the head
/// the phone's angles describe. A third subject is no actor's (counted as unclaimed), and
/// packets of another version, another count or a cut-off string are counted as malformed by
/// cause. Then two SIGHUPs, and the phones send again: the same faces, the expression's
/// trajectory going on where it was.
#[test]
fn live_link_face_in_gets_expression_added_per_subject() {
    if !common::python_has("pylivelinkface") {
        return;
    }
    let model = expressd::live::builtin::weights_model(false).unwrap();
    let (_, rig) = expressd::live::builtin::assets(false).unwrap();
    let calm = UdpSocket::bind("127.0.0.1:0").unwrap();
    let glad = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "[input]\nformat = \"livelink\"\nbind = \"127.0.0.1:0\"\n[control]\nlisten = \"127.0.0.1:0\"\n[log]\nstatus_interval_s = 0.5\n\
         [expression]\nseed = 11\n[monitor]\nlisten = \"127.0.0.1:0\"\n\
         [[actor]]\nname = \"calm\"\nlivelink_subject = \"PhoneA\"\nintensity = 0.0\n\
         [[actor.output]]\ntargets = [\"{}\"]\nrate_hz = 120.0\n\
         [[actor]]\nname = \"glad\"\nlivelink_subject = \"PhoneB\"\nexpression = \"happy\"\nintensity = 1.0\n\
         [[actor.output]]\ntargets = [\"{}\"]\nrate_hz = 120.0\n",
        calm.local_addr().unwrap(),
        glad.local_addr().unwrap(),
    );
    let mut d = Served::start_text(&text, &[]);
    let start = d.log.join("\n");
    assert!(
        start.contains("livelink on 127.0.0.1:"),
        "the start line names the input: {start}"
    );
    // Output at the synthesis rate, so each frame is one tick's (lower rates average ticks).
    // What the phones send: a weight per shape (exact in f32), and the head's angles.
    let sent: Vec<f32> = (0..52).map(|k| (8 + (k * 5) % 40) as f32 / 64.0).collect();
    let angles = [0.125f32, -0.0625, 0.03125];
    let script = r#"
import socket, struct, sys, time, uuid
from pylivelinkface import PyLiveLinkFace, FaceBlendShape
port, weights, angles = int(sys.argv[1]), [float(x) for x in sys.argv[2].split(",")], [float(x) for x in sys.argv[3].split(",")]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
faces = [PyLiveLinkFace(name=n, uuid=str(uuid.uuid4()), fps=60) for n in ("PhoneA", "PhoneB", "PhoneC")]
for f in faces:
    for k, w in enumerate(weights):
        f.set_blendshape(FaceBlendShape(k), w, no_filter=True)
    for k, a in enumerate(angles):
        f.set_blendshape(FaceBlendShape(52 + k), a, no_filter=True)
good = faces[0].encode()
# Malformed: another version; 60 values; a subject whose length runs past the datagram; a byte
# after the last value; a first value that is NaN.
at = 4 + 37 + 4 + 6 + 16
bad = [bytes([5]) + good[1:], good[:at] + bytes([60]) + good[at + 1:-4],
       good[:4 + 37 + 4 + 3], good + bytes([0]), good[:at + 1] + struct.pack(">f", float("nan")) + good[at + 5:]]
for b in bad:
    sock.sendto(b, ("127.0.0.1", port))
t0 = time.monotonic()
for k in range(180):
    for f in faces:
        sock.sendto(f.encode(), ("127.0.0.1", port))
    time.sleep(max(0.0, t0 + (k + 1) / 60 - time.monotonic()))
"#;
    let join = |v: &[f32]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    // Collected while the phones send (after they stop, the held face eases to neutral).
    let port = d.input.port().to_string();
    let send = || {
        let sending = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let collect = |sock: UdpSocket| {
            let sending = sending.clone();
            std::thread::spawn(move || {
                let mut all = Vec::new();
                while sending.load(std::sync::atomic::Ordering::Relaxed) {
                    all.extend(datagrams(
                        sock.try_clone().unwrap(),
                        Instant::now() + Duration::from_millis(50),
                    ));
                }
                all
            })
        };
        let (rc, rg) = (
            collect(calm.try_clone().unwrap()),
            collect(glad.try_clone().unwrap()),
        );
        let out = std::process::Command::new("python3")
            .args(["-c", script, &port, &join(&sent), &join(&angles)])
            .output()
            .unwrap();
        sending.store(false, std::sync::atomic::Ordering::Relaxed);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (
            vmc_frames(&rc.join().unwrap()),
            vmc_frames(&rg.join().unwrap()),
        )
    };
    let (calm, glad) = send();
    // Two reloads of the same stage keep both actors as they are (the glad actor's expression
    // goes on where it was, checked below).
    for _ in 0..2 {
        d.hup();
    }
    // The phones start again: the second stream is taken as the first was.
    let (calm2, glad2) = send();
    // Calibrate does not apply to weights in, and the daemon says so.
    let control: std::net::SocketAddr = start
        .split("OSC control on ")
        .nth(1)
        .and_then(|r| r.split([';', ',', ' ']).next())
        .and_then(|a| a.parse().ok())
        .expect("the control address in the start line");
    let m = rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/expressd/calibrate".into(),
        args: vec![],
    });
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .send_to(&rosc::encoder::encode(&m).unwrap(), control)
        .unwrap();
    assert!(
        d.wait_line(
            |l| l.contains("calibrate in the Live Link Face app"),
            Duration::from_secs(10)
        )
        .is_some(),
        "no word on calibrate: {}",
        d.log.join("\n")
    );
    // The monitor: every packet of each phone in, no markers to show, the damaged ones by cause.
    let (code, body) = common::http(common::monitor_addr(&mut d), "GET", "/api/status", "", "");
    assert_eq!(code, 200, "{body}");
    let status: serde_json::Value = serde_json::from_str(&body).unwrap();
    let actors = status["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 2, "{status}");
    for a in actors {
        assert_eq!(a["frames_in"], 360, "{a}");
        assert_eq!(
            (&a["markers_rig"], &a["markers_seen"]),
            (&0.into(), &0.into()),
            "{a}"
        );
    }
    assert_eq!(status["malformed"]["version"], 2, "{}", status["malformed"]);
    d.drain();
    let log = d.stop();

    // The frames carrying the phone's face: from the first that moves to the last before the
    // stalled stream eases out (the hold keeps the last frame exactly).
    let live = |frames: &[Vmc]| -> Vec<(i64, [f32; 52], [f32; 4])> {
        frames
            .iter()
            .filter_map(|f| {
                let mut w = [0f32; 52];
                for (name, v) in &f.weights {
                    w[ARKIT.iter().position(|n| n == name)?] = *v;
                }
                // Before the first frame, VMC carries the head at rest.
                let h = f.head.filter(|h| *h != [0.0, 0.0, 0.0, 1.0])?;
                Some(((f.t as f64 * 120.0).round() as i64, w, h))
            })
            .collect()
    };
    let (calm, glad) = (live(&calm), live(&glad));
    assert!(
        calm.len() > 300 && glad.len() > 300,
        "{} and {}: {log}",
        calm.len(),
        glad.len()
    );
    for (tick, w, h) in &calm {
        assert_eq!(
            &w[..],
            &sent[..],
            "calm at tick {tick}: the phone's weights, unchanged"
        );
        let a = expressd::live::livelink::head_angles(*h);
        for (g, s) in a.iter().zip(angles) {
            assert!((g - s).abs() < 1e-4, "head {a:?} vs {angles:?}");
        }
    }

    // The engine glad's core runs: the same model, emotions and seed (expression.seed + slot).
    let emotions: Vec<String> = model.emotions.keys().cloned().collect();
    let mut engine = expressd::synthesis::Engine::new(
        &model,
        &emotions,
        expressd::synthesis::PatchParams::default(),
        12,
    )
    .unwrap();
    let mut mix = vec![0f32; emotions.len()];
    mix[emotions.iter().position(|e| e == "happy").unwrap()] = 1.0;
    let expression: Vec<Vec<f32>> = (0..120 * 120)
        .map(|_| engine.step_active(&mix).to_vec())
        .collect();
    let with = |j: usize| -> [f32; 52] {
        std::array::from_fn(|k| {
            let e = model
                .shapes
                .iter()
                .position(|s| s == ARKIT[k])
                .filter(|_| rig.shapes.iter().any(|r| r == ARKIT[k]))
                .map_or(0.0, |i| expression[j][i]);
            (sent[k] + e).clamp(0.0, 1.0)
        })
    };
    // The engine step of the first frame fixes how the ticks are numbered; every later frame
    // must then be that many steps on.
    let (t0, w0, _) = glad[0];
    let j0 = (0..expression.len())
        .find(|&j| with(j) == w0)
        .unwrap_or_else(|| {
            panic!("no step of the model's trajectory gives glad's first frame {w0:?}")
        });
    let mut moved = 0;
    for (tick, w, _) in &glad {
        let j = (j0 as i64 + tick - t0) as usize;
        assert_eq!(*w, with(j), "glad at tick {tick} (step {j})");
        moved += w
            .iter()
            .zip(&sent)
            .filter(|(a, b)| (*a - *b).abs() > 0.01)
            .count();
    }
    assert!(
        moved > glad.len() * 3,
        "the expression moves {moved} weights in {} frames",
        glad.len()
    );
    // The second time the phones send, once the face has eased back in (the last 1.25 s):
    // calm is the phone's face again, and glad the same trajectory, as many steps on as ticks.
    let settled = |frames: Vec<(i64, [f32; 52], [f32; 4])>| {
        let last = frames.last().map_or(0, |f| f.0);
        frames
            .into_iter()
            .filter(|f| f.0 > last - 150)
            .collect::<Vec<_>>()
    };
    let (calm2, glad2) = (settled(live(&calm2)), settled(live(&glad2)));
    assert!(
        calm2.len() > 120 && glad2.len() > 120,
        "{} and {}",
        calm2.len(),
        glad2.len()
    );
    for (tick, w, _) in &calm2 {
        assert_eq!(&w[..], &sent[..], "calm at tick {tick}, the second time");
    }
    for (tick, w, _) in &glad2 {
        let j = (j0 as i64 + tick - t0) as usize;
        assert_eq!(
            *w,
            with(j),
            "glad at tick {tick} (step {j}), the second time"
        );
    }

    // Each actor's status line names its subject and that no markers come in.
    for who in ["actor calm (subject PhoneA)", "actor glad (subject PhoneB)"] {
        assert!(
            log.lines()
                .any(|l| l.contains(who) && l.contains("rig markers seen - (weights in)")),
            "{who}: {log}"
        );
    }
    assert!(log.contains("receive-based only"), "{log}");
    // The third phone, and the damaged packets, are counted and named.
    assert!(
        log.contains("Live Link Face subject \"PhoneC\" is no actor's"),
        "{log}"
    );
    // Five damaged packets each time the phones sent: each counted once, by its cause.
    assert!(
        log.contains("bad 10 (version 2, length 2, not_finite 2, marker_count 2, truncated 2)"),
        "{log}"
    );
    // Every packet of the third phone (180 each time) counted as no actor's.
    let stopped = log.lines().rfind(|l| l.contains("stopped:")).unwrap_or("");
    assert!(stopped.contains("unclaimed 360"), "{stopped}");
}

/// Live Link Face input at `--check`: with no bind written it listens where the app sends
/// (port 11111, every interface) and says that its expression is in weight space; two actors
/// that both take the first subject, two that claim one subject, a marker-space model, and an
/// output sent back into the input are refused (exit 2) by name.
#[test]
fn live_link_face_input_is_checked() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("expressd.toml");
    let check = |text: &str| {
        std::fs::write(&cfg, text).unwrap();
        let out = common::output_within(
            std::process::Command::new(common::bin())
                .args(["serve", "--check", "--config"])
                .arg(&cfg),
            120.0,
        );
        let all = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.code(), all)
    };
    let base = "[input]\nformat = \"livelink\"\n[control]\nlisten = \"\"\n";
    let (code, said) = check(base);
    assert_eq!(code, Some(0), "{said}");
    assert!(said.contains("0.0.0.0:11111"), "{said}");
    assert!(
        said.contains("expression in weight space (Live Link Face weights in)"),
        "{said}"
    );
    let two = |x: &str, y: &str| {
        format!("{base}[[actor]]\nname = \"ana\"\n{x}[[actor]]\nname = \"bob\"\n{y}")
    };
    for (k, (text, says)) in [
        (
            two("", ""),
            "actor[1].livelink_subject: actors \"ana\" and \"bob\" both take the first subject heard",
        ),
        (
            two("livelink_subject = \"iPhone\"\n", "livelink_subject = \"iPhone\"\n"),
            "both claim subject \"iPhone\"",
        ),
        (
            format!("{base}[model]\npath = {:?}\n", a.model.to_str().unwrap()),
            "Live Link Face input carries weights, not markers",
        ),
        (
            format!("{base}[output]\nprofile = \"livelink\"\n"),
            "is this daemon's own input",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let (code, said) = check(&text);
        assert_eq!(code, Some(2), "case {k}: {said}");
        assert!(said.contains(says), "case {k}: wanted {says:?} in {said}");
    }
}

/// The frame time of a Live Link Face packet is the capture's timecode when the input carries
/// one: `expressd replay` sends film timecode (24 frames a second, from 10:00:00:00) in a Vicon
/// server's Timecode and in NatNet's SMPTE fields, and the packets' rate is then 24/1 and their
/// frame times run at 24 frames a second from ten o'clock, 0.4 of a frame per packet at 60 Hz
/// (NatNet's timecode says no rate: it is learnt once a whole second has gone by). Without a
/// timecode they count the output's ticks (`live_link_face_carries_the_vmc_frames`).
#[test]
fn live_link_face_frame_time_is_the_source_timecode() {
    let a = StageAssets::get();
    for format in ["vicon", "natnet"] {
        let llf = UdpSocket::bind("127.0.0.1:0").unwrap();
        let (vicon, input) = match format {
            "vicon" => {
                let (server, at) = common::vicon_server(&a.take, &["--loop"]);
                (
                    Some(server),
                    format!("format = \"vicon\"\nserver = \"{at}\""),
                )
            }
            _ => (None, "format = \"natnet\"".to_string()),
        };
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("sent.csv");
        let mut d = Served::start(
            a,
            &llf,
            0.5,
            &[
                ("input", &input),
                ("output", "profile = \"livelink\"\nrate_hz = 60.0"),
                ("record", &format!("weights = {:?}", csv.to_str().unwrap())),
            ],
        );
        let _natnet = vicon.is_none().then(|| {
            common::Kill(
                std::process::Command::new(common::bin())
                    .arg("replay")
                    .arg(&a.take)
                    .args(["--format", "natnet", "--to", &d.input.to_string(), "--loop"])
                    .stdout(std::process::Stdio::null())
                    .spawn()
                    .unwrap(),
            )
        });
        let packets: Vec<Packet> = datagrams(llf, Instant::now() + Duration::from_secs(4))
            .iter()
            .map(|p| read_packet(p).unwrap())
            .collect();
        d.drain();
        let log = d.stop();
        // The packets once the stream is live and its timecode read (before: the tick's).
        let timed: Vec<&Packet> = packets.iter().filter(|p| p.rate == (24, 1)).collect();
        assert!(
            timed.len() > 100,
            "{format}: {} of {} packets timed by the timecode: {log}",
            timed.len(),
            packets.len()
        );
        let ten = 10.0 * 3600.0 * 24.0;
        let t = |p: &Packet| p.frame as f64 + p.subframe as f64;
        // After the first half second, while the clock mapping settles on the stream's fastest
        // arrivals.
        let rest = &timed[30..];
        for w in rest.windows(2) {
            let (x, y) = (t(w[0]), t(w[1]));
            // (The first instant shown may be a little before the take's first frame.)
            assert!(
                x >= ten - 1.0 && x < ten + 3600.0 * 24.0,
                "{format}: {x}: not from 10:00:00:00"
            );
            // Forward every packet (the instant shown moves by a tick when the delay or the
            // clock mapping does).
            assert!(
                y - x > 0.1 && y - x < 0.7,
                "{format}: {x} then {y}: not 24 frames a second at 60 Hz"
            );
        }
        let mean = (t(rest[rest.len() - 1]) - t(rest[0])) / (rest.len() - 1) as f64;
        assert!(
            (mean - 0.4).abs() < 0.01,
            "{format}: {mean} frames per packet, not 24/60"
        );
        // The weights recorded carry the same timecode (at 24 frames a second: FF below 24).
        let text = std::fs::read_to_string(&csv).unwrap();
        let codes: Vec<&str> = text
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(1))
            .filter(|c| c.starts_with("10:00:0"))
            .collect();
        assert!(
            codes.len() > 100,
            "{format}: {} lines at 10:00:0x: {text:.400}",
            codes.len()
        );
        assert!(
            codes.iter().all(|c| c[9..11].parse::<u32>().unwrap() < 24),
            "{codes:?}"
        );
    }
}

/// A Live Link Face weight outside 0..1 (no phone sends one; a hand-written sender might) is
/// cut to 0..1 before the expression is added, every such packet is counted, and the first is
/// named with its subject, its shape and its value.
#[test]
fn live_link_face_weights_outside_0_1_are_cut_counted_and_named() {
    if !common::python_has("pylivelinkface") {
        return;
    }
    let out = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "[input]\nformat = \"livelink\"\nbind = \"127.0.0.1:0\"\n[control]\nlisten = \"\"\n[log]\nstatus_interval_s = 0.5\n\
         [[actor]]\nname = \"ana\"\nintensity = 0.0\n\
         [[actor.output]]\ntargets = [\"{}\"]\nrate_hz = 120.0\n",
        out.local_addr().unwrap(),
    );
    let d = Served::start_text(&text, &[]);
    // 140 packets at 60 Hz: eyeBlinkLeft 1.5 and eyeBlinkRight -0.25 in packets 50-89, back
    // to 0.5 for 30, then a second burst (1.2 and -0.1) in the last 20.
    let script = r#"
import socket, sys, time, uuid
from pylivelinkface import PyLiveLinkFace, FaceBlendShape
port = int(sys.argv[1])
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
f = PyLiveLinkFace(name="PhoneA", uuid=str(uuid.uuid4()), fps=60)
for k in range(52):
    f.set_blendshape(FaceBlendShape(k), 0.5, no_filter=True)
t0 = time.monotonic()
for k in range(140):
    left, right = {50: (1.5, -0.25), 90: (0.5, 0.5), 120: (1.2, -0.1)}.get(k, (None, None))
    if left is not None:
        f.set_blendshape(FaceBlendShape.EyeBlinkLeft, left, no_filter=True)
        f.set_blendshape(FaceBlendShape.EyeBlinkRight, right, no_filter=True)
    sock.sendto(f.encode(), ("127.0.0.1", port))
    time.sleep(max(0.0, t0 + (k + 1) / 60 - time.monotonic()))
"#;
    let port = d.input.port().to_string();
    let reader = {
        let out = out.try_clone().unwrap();
        std::thread::spawn(move || datagrams(out, Instant::now() + Duration::from_secs(4)))
    };
    let sent = std::process::Command::new("python3")
        .args(["-c", script, &port])
        .output()
        .unwrap();
    assert!(
        sent.status.success(),
        "{}",
        String::from_utf8_lossy(&sent.stderr)
    );
    let frames = vmc_frames(&reader.join().unwrap());
    let log = d.stop();
    let weight = |f: &Vmc, name: &str| {
        f.weights
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| *v)
            .unwrap_or(f32::NAN)
    };
    // The frames showing the phone's face (jawOpen as sent; before the first packet and as
    // the stalled stream eases out, it is not). Cut at the input, the left eye goes from 0.5
    // to 1 as the right goes to 0, and the frames between two packets (each the two packets
    // mixed) keep the sum at 1; cut only at the output, 0.5 to 1.5 and 0.5 to -0.25 mixed
    // would not.
    let live: Vec<(f32, f32)> = frames
        .iter()
        .filter(|f| weight(f, "jawOpen") == 0.5)
        .map(|f| (weight(f, "eyeBlinkLeft"), weight(f, "eyeBlinkRight")))
        .collect();
    for (l, r) in &live {
        assert!((l + r - 1.0).abs() < 1e-5, "left {l}, right {r}");
    }
    let shut = live.iter().filter(|w| **w == (1.0, 0.0)).count();
    let between = live.iter().filter(|(l, _)| *l > 0.55 && *l < 0.95).count();
    // Both bursts are cut; between them the eyes are back at 0.5 (a cut does not stick).
    let first = live
        .iter()
        .position(|w| *w == (1.0, 0.0))
        .unwrap_or(live.len());
    let open_again = live[first..].iter().position(|w| *w == (0.5, 0.5));
    let shut_again = open_again.map_or(0, |k| {
        live[first + k..]
            .iter()
            .filter(|w| **w == (1.0, 0.0))
            .count()
    });
    assert!(
        shut > 30 && between > 0 && open_again.is_some() && shut_again > 10,
        "{shut} frames with the phone's left eye shut, {between} on the way, open again: {open_again:?}, then {shut_again} shut again, of {}",
        live.len()
    );
    assert!(
        log.contains(
            "Live Link Face subject \"PhoneA\" sends eyeBlinkLeft = 1.5, outside 0..1: such weights are cut to 0..1"
        ),
        "{log}"
    );
    // The second burst is counted with the first, and not said again.
    assert_eq!(log.matches("outside 0..1").count(), 1, "{log}");
    let stopped = log.lines().rfind(|l| l.contains("stopped:")).unwrap_or("");
    assert!(stopped.contains("out-of-range 60"), "{stopped}");
}
