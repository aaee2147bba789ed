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
