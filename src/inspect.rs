//! `expressd inspect`: what a file holds, for people (text) and programs (`--json`).

use crate::error::{Error, Result};
use crate::formats::{c3d, TierKind};
use serde_json::{json, Value};
use std::path::Path;

/// A file's description: a JSON object plus the lines a person reads, and warnings.
#[derive(Debug, Clone)]
pub struct Report {
    /// The machine-readable description.
    pub json: Value,
    /// The human-readable description.
    pub text: String,
    /// Problems that did not stop the read (a truncated file, ...).
    pub warnings: Vec<String>,
}

/// Describes a C3D, TextGrid, HTK label or MLF file (by content, not by extension).
pub fn inspect(path: &Path) -> Result<Report> {
    let bytes = std::fs::read(path).map_err(|e| Error::read(path, e))?;
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if ext == "c3d" || looks_like_c3d(&bytes) {
        return inspect_c3d(&bytes).map_err(|e| e.in_file(path));
    }
    if let Some(r) = inspect_json(path, &bytes)? {
        return Ok(r);
    }
    inspect_alignment(&bytes).map_err(|e| {
        if e.what.contains("not UTF-8") || e.what.contains("comma-separated") || e.what.contains("expected \"start end label\"") {
            Error::input(
                path,
                "",
                format!(
                    "is not a kind of file expressd knows ({}): tried C3D, Praat TextGrid, HTK label and master label files, xlabel, and expressd model and rig JSON",
                    e.what
                ),
            )
        } else {
            e.in_file(path)
        }
    })
}

/// `inspect` for the JSON files expressd writes (model and rig files).
fn inspect_json(path: &Path, bytes: &[u8]) -> Result<Option<Report>> {
    let head: Vec<u8> = bytes
        .iter()
        .copied()
        .skip_while(|b| b.is_ascii_whitespace())
        .take(1)
        .collect();
    if head != b"{" {
        return Ok(None);
    }
    let v: serde_json::Value = crate::error::parse_json(bytes).map_err(|e| e.in_file(path))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(crate::model::FORMAT) => {
            let m = crate::model::Model::from_slice(bytes).map_err(|e| e.in_file(path))?;
            let emotions: serde_json::Map<String, serde_json::Value> = m
                .emotions
                .iter()
                .map(|(e, t)| {
                    (
                        e.clone(),
                        serde_json::json!({"takes": t.takes.len(), "frames": m.frames(e)}),
                    )
                })
                .collect();
            let json = serde_json::json!({
                "kind": "model", "space": m.space, "dims": m.dims, "markers": m.markers.len(), "shapes": m.shapes, "ignored_markers": m.ignored_markers,
                "rate_hz": m.rate_hz, "eigenvalues": m.eigenvalues, "total_variance": m.total_variance,
                "variance_explained": m.variance_explained, "emotions": emotions,
            });
            Ok(Some(Report {
                json,
                text: m.summary(),
                warnings: Vec::new(),
            }))
        }
        Some(crate::rig::FORMAT) => {
            let r = crate::rig::Rig::from_slice(bytes).map_err(|e| e.in_file(path))?;
            let json = serde_json::json!({
                "kind": "rig", "markers": r.markers.len(), "shapes": r.shapes, "stable_markers": r.stable_markers,
            });
            Ok(Some(Report {
                json,
                text: r.summary(),
                warnings: Vec::new(),
            }))
        }
        _ => Ok(None),
    }
}

fn looks_like_c3d(bytes: &[u8]) -> bool {
    bytes.len() >= 512 && bytes[1] == 0x50 && bytes[0] >= 2
}

fn inspect_c3d(bytes: &[u8]) -> std::result::Result<Report, crate::error::ParseError> {
    let info = c3d::read_info(bytes)?;
    let frame0: Vec<Value> = c3d::frame_in_file_units(bytes, &info, 0)
        .into_iter()
        .map(|p| match p {
            Some(p) => json!([p[0], p[1], p[2]]),
            None => Value::Null,
        })
        .collect();
    let json = json!({
        "kind": "c3d",
        "rate_hz": info.rate_hz,
        "first_frame": info.first_frame,
        "frames": info.frames,
        "frames_declared": info.frames_declared,
        "markers": info.labels,
        "units": info.units,
        "analog_channels": info.analog_channels,
        "analog_rate_hz": info.analog_rate_hz,
        "processor": info.processor.name(),
        "storage": info.storage.name(),
        "scale": info.scale,
        "frame0": frame0,
        "warnings": info.warnings,
    });
    let shown: Vec<&str> = info.labels.iter().take(8).map(|s| s.as_str()).collect();
    let more = if info.labels.len() > 8 {
        format!(" (+{} more)", info.labels.len() - 8)
    } else {
        String::new()
    };
    let text = format!(
        "C3D, {proc}, {storage} storage\n  {n} markers at {rate} Hz, {frames} frames from frame {first} ({secs:.2} s), units {units}\n  markers: {labels}{more}\n  analog: {ac} channels at {ar} Hz",
        proc = info.processor.name(),
        storage = info.storage.name(),
        n = info.labels.len(),
        rate = info.rate_hz,
        frames = info.frames,
        first = info.first_frame,
        secs = info.frames as f64 / info.rate_hz,
        units = info.units,
        labels = shown.join(", "),
        ac = info.analog_channels,
        ar = info.analog_rate_hz,
    );
    Ok(Report {
        json,
        text,
        warnings: info.warnings.clone(),
    })
}

fn inspect_alignment(bytes: &[u8]) -> std::result::Result<Report, crate::error::ParseError> {
    let (format, a) = crate::formats::parse_alignment(bytes)?;
    let tiers: Vec<Value> = a
        .tiers
        .iter()
        .map(|t| {
            let entries: Vec<Value> = t
                .entries
                .iter()
                .map(|s| match t.kind {
                    TierKind::Interval => json!([s.start, s.end, s.label]),
                    TierKind::Point => json!([s.start, s.label]),
                })
                .collect();
            json!({
                "name": t.name,
                "kind": match t.kind { TierKind::Interval => "interval", TierKind::Point => "point" },
                "entries": entries,
            })
        })
        .collect();
    let json = json!({ "kind": "alignment", "format": format.name(), "xmin": a.xmin, "xmax": a.xmax, "tiers": tiers });
    let mut text = format!(
        "alignment ({}), {:.3} s to {:.3} s, {} tiers",
        format.name(),
        a.xmin,
        a.xmax,
        a.tiers.len()
    );
    for t in &a.tiers {
        let kind = match t.kind {
            TierKind::Interval => "intervals",
            TierKind::Point => "points",
        };
        let labels: Vec<&str> = t
            .entries
            .iter()
            .take(12)
            .map(|s| s.label.as_str())
            .collect();
        text.push_str(&format!(
            "\n  {:?}: {} {kind}: {}",
            t.name,
            t.entries.len(),
            labels.join(" ")
        ));
    }
    Ok(Report {
        json,
        text,
        warnings: Vec::new(),
    })
}
