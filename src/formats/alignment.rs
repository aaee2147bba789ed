//! Phoneme alignments: what Praat, Montreal Forced Aligner, HTK and Festival write.

use crate::error::ParseError;

/// Interval tier or point tier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TierKind {
    /// Labelled intervals `[start, end)`.
    Interval,
    /// Labelled instants (`start == end`).
    Point,
}

/// One labelled interval, or a point when `start == end` in a point tier.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Start, seconds.
    pub start: f64,
    /// End, seconds.
    pub end: f64,
    /// Label (phone, word, mark).
    pub label: String,
}

/// A named tier.
#[derive(Debug, Clone, PartialEq)]
pub struct Tier {
    /// Tier name ("phones", "words", ...).
    pub name: String,
    /// Interval or point tier.
    pub kind: TierKind,
    /// Segments in time order.
    pub entries: Vec<Segment>,
}

/// An alignment: several tiers over one time span.
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    /// Start of the span, seconds.
    pub xmin: f64,
    /// End of the span, seconds.
    pub xmax: f64,
    /// Tiers in file order.
    pub tiers: Vec<Tier>,
}

impl Alignment {
    /// The tier with this name.
    pub fn tier(&self, name: &str) -> Option<&Tier> {
        self.tiers.iter().find(|t| t.name == name)
    }
}

/// Whether a label is silence or a short pause, as aligners write them (MFA leaves silence
/// empty; HTK and Festival write `sil`, `sp`, `pau`).
pub fn is_silence(label: &str) -> bool {
    matches!(
        label.trim().to_ascii_lowercase().as_str(),
        "" | "sil" | "sp" | "spn" | "pau" | "<sil>" | "<p:>" | "#" | "h#"
    )
}

/// The file kinds an alignment comes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlignmentFormat {
    /// Praat TextGrid, long text format.
    TextGridLong,
    /// Praat TextGrid, short text format.
    TextGridShort,
    /// HTK label file.
    HtkLab,
    /// HTK master label file.
    HtkMlf,
    /// Festival / ESPS xlabel (`separator ;` header, `#`, then `end_time colour label` lines),
    /// as CMU ARCTIC ships its phone labels.
    Xlabel,
}

impl AlignmentFormat {
    /// Name for `inspect`.
    pub fn name(self) -> &'static str {
        match self {
            AlignmentFormat::TextGridLong => "textgrid-long",
            AlignmentFormat::TextGridShort => "textgrid-short",
            AlignmentFormat::HtkLab => "htk-lab",
            AlignmentFormat::HtkMlf => "htk-mlf",
            AlignmentFormat::Xlabel => "xlabel",
        }
    }
}

/// Decodes text from bytes: UTF-8 (with or without BOM) or UTF-16 LE/BE with BOM.
pub fn decode_text(bytes: &[u8]) -> Result<String, ParseError> {
    if let Some(rest) = bytes.strip_prefix(&[0xEF, 0xBB, 0xBF]) {
        return String::from_utf8(rest.to_vec()).map_err(|e| {
            ParseError::new(
                format!("byte {}", e.utf8_error().valid_up_to() + 3),
                "invalid UTF-8",
            )
        });
    }
    let utf16 = |rest: &[u8], be: bool| -> Result<String, ParseError> {
        if rest.len() % 2 != 0 {
            return Err(ParseError::new(
                "end of file",
                "UTF-16 text has an odd number of bytes",
            ));
        }
        let units: Vec<u16> = rest
            .chunks_exact(2)
            .map(|c| {
                if be {
                    u16::from_be_bytes([c[0], c[1]])
                } else {
                    u16::from_le_bytes([c[0], c[1]])
                }
            })
            .collect();
        String::from_utf16(&units)
            .map_err(|_| ParseError::new("", "invalid UTF-16 (unpaired surrogate)"))
    };
    if let Some(rest) = bytes.strip_prefix(&[0xFE, 0xFF]) {
        return utf16(rest, true);
    }
    if let Some(rest) = bytes.strip_prefix(&[0xFF, 0xFE]) {
        return utf16(rest, false);
    }
    String::from_utf8(bytes.to_vec()).map_err(|e| {
        ParseError::new(
            format!("byte {}", e.utf8_error().valid_up_to()),
            "not UTF-8 (and no UTF-16 byte-order mark)",
        )
    })
}

/// Where an xlabel file's segments start (the line after its `#` header end), if it is one:
/// a `#` line within the first 32 lines, after header lines such as `separator ;`.
pub(crate) fn xlabel_body(text: &str) -> Option<usize> {
    let mut header = false;
    for (i, line) in text.lines().enumerate().take(32) {
        let l = line.trim();
        if l == "#" {
            return header.then_some(i + 1);
        }
        let key = l.split_whitespace().next().unwrap_or("");
        if matches!(
            key,
            "separator" | "nfields" | "signal" | "type" | "color" | "font"
        ) {
            header = true;
        }
    }
    None
}

/// Parses xlabel segments: `end_time colour label`; each starts where the previous ended (the
/// first at 0).
pub(crate) fn parse_xlabel(text: &str, body: usize) -> Result<Alignment, ParseError> {
    let mut entries = Vec::new();
    let mut prev = 0.0f64;
    for (i, line) in text.lines().enumerate().skip(body) {
        let mut f = line.split_whitespace();
        let Some(t) = f.next() else { continue };
        let end: f64 = t
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| {
                ParseError::new(
                    format!("line {}", i + 1),
                    format!(
                        "expected \"end_time colour label\", found {:?}",
                        line.trim()
                    ),
                )
            })?;
        let _colour = f.next();
        let label = f.collect::<Vec<_>>().join(" ");
        if end < prev {
            return Err(ParseError::new(
                format!("line {}", i + 1),
                format!("time {end} is before the previous segment's end {prev}"),
            ));
        }
        entries.push(Segment {
            start: prev,
            end,
            label,
        });
        prev = end;
    }
    if entries.is_empty() {
        return Err(ParseError::new("", "an xlabel header but no segments"));
    }
    Ok(Alignment {
        xmin: 0.0,
        xmax: prev,
        tiers: vec![Tier {
            name: "phones".into(),
            kind: TierKind::Interval,
            entries,
        }],
    })
}
