//! Praat TextGrid, long and short text formats.
//!
//! Both formats are the same token stream (Praat writes labels such as `xmin =` and `item [1]:`
//! only in the long one), so one tokenizer reads both: quoted strings (`""` is a quote, a string
//! may span lines), numbers, and `<exists>` flags; names, `=`, `:`, `[...]` and `!` comments are
//! skipped. Text arrives through [`crate::formats::alignment::decode_text`], so UTF-16 with a BOM
//! and CRLF line ends read like UTF-8.

use crate::error::ParseError;
use crate::formats::alignment::{Alignment, AlignmentFormat, Segment, Tier, TierKind};

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Str(String),
    Num(f64),
    Flag(String),
}

struct Lexer<'a> {
    chars: std::iter::Peekable<std::str::CharIndices<'a>>,
    src: &'a str,
    line: usize,
}

impl<'a> Lexer<'a> {
    fn new(src: &'a str) -> Self {
        Lexer {
            chars: src.char_indices().peekable(),
            src,
            line: 1,
        }
    }

    fn bump(&mut self) -> Option<char> {
        let (_, c) = self.chars.next()?;
        if c == '\n' {
            self.line += 1;
        }
        Some(c)
    }

    /// The next token and the line it starts on.
    fn next_tok(&mut self) -> Result<Option<(Tok, usize)>, ParseError> {
        loop {
            let Some(&(i, c)) = self.chars.peek() else {
                return Ok(None);
            };
            let line = self.line;
            match c {
                '"' => {
                    self.bump();
                    let mut s = String::new();
                    loop {
                        match self.bump() {
                            None => {
                                return Err(ParseError::new(
                                    format!("line {line}"),
                                    "string is never closed",
                                ))
                            }
                            Some('"') => {
                                if matches!(self.chars.peek(), Some(&(_, '"'))) {
                                    self.bump();
                                    s.push('"');
                                } else {
                                    break;
                                }
                            }
                            Some('\r') if matches!(self.chars.peek(), Some(&(_, '\n'))) => {}
                            Some(ch) => s.push(ch),
                        }
                    }
                    return Ok(Some((Tok::Str(s), line)));
                }
                '<' => {
                    self.bump();
                    let mut s = String::new();
                    loop {
                        match self.bump() {
                            Some('>') => break,
                            Some(ch) if ch != '\n' => s.push(ch),
                            _ => {
                                return Err(ParseError::new(
                                    format!("line {line}"),
                                    "'<' without '>'",
                                ))
                            }
                        }
                    }
                    return Ok(Some((Tok::Flag(s), line)));
                }
                '[' => {
                    while let Some(ch) = self.bump() {
                        if ch == ']' {
                            break;
                        }
                    }
                }
                '!' => {
                    while let Some(&(_, ch)) = self.chars.peek() {
                        if ch == '\n' {
                            break;
                        }
                        self.bump();
                    }
                }
                c if c.is_ascii_digit() || c == '-' || c == '+' || c == '.' => {
                    let mut end = i;
                    while let Some(&(j, ch)) = self.chars.peek() {
                        if ch.is_ascii_alphanumeric() || ch == '.' || ch == '-' || ch == '+' {
                            end = j + ch.len_utf8();
                            self.bump();
                        } else {
                            break;
                        }
                    }
                    let text = &self.src[i..end];
                    let v: f64 = text.parse().map_err(|_| {
                        ParseError::new(format!("line {line}"), format!("{text:?} is not a number"))
                    })?;
                    return Ok(Some((Tok::Num(v), line)));
                }
                c if c.is_alphabetic() || c == '_' => {
                    while let Some(&(_, ch)) = self.chars.peek() {
                        if ch.is_alphanumeric() || ch == '_' || ch == '?' {
                            self.bump();
                        } else {
                            break;
                        }
                    }
                }
                _ => {
                    self.bump();
                }
            }
        }
    }
}

