//! Output names for blend shapes: `arkit` (eyeBlinkLeft), `unreal` (EyeBlinkLeft), `raw`
//! (eyeBlink_L; jawLeft, jawRight, mouthLeft and mouthRight name directions and keep their
//! names), plus a user rename table (`arkit_name,output_name` per line).

use crate::error::ParseError;
use std::collections::BTreeMap;

/// A naming preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Apple's names.
    Arkit,
    /// Unreal Live Link Face: Apple's names with a capital first letter.
    Unreal,
    /// Side suffixes `_L` / `_R`.
    Raw,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "arkit" => Ok(Preset::Arkit),
            "unreal" => Ok(Preset::Unreal),
            "raw" => Ok(Preset::Raw),
            other => Err(format!(
                "unknown naming preset {other:?} (arkit, unreal or raw)"
            )),
        }
    }
}

/// Shapes whose Left/Right names a direction of motion, not a side of the face.
const DIRECTIONS: [&str; 4] = ["jawLeft", "jawRight", "mouthLeft", "mouthRight"];

/// A shape's name under a preset.
pub fn preset_name(shape: &str, p: Preset) -> String {
    match p {
        Preset::Arkit => shape.to_string(),
        Preset::Unreal => {
            let mut c = shape.chars();
            match c.next() {
                Some(f) => f.to_uppercase().chain(c).collect(),
                None => String::new(),
            }
        }
        Preset::Raw => {
            if DIRECTIONS.contains(&shape) {
                shape.to_string()
            } else if let Some(s) = shape.strip_suffix("Left") {
                format!("{s}_L")
            } else if let Some(s) = shape.strip_suffix("Right") {
                format!("{s}_R")
            } else {
                shape.to_string()
            }
        }
    }
}

/// Parses a rename table: lines `shape,name` (blank lines and `#` comments skipped); every
/// `shape` must be one of `shapes`.
pub fn parse_renames(
    text: &str,
    shapes: &[String],
) -> Result<BTreeMap<String, String>, ParseError> {
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let place = format!("line {}", i + 1);
        let Some((from, to)) = line.split_once(',') else {
            return Err(ParseError::new(
                place,
                format!("expected shape,name; found {line:?}"),
            ));
        };
        let (from, to) = (from.trim(), to.trim());
        if !shapes.iter().any(|s| s == from) {
            return Err(ParseError::new(
                place,
                format!("{from:?} is not a shape of the rig"),
            ));
        }
        if to.is_empty() {
            return Err(ParseError::new(place, format!("empty name for {from:?}")));
        }
        out.insert(from.to_string(), to.to_string());
    }
    Ok(out)
}

/// Output names for a rig's shapes: the rename table first, then the preset.
pub fn output_names(
    shapes: &[String],
    p: Preset,
    renames: &BTreeMap<String, String>,
) -> Vec<String> {
    shapes
        .iter()
        .map(|s| renames.get(s).cloned().unwrap_or_else(|| preset_name(s, p)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets() {
        assert_eq!(preset_name("eyeBlinkLeft", Preset::Unreal), "EyeBlinkLeft");
        assert_eq!(preset_name("eyeBlinkLeft", Preset::Raw), "eyeBlink_L");
        assert_eq!(preset_name("mouthSmileRight", Preset::Raw), "mouthSmile_R");
        assert_eq!(preset_name("jawLeft", Preset::Raw), "jawLeft");
        assert_eq!(preset_name("mouthRight", Preset::Raw), "mouthRight");
        assert_eq!(preset_name("browInnerUp", Preset::Raw), "browInnerUp");
        let shapes: Vec<String> = crate::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let r = parse_renames("# mine\njawOpen, JAW\n", &shapes).unwrap();
        assert_eq!(output_names(&shapes, Preset::Arkit, &r)[17], "JAW");
        assert!(parse_renames("jawOpne,JAW\n", &shapes)
            .unwrap_err()
            .to_string()
            .contains("jawOpne"));
    }
}
