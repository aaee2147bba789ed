//! HTK label files (`.lab`) and master label files (`.mlf`): times in 100 ns units.
//!
//! A line is `[start [end]] label [score] [word ...]`; the extra columns that HVite writes are
//! kept out of the label. Festival and MFA-era tools emit the same layout.

use crate::error::ParseError;
use crate::formats::alignment::{Alignment, Segment, Tier, TierKind};

/// HTK time unit in seconds.
pub const HTK_UNIT_S: f64 = 1e-7;

/// A label line: optional start, optional end (HTK units), label.
type Row = (Option<f64>, Option<f64>, String);

fn parse_line(line: &str, lineno: usize) -> Result<Option<Row>, ParseError> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.is_empty() {
        return Ok(None);
    }
    let time = |s: &str| -> Option<f64> {
        if s.bytes().all(|b| {
            b.is_ascii_digit() || b == b'-' || b == b'+' || b == b'.' || b == b'e' || b == b'E'
        }) && s.bytes().any(|b| b.is_ascii_digit())
        {
            s.parse::<f64>().ok().filter(|v| v.is_finite())
        } else {
            None
        }
    };
    match fields.as_slice() {
        [a, b, label, ..] if time(a).is_some() && time(b).is_some() => {
            Ok(Some((time(a), time(b), label.to_string())))
        }
        [a, b] if time(a).is_some() && time(b).is_some() => Err(ParseError::new(
            format!("line {lineno}"),
            "two times but no label",
        )),
        [a, label, ..] if time(a).is_some() => Ok(Some((time(a), None, label.to_string()))),
        [label] => Ok(Some((None, None, label.to_string()))),
        _ => Err(ParseError::new(
            format!("line {lineno}"),
            format!("expected \"start end label\", found {line:?}"),
        )),
    }
}

fn build(rows: Vec<Row>, first_line: usize) -> Result<Alignment, ParseError> {
    let mut entries = Vec::with_capacity(rows.len());
    let mut prev_end = 0.0;
    for (k, (s, e, label)) in rows.into_iter().enumerate() {
        let start = s.map(|v| v * HTK_UNIT_S).unwrap_or(prev_end);
        let end = e.map(|v| v * HTK_UNIT_S).unwrap_or(start);
        if end < start {
            return Err(ParseError::new(
                format!("line {}", first_line + k),
                format!("label {label:?} ends before it starts"),
            ));
        }
        prev_end = end;
        entries.push(Segment { start, end, label });
    }
    let xmin = entries.first().map(|s| s.start.min(0.0)).unwrap_or(0.0);
    let xmax = entries.iter().map(|s| s.end).fold(0.0, f64::max);
    Ok(Alignment {
        xmin,
        xmax,
        tiers: vec![Tier {
            name: "phones".to_string(),
            kind: TierKind::Interval,
            entries,
        }],
    })
}

/// Parses one HTK label file.
pub fn parse_lab_str(text: &str) -> Result<Alignment, ParseError> {
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line == "." || line == "///" {
            break;
        }
        if let Some(r) = parse_line(line, i + 1)? {
            rows.push(r);
        }
    }
    if rows.is_empty() {
        return Err(ParseError::new("", "no labels in the file"));
    }
    build(rows, 1)
}

/// Parses a master label file: each entry's name (as quoted in the file) and its alignment.
pub fn parse_mlf_str(text: &str) -> Result<Vec<(String, Alignment)>, ParseError> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, l)) if l.trim() == "#!MLF!#" => {}
        _ => return Err(ParseError::new("line 1", "missing the #!MLF!# header")),
    }
    let mut out = Vec::new();
    while let Some((i, line)) = lines.next() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if !(line.starts_with('"') && line.ends_with('"') && line.len() >= 2) {
            return Err(ParseError::new(
                format!("line {}", i + 1),
                format!("expected a quoted file name, found {line:?}"),
            ));
        }
        let name = line[1..line.len() - 1].to_string();
        let mut rows = Vec::new();
        let mut closed = false;
        for (j, l) in lines.by_ref() {
            let l = l.trim();
            if l == "." {
                closed = true;
                break;
            }
            if let Some(r) = parse_line(l, j + 1)? {
                rows.push(r);
            }
        }
        if !closed {
            return Err(ParseError::new(
                format!("line {}", i + 1),
                format!("entry {name:?} is not closed by a line holding \".\""),
            ));
        }
        out.push((name, build(rows, i + 2)?));
    }
    Ok(out)
}
