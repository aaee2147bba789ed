//! `expressd record`: a live MKF1 stream written to C3D as it arrives, crash-safe.
//!
//! Frames are appended as they come; at least once a second the data written so far is pushed
//! to the operating system and only then is the header (and the parameters holding the frame
//! count) rewritten in place to cover it. The header therefore never promises a frame that is
//! not in the file: after `kill -9` the file is a valid take missing at most the last second,
//! and a clean stop leaves it complete. The header blocks have a fixed size whatever the count
//! (see [`crate::formats::c3d::header_blocks`]), and the TRIAL fields carry counts past 65,535.
//! Gaps in frame numbers become occluded frames, so time is kept; late frames are dropped.

use super::mkf1;
use crate::error::{Error, Result};
use crate::formats::c3d;
use std::io::{Seek, SeekFrom, Write};
use std::net::UdpSocket;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Longest time between header rewrites.
pub const FLUSH_EVERY: Duration = Duration::from_millis(500);

/// What a recording holds.
#[derive(Debug, Clone, Default)]
pub struct RecordSummary {
    /// Frames in the file (received plus gap frames).
    pub frames: usize,
    /// Frames received.
    pub received: u64,
    /// Gap frames written as occluded.
    pub gap_frames: u64,
    /// Datagrams rejected.
    pub bad: u64,
}

/// Input formats `record` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordFormat {
    /// MKF1 frames, labels from MKD1.
    Mkf1,
    /// NatNet FrameOfData of this version; markers named `M<model>_<marker>` from the first frame.
    NatNet(super::natnet::Version),
}

/// One decoded input frame (its positions are in the shared buffer).
struct Incoming {
    frame: u32,
}

/// Records from `sock` into `path` until `stop` is set (MKF1).
pub fn record(
    sock: &UdpSocket,
    path: &Path,
    rate_hz: f64,
    stop: &AtomicBool,
) -> Result<RecordSummary> {
    record_as(
        sock,
        path,
        rate_hz,
        RecordFormat::Mkf1,
        stop,
        &AtomicUsize::new(0),
    )
}