struct Reader<'a> {
    lex: Lexer<'a>,
    last_line: usize,
}

impl Reader<'_> {
    fn tok(&mut self, want: &str) -> Result<Tok, ParseError> {
        match self.lex.next_tok()? {
            Some((t, line)) => {
                self.last_line = line;
                Ok(t)
            }
            None => Err(ParseError::new(
                format!("line {}", self.lex.line),
                format!("file ends where {want} was expected"),
            )),
        }
    }

    fn num(&mut self, want: &str) -> Result<f64, ParseError> {
        match self.tok(want)? {
            Tok::Num(v) if v.is_finite() => Ok(v),
            t => Err(ParseError::new(
                format!("line {}", self.last_line),
                format!("expected {want} (a number), found {t:?}"),
            )),
        }
    }

    fn string(&mut self, want: &str) -> Result<String, ParseError> {
        match self.tok(want)? {
            Tok::Str(s) => Ok(s),
            t => Err(ParseError::new(
                format!("line {}", self.last_line),
                format!("expected {want} (a quoted string), found {t:?}"),
            )),
        }
    }

    fn count(&mut self, want: &str) -> Result<usize, ParseError> {
        let v = self.num(want)?;
        if v < 0.0 || v.fract() != 0.0 || v > 10_000_000.0 {
            return Err(ParseError::new(
                format!("line {}", self.last_line),
                format!("{want} {v} is not a sensible count"),
            ));
        }
        Ok(v as usize)
    }
}

/// Parses TextGrid text (already decoded).
pub fn parse_str(text: &str) -> Result<(AlignmentFormat, Alignment), ParseError> {
    let format = if text.contains("xmin =") || text.contains("xmin=") {
        AlignmentFormat::TextGridLong
    } else {
        AlignmentFormat::TextGridShort
    };
    let mut r = Reader {
        lex: Lexer::new(text),
        last_line: 1,
    };
    let ftype = r.string("File type")?;
    if ftype != "ooTextFile" {
        return Err(ParseError::new(
            "line 1",
            format!("File type is {ftype:?}, not \"ooTextFile\""),
        ));
    }
    let class = r.string("Object class")?;
    if class != "TextGrid" {
        return Err(ParseError::new(
            format!("line {}", r.last_line),
            format!("Object class is {class:?}, not \"TextGrid\""),
        ));
    }
    let xmin = r.num("xmin")?;
    let xmax = r.num("xmax")?;
    let exists = match r.tok("tiers? <exists>")? {
        Tok::Flag(f) => f == "exists",
        t => {
            return Err(ParseError::new(
                format!("line {}", r.last_line),
                format!("expected <exists> or <absent>, found {t:?}"),
            ))
        }
    };
    let mut tiers = Vec::new();
    if exists {
        let n = r.count("the number of tiers")?;
        for k in 0..n {
            let class = r.string(&format!("tier {} class", k + 1))?;
            let name = r.string(&format!("tier {} name", k + 1))?;
            let _txmin = r.num("tier xmin")?;
            let _txmax = r.num("tier xmax")?;
            let size = r.count(&format!("the size of tier {name:?}"))?;
            let mut entries = Vec::with_capacity(size.min(100_000));
            let kind = match class.as_str() {
                "IntervalTier" => {
                    for _ in 0..size {
                        let start = r.num("interval xmin")?;
                        let end = r.num("interval xmax")?;
                        let label = r.string("interval text")?;
                        if end < start {
                            return Err(ParseError::new(
                                format!("line {}", r.last_line),
                                format!("interval {label:?} in tier {name:?} ends ({end}) before it starts ({start})"),
                            ));
                        }
                        entries.push(Segment { start, end, label });
                    }
                    TierKind::Interval
                }
                "TextTier" => {
                    for _ in 0..size {
                        let t = r.num("point time")?;
                        let label = r.string("point mark")?;
                        entries.push(Segment {
                            start: t,
                            end: t,
                            label,
                        });
                    }
                    TierKind::Point
                }
                other => {
                    return Err(ParseError::new(
                        format!("line {}", r.last_line),
                        format!("unknown tier class {other:?} (expected IntervalTier or TextTier)"),
                    ))
                }
            };
            tiers.push(Tier {
                name,
                kind,
                entries,
            });
        }
    }
    Ok((format, Alignment { xmin, xmax, tiers }))
}

