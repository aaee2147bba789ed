//! `[record] weights`: every output frame the daemon sends, written to CSV as it goes, so a
//! performance is kept as the engine received it. The sender hands each actor's first
//! output's frames (as sent: after response and names) through an SPSC ring to this thread,
//! which writes them and pushes them to the operating system at least every half second:
//! after `kill -9` the file holds every frame but the last half second's, each line whole but
//! perhaps the last (a kill inside the kernel's write of a flush stops it at a page boundary).
//!
//! Two layouts: `csv` (`time_s,timecode,actor,` then the output's names) and `livelinkface`,
//! the CSV Epic's Live Link Face app exports and Unreal imports (`Timecode,BlendShapeCount,`
//! then the 52 ARKit shapes and the head's and eyes' angles, 61 values).

use super::actors::Roster;
use super::livelink;
use super::pipeline::MAX_SHAPES;
use super::stats::Stats;
use crate::error::{Error, Result};
use ringbuf::traits::Consumer;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// How often what was written is pushed to the operating system.
pub const FLUSH_EVERY: Duration = Duration::from_millis(500);

/// The layout of the weights file (`record.format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightsFormat {
    /// `time_s,timecode,actor,` then one column per name the output sends.
    Csv,
    /// The Live Link Face app's CSV: `Timecode,BlendShapeCount,` then 61 columns.
    Livelinkface,
}

impl std::fmt::Display for WeightsFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            WeightsFormat::Csv => "csv",
            WeightsFormat::Livelinkface => "livelinkface",
        })
    }
}

/// One frame an actor's first output sent.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RecFrame {
    /// The actor's slot.
    pub actor: u32,
    /// Grid time, seconds since the daemon started (VMC's `/VMC/Ext/T`).
    pub t_s: f64,
    /// Output rate, Hz.
    pub rate_hz: f32,
    /// Values sent.
    pub n: usize,
    pub values: [f32; MAX_SHAPES],
    /// Head rotation (x, y, z, w), when known.
    pub head: Option<[f32; 4]>,
    /// The source timecode of the instant shown (frames, NaN = none) and its rate.
    pub timecode: super::pipeline::Timecode,
}

/// The Live Link Face app's column names: the 52 shapes as Unreal spells them, then the
/// angles.
pub fn livelinkface_header() -> String {
    let mut h = String::from("Timecode,BlendShapeCount");
    for s in crate::shapes::ARKIT {
        h.push(',');
        h.push_str(&crate::rig::naming::preset_name(
            s,
            crate::rig::naming::Preset::Unreal,
        ));
    }
    for a in ANGLES {
        h.push(',');
        h.push_str(a);
    }
    h
}

/// A timecode `HH:MM:SS:FF.fff` (UTC time of day; frames at `rate_hz`, with the fraction of
/// a frame), as the Live Link Face app writes it.
pub fn timecode(at: SystemTime, rate_hz: f64) -> String {
    let secs = at
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64();
    let day = secs.rem_euclid(86_400.0);
    let whole = day.floor();
    let frames = (day - whole) * rate_hz;
    let w = whole as u64;
    format!(
        "{:02}:{:02}:{:02}:{:02}.{:03}",
        w / 3600,
        w / 60 % 60,
        w % 60,
        frames.floor() as u64,
        ((frames - frames.floor()) * 1000.0).floor() as u64
    )
}

/// A source timecode (frames since midnight at `rate`, with the fraction) as
/// `HH:MM:SS:FF.fff`, counted at the rate's whole frames a second (a drop-frame timecode is
/// written as its frames counted without drops).
pub fn source_timecode(frames: f64, rate: (i32, i32)) -> String {
    let fps = ((rate.0 as f64 / rate.1.max(1) as f64).round() as u64).max(1);
    let whole = frames.max(0.0).floor();
    let w = whole as u64;
    let secs = w / fps;
    format!(
        "{:02}:{:02}:{:02}:{:02}.{:03}",
        secs / 3600 % 24,
        secs / 60 % 60,
        secs % 60,
        w % fps,
        ((frames - whole) * 1000.0).floor() as u64
    )
}