/// Records from `sock` into `path` until `stop` is set; `frames` follows the frames taken so
/// far (the take's time is `frames / rate_hz`, for cueing an actor).
pub fn record_as(
    sock: &UdpSocket,
    path: &Path,
    rate_hz: f64,
    format: RecordFormat,
    stop: &AtomicBool,
    frames: &AtomicUsize,
) -> Result<RecordSummary> {
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .map_err(|e| Error::Other(e.to_string()))?;
    // A fast stream must not overflow the kernel's buffer while a header is rewritten.
    super::grow_input_buffer(sock);
    let mut buf = vec![0u8; 65_536];
    let mut xyz = vec![0f32; 3 * 4096];
    let mut s = RecordSummary::default();
    // Wait for the stream's description (MKD1), or the first NatNet frame's marker ids.
    let mut natnet_ids: Vec<(u16, u16)> = Vec::new();
    let mut first_natnet: Option<Vec<u8>> = None;
    let desc = loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(s);
        }
        let Ok(n) = sock.recv(&mut buf) else { continue };
        match format {
            RecordFormat::Mkf1 => match mkf1::decode_description(&buf[..n]) {
                Ok(d) => break d,
                Err(_) => {
                    if mkf1::decode_frame(&buf[..n], &mut xyz).is_err() {
                        s.bad += 1;
                    }
                }
            },
            RecordFormat::NatNet(v) => match super::natnet::decode_frame(&buf[..n], v) {
                Ok(f) if !f.labeled_markers.is_empty() => {
                    natnet_ids = f
                        .labeled_markers
                        .iter()
                        .map(|m| (m.model_id, m.marker_id))
                        .collect();
                    let labels: Vec<String> = natnet_ids
                        .iter()
                        .map(|(a, b)| format!("M{a}_{b}"))
                        .collect();
                    first_natnet = Some(buf[..n].to_vec());
                    break mkf1::Description {
                        stream_id: 0,
                        marker_set_id: mkf1::marker_set_id(&labels),
                        labels,
                    };
                }
                _ => s.bad += 1,
            },
        }
    };
    let m = desc.labels.len();
    let mut file = std::fs::File::create(path).map_err(|e| Error::write(path, e))?;
    let head = c3d::header_blocks(&desc.labels, rate_hz, 1, 0);
    file.write_all(&head).map_err(|e| Error::write(path, e))?;
    let mut pending: Vec<u8> = Vec::with_capacity(m * 16 * 256);
    let mut last: Option<u32> = None;
    let mut written = 0usize;
    let mut last_flush = Instant::now();
    let nan = vec![f32::NAN; m * 3];
    let flush = |file: &mut std::fs::File, pending: &mut Vec<u8>, frames: usize| -> Result<()> {
        file.seek(SeekFrom::End(0))
            .map_err(|e| Error::write(path, e))?;
        file.write_all(pending).map_err(|e| Error::write(path, e))?;
        pending.clear();
        file.flush().map_err(|e| Error::write(path, e))?;
        // Only now that the frames are in the file may the header count them.
        file.seek(SeekFrom::Start(0))
            .map_err(|e| Error::write(path, e))?;
        file.write_all(&c3d::header_blocks(&desc.labels, rate_hz, 1, frames))
            .map_err(|e| Error::write(path, e))?;
        file.flush().map_err(|e| Error::write(path, e))
    };
    while !stop.load(Ordering::Relaxed) {
        if last_flush.elapsed() >= FLUSH_EVERY {
            flush(&mut file, &mut pending, written)?;
            last_flush = Instant::now();
        }
        let inc = match format {
            RecordFormat::Mkf1 => {
                let Ok(n) = sock.recv(&mut buf) else { continue };
                let d = &buf[..n];
                if d.starts_with(mkf1::MAGIC_DESC) {
                    continue;
                }
                match mkf1::decode_frame(d, &mut xyz) {
                    Ok(h) if h.marker_set_id == desc.marker_set_id && h.marker_count == m => {
                        Incoming {
                            frame: h.frame_number,
                        }
                    }
                    _ => {
                        s.bad += 1;
                        continue;
                    }
                }
            }
            RecordFormat::NatNet(v) => {
                let bytes = match first_natnet.take() {
                    Some(b) => b,
                    None => {
                        let Ok(n) = sock.recv(&mut buf) else { continue };
                        buf[..n].to_vec()
                    }
                };
                let Ok(f) = super::natnet::decode_frame(&bytes, v) else {
                    s.bad += 1;
                    continue;
                };
                xyz[..m * 3].fill(f32::NAN);
                for lm in &f.labeled_markers {
                    if let Some(k) = natnet_ids
                        .iter()
                        .position(|&id| id == (lm.model_id, lm.marker_id))
                    {
                        if !lm.occluded() {
                            for a in 0..3 {
                                xyz[3 * k + a] = lm.pos[a] * 1000.0;
                            }
                        }
                    }
                }
                Incoming {
                    frame: f.frame as u32,
                }
            }
        };
        let h = inc;
        if let Some(l) = last {
            let step = h.frame.wrapping_sub(l) as i32;
            if step <= 0 {
                continue;
            }
            for _ in 1..step.min(100_000) {
                c3d::encode_frame(&nan, &mut pending);
                written += 1;
                s.gap_frames += 1;
            }
        }
        last = Some(h.frame);
        c3d::encode_frame(&xyz[..m * 3], &mut pending);
        written += 1;
        s.received += 1;
        frames.store(written, Ordering::Relaxed);
    }
    flush(&mut file, &mut pending, written)?;
    // A clean stop pads the data to whole blocks, as C3D readers expect.
    let len = file
        .seek(SeekFrom::End(0))
        .map_err(|e| Error::write(path, e))?;
    let pad = (512 - len % 512) % 512;
    file.write_all(&vec![0u8; pad as usize])
        .map_err(|e| Error::write(path, e))?;
    file.sync_all().map_err(|e| Error::write(path, e))?;
    s.frames = written;
    Ok(s)
}
