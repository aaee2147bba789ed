//! Per-shape response and names per target (SPEC section 14): what a target receives is the
//! solved weights smoothed (the One Euro filter, Casiez, Roussel and Vogel, CHI 2012), shaped
//! (a monotone cubic curve, then gain and offset, then clamped), and named (a preset or a
//! table that renames, drops and merges). An actor's rules apply first, then the output's.
//! Everything is built when an actor's outputs are made; per frame it allocates nothing.

use crate::error::ParseError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A configuration value with the line it was written on (for errors that can only be found
/// once the rig is loaded). Compares by value.
#[derive(Debug, Clone)]
pub struct Located<T> {
    /// The value.
    pub value: T,
    /// Byte offset in the configuration text.
    pub at: usize,
    /// Line (1-based; 0 when not from a file).
    pub line: usize,
}

impl<T> Located<T> {
    /// A value from no file.
    pub fn new(value: T) -> Self {
        Located {
            value,
            at: 0,
            line: 0,
        }
    }

    /// Where it was written, for errors: "line N: " (empty when not from a file).
    pub fn place(&self) -> String {
        if self.line == 0 {
            String::new()
        } else {
            format!("line {}: ", self.line)
        }
    }

    /// Sets `line` from `at` in the text it was parsed from.
    pub fn locate(&mut self, text: &str) {
        self.line = text[..self.at.min(text.len())].matches('\n').count() + 1;
    }
}

impl<T: PartialEq> PartialEq for Located<T> {
    fn eq(&self, o: &Self) -> bool {
        self.value == o.value
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Located<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = toml::Spanned::<T>::deserialize(d)?;
        let at = s.span().start;
        Ok(Located {
            value: s.into_inner(),
            at,
            line: 0,
        })
    }
}

impl<T: Serialize> Serialize for Located<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.value.serialize(s)
    }
}

/// `[[output.response]]` / `[[actor.response]]`: how the shapes a pattern names respond.
/// `y = clamp(gain * curve(x) + offset, min, max)`; a later rule for a shape replaces an
/// earlier one.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseRule {
    /// A shape name of the rig, or a glob (`*` any run, `?` one character).
    pub shapes: Located<String>,
    /// Multiplies the (curved) weight.
    #[serde(default = "one")]
    pub gain: f64,
    /// Added after the gain.
    #[serde(default)]
    pub offset: f64,
    /// Lower clamp.
    #[serde(default)]
    pub min: f64,
    /// Upper clamp.
    #[serde(default = "one")]
    pub max: f64,
    /// A curve file: lines `x,y`, x increasing, y monotone; a monotone cubic through them
    /// (flat beyond the ends). None = straight.
    #[serde(default, with = "super::config::path_or_none")]
    pub curve: Option<PathBuf>,
}

/// `[[output.filter]]` / `[[actor.filter]]`: a One Euro filter on the shapes a pattern names.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FilterRule {
    /// A shape name of the rig, or a glob.
    pub shapes: Located<String>,
    /// Cutoff when the weight is still, Hz (lower: smoother, more lag when slow).
    pub min_cutoff_hz: Located<f64>,
    /// How fast the cutoff rises with speed (higher: less lag when fast).
    #[serde(default)]
    pub beta: Located<f64>,
    /// Cutoff of the speed estimate, Hz.
    #[serde(default = "one_hz")]
    pub d_cutoff_hz: Located<f64>,
}

fn one() -> f64 {
    1.0
}

fn one_hz() -> Located<f64> {
    Located::new(1.0)
}

impl Default for Located<f64> {
    fn default() -> Self {
        Located::new(0.0)
    }
}

/// `names`: a preset (`"arkit"`, `"unreal"`, `"raw"`, `"vrm0"`, `"vrm1"`), or a table of
/// `shape = "name"` (rename), `shape = "-"` (drop) and `"a+b" = "name"` (the mean of a and
/// b), with `preset = "..."` to start from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Names {
    /// A preset.
    Preset(String),
    /// A table.
    Table(std::collections::BTreeMap<String, Located<String>>),
}