/// Writes an alignment in Praat's long text format (as Montreal Forced Aligner does).
pub fn write_long(a: &Alignment) -> String {
    use std::fmt::Write;
    let q = |s: &str| s.replace('"', "\"\"");
    let mut o = String::new();
    let _ = writeln!(
        o,
        "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n"
    );
    let _ = writeln!(
        o,
        "xmin = {}\nxmax = {}\ntiers? <exists>\nsize = {}\nitem []:",
        a.xmin,
        a.xmax,
        a.tiers.len()
    );
    for (i, t) in a.tiers.iter().enumerate() {
        let _ = writeln!(o, "    item [{}]:", i + 1);
        let class = match t.kind {
            TierKind::Interval => "IntervalTier",
            TierKind::Point => "TextTier",
        };
        let _ = writeln!(
            o,
            "        class = \"{class}\"\n        name = \"{}\"",
            q(&t.name)
        );
        let _ = writeln!(o, "        xmin = {}\n        xmax = {}", a.xmin, a.xmax);
        match t.kind {
            TierKind::Interval => {
                let _ = writeln!(o, "        intervals: size = {}", t.entries.len());
                for (j, s) in t.entries.iter().enumerate() {
                    let _ = writeln!(
                        o,
                        "        intervals [{}]:\n            xmin = {}\n            xmax = {}\n            text = \"{}\"",
                        j + 1,
                        s.start,
                        s.end,
                        q(&s.label)
                    );
                }
            }
            TierKind::Point => {
                let _ = writeln!(o, "        points: size = {}", t.entries.len());
                for (j, s) in t.entries.iter().enumerate() {
                    let _ = writeln!(
                        o,
                        "        points [{}]:\n            number = {}\n            mark = \"{}\"",
                        j + 1,
                        s.start,
                        q(&s.label)
                    );
                }
            }
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaped_quotes_and_line_breaks() {
        let src = "File type = \"ooTextFile\"\r\nObject class = \"TextGrid\"\r\n\r\n0\r\n2\r\n<exists>\r\n1\r\n\"IntervalTier\"\r\n\"w\"\r\n0\r\n2\r\n2\r\n0\r\n1\r\n\"say \"\"hi\"\"\"\r\n1\r\n2\r\n\"two\r\nlines ! not a comment\"\r\n";
        let (fmt, a) = parse_str(src).unwrap();
        assert_eq!(fmt, AlignmentFormat::TextGridShort);
        assert_eq!(a.tiers[0].entries[0].label, "say \"hi\"");
        assert_eq!(a.tiers[0].entries[1].label, "two\nlines ! not a comment");
    }

    #[test]
    fn long_format_round_trip() {
        let a = Alignment {
            xmin: 0.0,
            xmax: 1.5,
            tiers: vec![
                Tier {
                    name: "phones".into(),
                    kind: TierKind::Interval,
                    entries: vec![
                        Segment {
                            start: 0.0,
                            end: 0.25,
                            label: "sil".into(),
                        },
                        Segment {
                            start: 0.25,
                            end: 1.5,
                            label: "AA1".into(),
                        },
                    ],
                },
                Tier {
                    name: "marks".into(),
                    kind: TierKind::Point,
                    entries: vec![Segment {
                        start: 0.7,
                        end: 0.7,
                        label: "\"x\"".into(),
                    }],
                },
            ],
        };
        let (fmt, b) = parse_str(&write_long(&a)).unwrap();
        assert_eq!(fmt, AlignmentFormat::TextGridLong);
        assert_eq!(a, b);
    }
}