/// The file an actor's frames go to: `path` itself, or with several actors on the stage,
/// `path` with `-NAME` before its extension.
pub fn actor_path(path: &Path, actor: &str, several: bool) -> PathBuf {
    if !several {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map_or_else(Default::default, |s| s.to_string_lossy());
    let name = match path.extension() {
        Some(e) => format!("{stem}-{actor}.{}", e.to_string_lossy()),
        None => format!("{stem}-{actor}"),
    };
    path.with_file_name(name)
}

/// One actor's open file.
struct File {
    out: std::io::BufWriter<std::fs::File>,
    name: String,
    llf: Option<livelink::Encoder>,
    path: PathBuf,
}

/// Opens (creating or truncating) an actor's file and writes its header.
fn open(
    path: &Path,
    format: WeightsFormat,
    name: &str,
    names: &[String],
    rate_hz: f64,
) -> Result<File> {
    let f = std::fs::File::create(path).map_err(|e| Error::write(path, e))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 16, f);
    let header = match format {
        WeightsFormat::Csv => format!("time_s,timecode,actor,{}", names.join(",")),
        WeightsFormat::Livelinkface => livelinkface_header(),
    };
    writeln!(out, "{header}").map_err(|e| Error::write(path, e))?;
    let llf = (format == WeightsFormat::Livelinkface)
        .then(|| livelink::Encoder::new("", name, names, rate_hz));
    if let Some(e) = &llf {
        if e.matched() < crate::shapes::COUNT {
            tracing::warn!(
                "record: {}: actor {name}'s output sends {} of the 52 ARKit shapes; the others are written as 0",
                path.display(),
                e.matched()
            );
        }
    }
    Ok(File {
        out,
        name: name.to_string(),
        llf,
        path: path.to_path_buf(),
    })
}

