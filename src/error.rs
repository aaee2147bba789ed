//! Errors at the surface of the library.
//!
//! Parsers report a [`ParseError`] (where in the input, and what is wrong) without knowing the
//! file's name; the commands wrap it into an [`Error`] that names the file, so every message a
//! user sees says which file, where, and what.

use std::fmt;
use std::path::{Path, PathBuf};

/// A problem found while decoding bytes or text: where it is and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError {
    /// The place in the input: a byte offset, a line, a parameter name.
    pub place: String,
    /// What is wrong there.
    pub what: String,
}

impl ParseError {
    /// A problem at `place`.
    pub fn new(place: impl Into<String>, what: impl Into<String>) -> Self {
        ParseError {
            place: place.into(),
            what: what.into(),
        }
    }

    /// Attaches the file's name.
    pub fn in_file(self, path: &Path) -> Error {
        Error::Input {
            path: path.to_path_buf(),
            err: self,
        }
    }
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.place.is_empty() {
            write!(f, "{}", self.what)
        } else {
            write!(f, "{}: {}", self.place, self.what)
        }
    }
}

impl std::error::Error for ParseError {}

/// Errors from the commands and the engine.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file's contents are wrong. Retrying will not help; fix the file. Exit code 2.
    #[error("{}: {err}", path.display())]
    Input {
        /// The file.
        path: PathBuf,
        /// Where in it and what.
        err: ParseError,
    },
    /// A file could not be read or written. Exit code 2 when reading (the input is missing), 1 otherwise.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Whether the file was being read (bad input) or written.
        reading: bool,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The command line or the configuration asks for something impossible. Exit code 2.
    #[error("{0}")]
    Usage(String),
    /// Anything else (a failure of the machine, not of the input). Exit code 1.
    #[error("{0}")]
    Other(String),
}

impl Error {
    /// The process exit code for this error (SPEC section 2).
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Input { .. } | Error::Usage(_) => 2,
            Error::Io { reading, .. } => {
                if *reading {
                    2
                } else {
                    1
                }
            }
            Error::Other(_) => 1,
        }
    }

    /// A read failure on `path`.
    pub fn read(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            reading: true,
            source,
        }
    }

    /// A write failure on `path`.
    pub fn write(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            reading: false,
            source,
        }
    }

    /// Bad contents of `path`.
    pub fn input(path: &Path, place: impl Into<String>, what: impl Into<String>) -> Self {
        ParseError::new(place, what).in_file(path)
    }
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Parses JSON, reporting a syntax or shape error with its line and column.
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ParseError> {
    serde_json::from_slice(bytes).map_err(|e| {
        ParseError::new(
            format!("line {} column {}", e.line(), e.column()),
            e.to_string(),
        )
    })
}

/// Reads a file, naming it when that fails.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::read(path, e))
}

/// Writes a value as JSON to a file.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let s = serde_json::to_string(value).map_err(|e| Error::Other(e.to_string()))?;
    std::fs::write(path, s).map_err(|e| Error::write(path, e))
}

/// Checks that a JSON file is the kind of expressd file expected (its `format` field), so a rig
/// given where a model belongs (or any other JSON) says which kind was expected and which it
/// got, rather than a missing field.
pub fn expect_kind(bytes: &[u8], want: &str, what: &str) -> std::result::Result<(), ParseError> {
    let v: serde_json::Value = parse_json(bytes)?;
    let kind = |f: &str| match f {
        "expressd-piees" => "an expression model (from expressd analyze)",
        "expressd-rig" => "a rig (from expressd corpus or rig fit)",
        _ => "another kind of JSON file",
    };
    match v.get("format").and_then(|f| f.as_str()) {
        Some(f) if f == want => Ok(()),
        Some(f) => Err(ParseError::new(
            "format",
            format!("expected {what}, but this is {} ({f:?})", kind(f)),
        )),
        None => Err(ParseError::new(
            "format",
            format!("expected {what}, but this JSON has no \"format\" field: it is not an expressd file"),
        )),
    }
}