impl<'de> Deserialize<'de> for Names {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Names;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a preset name, or a table of shape = \"name\"")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Names, E> {
                Ok(Names::Preset(v.to_string()))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut m: A) -> Result<Names, A::Error> {
                let mut t = std::collections::BTreeMap::new();
                while let Some(k) = m.next_key::<String>()? {
                    let v: Located<String> = m.next_value()?;
                    t.insert(k, v);
                }
                Ok(Names::Table(t))
            }
        }
        d.deserialize_any(V)
    }
}

impl Located<Names> {
    /// Sets the lines of it and its values from the text they were parsed from.
    pub fn locate_all(&mut self, text: &str) {
        self.locate(text);
        if let Names::Table(t) = &mut self.value {
            t.values_mut().for_each(|v| v.locate(text));
        }
    }
}

/// Whether `name` matches `pat` (`*` any run, `?` one character; nothing else is special).
pub fn glob(pat: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pat.chars().collect(), name.chars().collect());
    let (mut i, mut j) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while j < n.len() {
        if i < p.len() && (p[i] == '?' || p[i] == n[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some((i, j));
            i += 1;
        } else if let Some((si, sj)) = star {
            i = si + 1;
            j = sj + 1;
            star = Some((si, sj + 1));
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

/// The shapes (indices) a pattern names; none is an error naming the rule's line.
fn matching(pat: &Located<String>, shapes: &[String], what: &str) -> Result<Vec<usize>, String> {
    let v: Vec<usize> = (0..shapes.len())
        .filter(|&k| glob(&pat.value, &shapes[k]))
        .collect();
    if v.is_empty() {
        return Err(format!(
            "{}{what} shapes = {:?} is no shape of the rig (it has {}, ...)",
            pat.place(),
            pat.value,
            shapes
                .iter()
                .take(4)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    Ok(v)
}

/// A monotone cubic through points (Fritsch and Carlson 1980): it never overshoots, so a
/// rising table stays rising.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    x: Vec<f64>,
    y: Vec<f64>,
    /// Tangents at the points.
    m: Vec<f64>,
}

/// The largest magnitude of a curve's x and y.
pub const CURVE_LIMIT: f64 = 1e6;

impl Curve {
    /// Parses `x,y` lines (blank lines and `#` comments skipped; a first line that is not
    /// numbers is a header): at least two points, x strictly increasing, y monotone.
    pub fn parse(text: &str) -> Result<Curve, ParseError> {
        let (mut x, mut y, mut lines) = (Vec::new(), Vec::new(), Vec::new());
        let mut first = true;
        for (i, line) in text.lines().enumerate() {
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let place = format!("line {}", i + 1);
            let nums = l.split_once(',').and_then(|(a, b)| {
                Some((a.trim().parse::<f64>().ok()?, b.trim().parse::<f64>().ok()?))
            });
            let Some((a, b)) = nums.filter(|(a, b)| a.is_finite() && b.is_finite()) else {
                if std::mem::take(&mut first) {
                    continue;
                }
                return Err(ParseError::new(place, format!("expected x,y; found {l:?}")));
            };
            first = false;
            // Weights and what they are mapped to: beyond a million, the cubic's rounding
            // (about 1e-16 of the largest value) would be larger than the weights themselves.
            if a.abs().max(b.abs()) > CURVE_LIMIT {
                return Err(ParseError::new(
                    place,
                    format!("{a},{b}: a curve's x and y stay within ±{CURVE_LIMIT:.0}"),
                ));
            }
            if x.last().is_some_and(|&p| a <= p) {
                return Err(ParseError::new(
                    place,
                    format!(
                        "x = {a} does not increase (the x before it is {})",
                        x[x.len() - 1]
                    ),
                ));
            }
            x.push(a);
            y.push(b);
            lines.push(i + 1);
        }
        if x.len() < 2 {
            return Err(ParseError::new(
                "",
                "a curve needs at least two points".to_string(),
            ));
        }
        let d: Vec<f64> = (0..x.len() - 1)
            .map(|k| (y[k + 1] - y[k]) / (x[k + 1] - x[k]))
            .collect();
        if let Some(k) = d.iter().position(|s| !s.is_finite()) {
            return Err(ParseError::new(
                format!("line {}", lines[k + 1]),
                "the curve is too steep to evaluate (points too close or values too large)"
                    .to_string(),
            ));
        }
        // The first segment that goes the other way than the ones before it.
        let mut dir = 0.0;
        for (k, &slope) in d.iter().enumerate() {
            if slope == 0.0 {
                continue;
            }
            if dir == 0.0 {
                dir = slope.signum();
            } else if slope.signum() != dir {
                return Err(ParseError::new(
                    format!("line {}", lines[k + 1]),
                    format!(
                        "the curve is not monotone: y turns at x = {} (a response curve only rises or only falls)",
                        x[k]
                    ),
                ));
            }
        }
        // Fritsch-Carlson tangents.
        let n = x.len();
        let mut m = vec![0.0; n];
        m[0] = d[0];
        m[n - 1] = d[n - 2];
        for k in 1..n - 1 {
            m[k] = if d[k - 1] * d[k] <= 0.0 {
                0.0
            } else {
                (d[k - 1] + d[k]) / 2.0
            };
        }
        for k in 0..n - 1 {
            if d[k] == 0.0 {
                m[k] = 0.0;
                m[k + 1] = 0.0;
                continue;
            }
            let (a, b) = (m[k] / d[k], m[k + 1] / d[k]);
            let s = a * a + b * b;
            if s > 9.0 {
                let t = 3.0 / s.sqrt();
                m[k] = t * a * d[k];
                m[k + 1] = t * b * d[k];
            }
        }
        Ok(Curve { x, y, m })
    }

    /// Reads a curve file.
    pub fn load(path: &Path) -> crate::error::Result<Curve> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::error::Error::read(path, e))?;
        Curve::parse(&text).map_err(|e| e.in_file(path))
    }

    /// The curve at `v` (the end values beyond the ends).
    pub fn eval(&self, v: f64) -> f64 {
        let n = self.x.len();
        if v.is_nan() {
            return v;
        }
        if v <= self.x[0] {
            return self.y[0];
        }
        if v >= self.x[n - 1] {
            return self.y[n - 1];
        }
        let k = self.x.partition_point(|&p| p <= v) - 1;
        let h = self.x[k + 1] - self.x[k];
        let t = (v - self.x[k]) / h;
        let (t2, t3) = (t * t, t * t * t);
        (2.0 * t3 - 3.0 * t2 + 1.0) * self.y[k]
            + (t3 - 2.0 * t2 + t) * h * self.m[k]
            + (-2.0 * t3 + 3.0 * t2) * self.y[k + 1]
            + (t3 - t2) * h * self.m[k + 1]
    }
}

/// The One Euro filter of one value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuro {
    /// Cutoff when still, Hz.
    pub min_cutoff: f64,
    /// Cutoff slope with speed.
    pub beta: f64,
    /// Speed estimate's cutoff, Hz.
    pub d_cutoff: f64,
    x: f64,
    dx: f64,
    started: bool,
}

fn alpha(cutoff: f64, dt: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

impl OneEuro {
    /// A filter that has seen nothing yet.
    pub fn new(min_cutoff: f64, beta: f64, d_cutoff: f64) -> Self {
        OneEuro {
            min_cutoff,
            beta,
            d_cutoff,
            x: 0.0,
            dx: 0.0,
            started: false,
        }
    }

    /// Filters the next value, `dt` seconds after the last.
    pub fn step(&mut self, v: f64, dt: f64) -> f64 {
        if !self.started {
            self.started = true;
            self.x = v;
            self.dx = 0.0;
            return v;
        }
        let d = (v - self.x) / dt;
        self.dx += alpha(self.d_cutoff, dt) * (d - self.dx);
        let cutoff = self.min_cutoff + self.beta * self.dx.abs();
        self.x += alpha(cutoff, dt) * (v - self.x);
        self.x
    }
}

/// One shape's response: `clamp(gain * curve(x) + offset, min, max)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Shaping {
    gain: f64,
    offset: f64,
    min: f64,
    max: f64,
    /// Index into the stage's curves.
    curve: Option<usize>,
}

/// One actor's or output's rules, built for a rig's shapes.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// Per shape: its filter, if any.
    filters: Vec<Option<OneEuro>>,
    /// Per shape: its response, if any.
    shaping: Vec<Option<Shaping>>,
    curves: Vec<Curve>,
    dt: f64,
}

impl Stage {
    /// The rules for `shapes`, at `rate_hz` frames a second. Errors name the rule's line.
    pub fn new(
        response: &[ResponseRule],
        filter: &[FilterRule],
        shapes: &[String],
        rate_hz: f64,
    ) -> crate::error::Result<Option<Stage>> {
        if response.is_empty() && filter.is_empty() {
            return Ok(None);
        }
        let usage = crate::error::Error::Usage;
        let mut s = Stage {
            filters: vec![None; shapes.len()],
            shaping: vec![None; shapes.len()],
            curves: Vec::new(),
            dt: 1.0 / rate_hz,
        };
        for f in filter {
            for (v, what) in [
                (&f.min_cutoff_hz, "min_cutoff_hz"),
                (&f.d_cutoff_hz, "d_cutoff_hz"),
            ] {
                if !(v.value.is_finite() && v.value > 0.0) {
                    return Err(usage(format!(
                        "{}filter {what} = {} must be above 0 Hz",
                        v.place(),
                        v.value
                    )));
                }
            }
            if !(f.beta.value.is_finite() && f.beta.value >= 0.0) {
                return Err(usage(format!(
                    "{}filter beta = {} must be 0 or more",
                    f.beta.place(),
                    f.beta.value
                )));
            }
            for k in matching(&f.shapes, shapes, "filter").map_err(usage)? {
                s.filters[k] = Some(OneEuro::new(
                    f.min_cutoff_hz.value,
                    f.beta.value,
                    f.d_cutoff_hz.value,
                ));
            }
        }
        for r in response {
            let place = r.shapes.place();
            for (v, what) in [
                (r.gain, "gain"),
                (r.offset, "offset"),
                (r.min, "min"),
                (r.max, "max"),
            ] {
                if !v.is_finite() {
                    return Err(usage(format!(
                        "{place}response {what} = {v} is not a number"
                    )));
                }
            }
            if r.min > r.max {
                return Err(usage(format!(
                    "{place}response min = {} is above max = {}",
                    r.min, r.max
                )));
            }
            let curve = match &r.curve {
                None => None,
                Some(p) => {
                    s.curves.push(
                        Curve::load(p).map_err(|e| usage(format!("{place}response curve: {e}")))?,
                    );
                    Some(s.curves.len() - 1)
                }
            };
            for k in matching(&r.shapes, shapes, "response").map_err(usage)? {
                s.shaping[k] = Some(Shaping {
                    gain: r.gain,
                    offset: r.offset,
                    min: r.min,
                    max: r.max,
                    curve,
                });
            }
        }
        Ok(Some(s))
    }

    /// Filters and shapes one frame's weights in place.
    pub fn apply(&mut self, w: &mut [f32]) {
        for (k, v) in w.iter_mut().enumerate() {
            let mut x = *v as f64;
            if let Some(Some(f)) = self.filters.get_mut(k) {
                x = f.step(x, self.dt);
            }
            if let Some(Some(r)) = self.shaping.get(k) {
                if let Some(c) = r.curve {
                    x = self.curves[c].eval(x);
                }
                x = (r.gain * x + r.offset).clamp(r.min, r.max);
            }
            *v = x as f32;
        }
    }
}

/// The VRM expressions from ARKit weights (each the mean of its shapes): VRM 1.0's name,
/// VRM 0.x's name, the ARKit shapes.
pub const VRM: [(&str, &str, &[&str]); 12] = [
    ("happy", "Joy", &["mouthSmileLeft", "mouthSmileRight"]),
    ("angry", "Angry", &["browDownLeft", "browDownRight"]),
    ("sad", "Sorrow", &["mouthFrownLeft", "mouthFrownRight"]),
    ("relaxed", "Fun", &["eyeSquintLeft", "eyeSquintRight"]),
    ("aa", "A", &["jawOpen"]),
    ("ih", "I", &["mouthStretchLeft", "mouthStretchRight"]),
    ("ou", "U", &["mouthPucker"]),
    ("ee", "E", &["mouthLowerDownLeft", "mouthLowerDownRight"]),
    ("oh", "O", &["mouthFunnel"]),
    ("blink", "Blink", &["eyeBlinkLeft", "eyeBlinkRight"]),
    ("blinkLeft", "Blink_L", &["eyeBlinkLeft"]),
    ("blinkRight", "Blink_R", &["eyeBlinkRight"]),
];

/// What each name a target receives is made of: the mean of some of the rig's shapes.
#[derive(Debug, Clone, PartialEq)]
pub struct NameMap {
    /// The names sent, in order.
    pub names: Vec<String>,
    /// Per name, its shapes' range in `from`.
    spans: Vec<(usize, usize)>,
    from: Vec<usize>,
    /// Whether every name is its own shape, in rig order (nothing to do per frame).
    identity: bool,
}

impl NameMap {
    /// Each shape under its own name (`named`, rig order).
    pub fn identity(named: &[String]) -> NameMap {
        NameMap {
            names: named.to_vec(),
            spans: (0..named.len()).map(|k| (k, 1)).collect(),
            from: (0..named.len()).collect(),
            identity: true,
        }
    }

    /// The names of `names` for a rig's `shapes`, whose names without a table are `named`.
    pub fn new(
        names: &Located<Names>,
        shapes: &[String],
        named: &[String],
    ) -> crate::error::Result<NameMap> {
        let usage = crate::error::Error::Usage;
        let index = |s: &str| shapes.iter().position(|x| x == s);
        // name -> shapes
        let mut out: Vec<(String, Vec<usize>)> = Vec::new();
        let preset = |p: &Located<String>,
                      out: &mut Vec<(String, Vec<usize>)>|
         -> crate::error::Result<()> {
            let vrm = match p.value.as_str() {
                "vrm0" => Some(false),
                "vrm1" => Some(true),
                other => {
                    let pr: crate::rig::naming::Preset = other.parse().map_err(|_| {
                        usage(format!(
                            "{}names preset {other:?} is none of arkit, unreal, raw, vrm0, vrm1",
                            p.place()
                        ))
                    })?;
                    for (k, s) in shapes.iter().enumerate() {
                        out.push((crate::rig::naming::preset_name(s, pr), vec![k]));
                    }
                    None
                }
            };
            if let Some(one) = vrm {
                for (v1, v0, from) in VRM {
                    let ks: Vec<usize> = from.iter().filter_map(|s| index(s)).collect();
                    if !ks.is_empty() {
                        out.push(((if one { v1 } else { v0 }).to_string(), ks));
                    }
                }
                if out.is_empty() {
                    return Err(usage(format!(
                        "{}names preset {:?}: the rig has none of the ARKit shapes VRM's expressions are made of",
                        p.place(),
                        p.value
                    )));
                }
            }
            Ok(())
        };
        match &names.value {
            Names::Preset(p) => preset(
                &Located {
                    value: p.clone(),
                    at: names.at,
                    line: names.line,
                },
                &mut out,
            )?,
            Names::Table(t) => {
                match t.get("preset") {
                    Some(p) => preset(p, &mut out)?,
                    None => out.extend(
                        named
                            .iter()
                            .cloned()
                            .zip((0..shapes.len()).map(|k| vec![k])),
                    ),
                }
                for (key, to) in t.iter().filter(|(k, _)| *k != "preset") {
                    let mut ks = Vec::new();
                    for part in key.split('+') {
                        let part = part.trim();
                        ks.push(index(part).ok_or_else(|| {
                            usage(format!(
                                "{}names: {part:?} is no shape of the rig",
                                to.place()
                            ))
                        })?);
                    }
                    let merged = ks.len() > 1;
                    if to.value == "-" {
                        if merged {
                            return Err(usage(format!(
                                "{}names: \"-\" drops one shape, not {key:?}",
                                to.place()
                            )));
                        }
                        out.retain(|(_, f)| f != &ks);
                        continue;
                    }
                    if to.value.is_empty() {
                        return Err(usage(format!(
                            "{}names: {key:?} has an empty name",
                            to.place()
                        )));
                    }
                    // A renamed shape leaves its old name; a merge adds a name.
                    if !merged {
                        out.retain(|(_, f)| f != &ks);
                    }
                    out.retain(|(n, _)| *n != to.value);
                    out.push((to.value.clone(), ks));
                }
                // A table keeps the rig's order for the shapes it renames.
                out.sort_by_key(|(_, f)| if f.len() == 1 { f[0] } else { usize::MAX });
            }
        }
        if out.is_empty() {
            return Err(usage("names: the table drops every shape".into()));
        }
        let mut m = NameMap {
            names: Vec::new(),
            spans: Vec::new(),
            from: Vec::new(),
            identity: false,
        };
        for (n, f) in out {
            m.names.push(n);
            m.spans.push((m.from.len(), f.len()));
            m.from.extend(f);
        }
        m.identity = m.names.len() == shapes.len()
            && m.spans
                .iter()
                .enumerate()
                .all(|(k, &(s, l))| l == 1 && m.from[s] == k);
        Ok(m)
    }

    /// Whether each name is its own shape, in rig order.
    pub fn is_identity(&self) -> bool {
        self.identity
    }

    /// The values of the names from the rig-order weights `w`, into `out`.
    pub fn apply(&self, w: &[f32], out: &mut [f32]) {
        for (o, &(s, l)) in out.iter_mut().zip(&self.spans) {
            let mut sum = 0.0f32;
            for &k in &self.from[s..s + l] {
                sum += w.get(k).copied().unwrap_or(0.0);
            }
            *o = sum / l as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arkit() -> Vec<String> {
        crate::shapes::ARKIT.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn globs() {
        assert!(glob("mouthSmile*", "mouthSmileLeft"));
        assert!(glob("eye*Left", "eyeBlinkLeft"));
        assert!(!glob("eye*Left", "eyeBlinkRight"));
        assert!(glob("jawOpen", "jawOpen"));
        assert!(!glob("jawOpen", "jawOpenX"));
        assert!(glob("*", "x"));
        assert!(glob("?awOpen", "jawOpen"));
    }

    #[test]
    fn a_curve_of_huge_values_is_refused_by_line() {
        // Found by the curve fuzz target: a first y of 1e72 and then 0.9 made the cubic dip
        // below its points by rounding.
        let text = format!("0,{}1\n0.33,.9\n1,.9\n3,.9\n", "9".repeat(72));
        let e = Curve::parse(&text).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("within ±1000000"), "{e}");
        assert!(Curve::parse("0,0\n1000000,1\n").is_ok());
    }

    #[test]
    fn a_monotone_cubic_passes_its_points_and_never_overshoots() {
        let c = Curve::parse("x,y\n0,0\n0.3,0.1\n0.5,0.8\n1,1\n").unwrap();
        for (x, y) in [(0.0, 0.0), (0.3, 0.1), (0.5, 0.8), (1.0, 1.0)] {
            assert!((c.eval(x) - y).abs() < 1e-12);
        }
        let mut last = f64::NEG_INFINITY;
        for k in 0..=1000 {
            let v = c.eval(k as f64 / 1000.0);
            assert!(v >= last - 1e-12 && (0.0..=1.0).contains(&v), "{v} at {k}");
            last = v;
        }
        assert_eq!(c.eval(-1.0), 0.0);
        assert_eq!(c.eval(2.0), 1.0);
        let e = Curve::parse("0,0\n0.5,0.6\n0.7,0.4\n1,1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3") && e.contains("not monotone"), "{e}");
        let e = Curve::parse("0,0\n0.5,0.6\n0.5,0.7\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 3") && e.contains("does not increase"),
            "{e}"
        );
        assert!(Curve::parse("0,0\n").is_err());
        assert!(Curve::parse("0,0\n1,1\nfoo\n")
            .unwrap_err()
            .to_string()
            .contains("line 3"));
        // Falling curves are monotone too.
        assert!(Curve::parse("0,1\n1,0\n").is_ok());
    }

    #[test]
    fn one_euro_follows_a_step_and_smooths_noise() {
        let mut f = OneEuro::new(1.0, 0.0, 1.0);
        assert_eq!(f.step(0.5, 1.0 / 60.0), 0.5);
        let a = alpha(1.0, 1.0 / 60.0);
        let v = f.step(1.0, 1.0 / 60.0);
        assert!((v - (0.5 + a * 0.5)).abs() < 1e-12);
        // A higher beta follows a fast move sooner.
        let (mut slow, mut fast) = (OneEuro::new(1.0, 0.0, 1.0), OneEuro::new(1.0, 10.0, 1.0));
        let (mut s, mut q) = (0.0, 0.0);
        for k in 0..10 {
            let x = if k == 0 { 0.0 } else { 1.0 };
            s = slow.step(x, 1.0 / 60.0);
            q = fast.step(x, 1.0 / 60.0);
        }
        assert!(q > s, "{q} vs {s}");
    }

    #[test]
    fn names_map_drop_and_merge() {
        let shapes = arkit();
        let named = shapes.clone();
        let vrm1 =
            NameMap::new(&Located::new(Names::Preset("vrm1".into())), &shapes, &named).unwrap();
        assert_eq!(
            vrm1.names,
            [
                "happy",
                "angry",
                "sad",
                "relaxed",
                "aa",
                "ih",
                "ou",
                "ee",
                "oh",
                "blink",
                "blinkLeft",
                "blinkRight"
            ]
        );
        let mut w = vec![0f32; 52];
        w[23] = 0.2; // mouthSmileLeft
        w[24] = 0.6; // mouthSmileRight
        w[17] = 0.9; // jawOpen
        let mut out = vec![0f32; vrm1.names.len()];
        vrm1.apply(&w, &mut out);
        assert!((out[0] - 0.4).abs() < 1e-7 && out[4] == 0.9);
        let vrm0 =
            NameMap::new(&Located::new(Names::Preset("vrm0".into())), &shapes, &named).unwrap();
        assert_eq!(vrm0.names[0], "Joy");
        let t: std::collections::BTreeMap<String, Located<String>> = [
            ("jawOpen", "JAW"),
            ("tongueOut", "-"),
            ("mouthSmileLeft+mouthSmileRight", "smile"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), Located::new(v.to_string())))
        .collect();
        let m = NameMap::new(&Located::new(Names::Table(t)), &shapes, &named).unwrap();
        assert_eq!(m.names.len(), 52);
        assert_eq!(m.names[17], "JAW");
        assert!(!m.names.iter().any(|n| n == "tongueOut" || n == "jawOpen"));
        assert_eq!(m.names.last().unwrap(), "smile");
        let mut out = vec![0f32; 52];
        m.apply(&w, &mut out);
        assert_eq!(out[17], 0.9);
        assert!((out[51] - 0.4).abs() < 1e-7);
        assert!(NameMap::identity(&named).is_identity());
        let bad: std::collections::BTreeMap<String, Located<String>> =
            [("jawOpne".to_string(), Located::new("x".to_string()))]
                .into_iter()
                .collect();
        assert!(
            NameMap::new(&Located::new(Names::Table(bad)), &shapes, &named)
                .unwrap_err()
                .to_string()
                .contains("jawOpne")
        );
    }
}