/// The recorder thread: frames from the senders' rings to each actor's file, until `stop` and
/// the rings are empty.
#[allow(clippy::too_many_arguments)]
pub(crate) fn record_loop(
    mut rings: Vec<impl Consumer<Item = RecFrame>>,
    path: PathBuf,
    format: WeightsFormat,
    several: bool,
    roster_rx: tokio::sync::watch::Receiver<Roster>,
    wall_start: SystemTime,
    stats: Arc<Stats>,
    stop: Arc<AtomicBool>,
) {
    let mut files: HashMap<u32, File> = HashMap::new();
    let mut failed = super::reject::Once::new();
    let mut last_flush = Instant::now();
    let mut line = String::with_capacity(1024);
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        while let Some(f) = rings.iter_mut().find_map(|r| r.try_pop()) {
            if let std::collections::hash_map::Entry::Vacant(slot) = files.entry(f.actor) {
                let roster = roster_rx.borrow().clone();
                let Some(v) = roster.iter().find(|v| v.slot == f.actor as usize) else {
                    continue;
                };
                let Some(o) = v.outputs.first() else { continue };
                let p = actor_path(&path, v.name(), several);
                match open(&p, format, v.name(), &o.names, o.cfg.rate_hz) {
                    Ok(file) => {
                        tracing::info!(
                            "recording actor {}'s output weights to {}",
                            v.name(),
                            p.display()
                        );
                        slot.insert(file);
                    }
                    Err(e) => {
                        stats.record_errors.fetch_add(1, Ordering::Relaxed);
                        failed.say(p.clone(), || {
                            format!("record: {e}; its frames are not kept")
                        });
                        continue;
                    }
                }
            }
            let Some(file) = files.get_mut(&f.actor) else {
                continue;
            };
            line.clear();
            // The source's timecode where the input carries one, else the wall clock's.
            let tc = if f.timecode.0.is_finite() {
                source_timecode(f.timecode.0, f.timecode.1)
            } else {
                timecode(
                    wall_start + Duration::from_secs_f64(f.t_s.max(0.0)),
                    f.rate_hz as f64,
                )
            };
            use std::fmt::Write as _;
            match &mut file.llf {
                None => {
                    let _ = write!(line, "{},{tc},{}", f.t_s, file.name);
                    for v in &f.values[..f.n] {
                        let _ = write!(line, ",{v}");
                    }
                }
                Some(enc) => {
                    let _ = write!(line, "{tc},{}", livelink::VALUES);
                    for v in enc.values(&f.values[..f.n], f.head) {
                        let _ = write!(line, ",{v}");
                    }
                }
            }
            line.push('\n');
            if let Err(e) = file.out.write_all(line.as_bytes()) {
                stats.record_errors.fetch_add(1, Ordering::Relaxed);
                let p = file.path.clone();
                failed.say(p.clone(), || {
                    format!("record: {}: {e} (counted; output goes on)", p.display())
                });
            } else {
                stats.recorded.fetch_add(1, Ordering::Relaxed);
            }
        }
        if stopping || last_flush.elapsed() >= FLUSH_EVERY {
            for file in files.values_mut() {
                if let Err(e) = file.out.flush() {
                    stats.record_errors.fetch_add(1, Ordering::Relaxed);
                    let p = file.path.clone();
                    failed.say(p.clone(), || {
                        format!("record: {}: {e} (counted; output goes on)", p.display())
                    });
                }
            }
            last_flush = Instant::now();
        }
        if stopping {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timecodes_and_paths() {
        let at = SystemTime::UNIX_EPOCH + Duration::from_secs_f64(86_400.0 * 3.0 + 3723.5);
        assert_eq!(timecode(at, 60.0), "01:02:03:30.000");
        let at = SystemTime::UNIX_EPOCH + Duration::from_secs_f64(59.0 + 0.2575);
        assert_eq!(timecode(at, 60.0), "00:00:59:15.450");
        assert_eq!(source_timecode(864_000.5, (24, 1)), "10:00:00:00.500");
        assert_eq!(
            source_timecode(3600.0 * 30.0 + 61.25, (30000, 1001)),
            "01:00:02:01.250"
        );
        assert_eq!(
            actor_path(Path::new("/r/w.csv"), "ana", false),
            Path::new("/r/w.csv")
        );
        assert_eq!(
            actor_path(Path::new("/r/w.csv"), "ana", true),
            Path::new("/r/w-ana.csv")
        );
        assert_eq!(actor_path(Path::new("w"), "bob", true), Path::new("w-bob"));
        let h = livelinkface_header();
        assert!(h.starts_with("Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,"));
        assert!(h.ends_with(",TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll"));
        assert_eq!(h.split(',').count(), 63);
    }
}

/// What `expressd record --weights` kept.
#[derive(Debug, Clone, Default)]
pub struct WeightsSummary {
    /// Frames written.
    pub frames: u64,
    /// Datagrams that were neither VMC nor Live Link Face, or frames whose names differ from
    /// the first frame's (the file's columns).
    pub bad: u64,
}

/// A frame as `record --weights` assembles it from VMC messages.
#[derive(Default)]
struct Assembling {
    t: Option<f32>,
    names: Vec<String>,
    values: Vec<f32>,
    head: Option<[f32; 4]>,
}

/// `expressd record --weights`: the frames a sender sends to `sock` (VMC, each frame ended by
/// `/VMC/Ext/Blend/Apply`, or Live Link Face packets) to a CSV file in `format`, pushed to disk
/// every half second (after `kill -9` it holds all but the last half second), until `stop`.
/// `rate_hz` numbers the timecode's frames.
pub fn record_weights(
    sock: &std::net::UdpSocket,
    path: &Path,
    format: WeightsFormat,
    rate_hz: f64,
    stop: &AtomicBool,
) -> Result<WeightsSummary> {
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .map_err(|e| Error::Other(e.to_string()))?;
    let mut buf = vec![0u8; 65_536];
    let mut s = WeightsSummary::default();
    let mut file: Option<(File, Vec<String>)> = None;
    let mut cur = Assembling::default();
    let mut last_flush = Instant::now();
    let mut line = String::with_capacity(2048);
    let llf_names: Vec<String> = crate::shapes::ARKIT.iter().map(|n| n.to_string()).collect();
    while !stop.load(Ordering::Relaxed) {
        if last_flush.elapsed() >= FLUSH_EVERY {
            if let Some((f, _)) = &mut file {
                f.out.flush().map_err(|e| Error::write(path, e))?;
            }
            last_flush = Instant::now();
        }
        let Ok((n, src)) = sock.recv_from(&mut buf) else {
            continue;
        };
        let d = &buf[..n];
        // A frame: (subject, time, names, values, head).
        let llf = d.first() == Some(&livelink::VERSION);
        let mut frames: Vec<Heard> = Vec::new();
        if llf {
            match decode_livelink(d) {
                Some((subject, values)) => {
                    let mut names = llf_names.clone();
                    names.extend(ANGLES.iter().map(|a| a.to_string()));
                    frames.push((subject, None, names, values, None));
                }
                None => s.bad += 1,
            }
        } else {
            match rosc::decoder::decode_udp(d) {
                Err(_) => s.bad += 1,
                Ok((_, p)) => {
                    let mut stack = vec![p];
                    let mut msgs = Vec::new();
                    while let Some(p) = stack.pop() {
                        match p {
                            rosc::OscPacket::Bundle(b) => stack.extend(b.content.into_iter().rev()),
                            rosc::OscPacket::Message(m) => msgs.push(m),
                        }
                    }
                    use rosc::OscType::{Float, String as S};
                    for m in msgs {
                        match (m.addr.as_str(), m.args.as_slice()) {
                            (super::osc::VMC_TIME, [Float(t)]) => cur.t = Some(*t),
                            (super::osc::VMC_BLEND_VAL, [S(name), Float(v)]) => {
                                cur.names.push(name.clone());
                                cur.values.push(*v);
                            }
                            (
                                super::osc::VMC_BONE_POS,
                                [S(b), _, _, _, Float(x), Float(y), Float(z), Float(w)],
                            ) if b == "Head" => cur.head = Some([*x, *y, *z, *w]),
                            (super::osc::VMC_BLEND_APPLY, _) => {
                                let f = std::mem::take(&mut cur);
                                if !f.names.is_empty() {
                                    frames.push((src.to_string(), f.t, f.names, f.values, f.head));
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
        for (subject, t, names, values, head) in frames {
            if file.is_none() {
                let lf = if llf {
                    &names[..crate::shapes::COUNT]
                } else {
                    &names[..]
                };
                let f = open(path, format, &subject, lf, rate_hz)?;
                file = Some((f, names.clone()));
            }
            let Some((f, cols)) = &mut file else { continue };
            if *cols != names {
                s.bad += 1;
                continue;
            }
            let now = SystemTime::now();
            let tc = timecode(now, rate_hz);
            line.clear();
            use std::fmt::Write as _;
            match &mut f.llf {
                None => {
                    match t {
                        Some(t) => {
                            let _ = write!(line, "{t},{tc},{subject}");
                        }
                        None => {
                            let _ = write!(line, ",{tc},{subject}");
                        }
                    }
                    for v in &values {
                        let _ = write!(line, ",{v}");
                    }
                }
                Some(enc) => {
                    let _ = write!(line, "{tc},{}", livelink::VALUES);
                    let vals: Vec<f32> = if llf {
                        values.clone()
                    } else {
                        enc.values(&values, head).to_vec()
                    };
                    for v in vals {
                        let _ = write!(line, ",{v}");
                    }
                }
            }
            line.push('\n');
            f.out
                .write_all(line.as_bytes())
                .map_err(|e| Error::write(path, e))?;
            s.frames += 1;
        }
    }
    if let Some((f, _)) = &mut file {
        f.out.flush().map_err(|e| Error::write(path, e))?;
    }
    Ok(s)
}

/// A frame heard: its subject (or sender), time, names, values and head rotation.
type Heard = (String, Option<f32>, Vec<String>, Vec<f32>, Option<[f32; 4]>);

/// The head's and eyes' angle columns of a Live Link Face frame.
const ANGLES: [&str; 9] = [
    "HeadYaw",
    "HeadPitch",
    "HeadRoll",
    "LeftEyeYaw",
    "LeftEyePitch",
    "LeftEyeRoll",
    "RightEyeYaw",
    "RightEyePitch",
    "RightEyeRoll",
];

/// A Live Link Face packet's subject and 61 values (SPEC section 10); none when it is not one.
fn decode_livelink(d: &[u8]) -> Option<(String, Vec<f32>)> {
    let mut at = 1usize;
    let string = |at: &mut usize| -> Option<String> {
        let n = i32::from_be_bytes(d.get(*at..*at + 4)?.try_into().ok()?);
        let n = usize::try_from(n).ok()?;
        let s = std::str::from_utf8(d.get(*at + 4..*at + 4 + n)?)
            .ok()?
            .to_string();
        *at += 4 + n;
        Some(s)
    };
    let _device = string(&mut at)?;
    let subject = string(&mut at)?;
    at += 16;
    if *d.get(at)? as usize != livelink::VALUES || d.len() != at + 1 + 4 * livelink::VALUES {
        return None;
    }
    let values = d[at + 1..]
        .chunks(4)
        .map(|c| f32::from_be_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Some((subject, values))
}
