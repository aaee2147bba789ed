//! C3D: the motion-capture file every studio writes (Vicon, Qualisys, OptiTrack, Optotrak, ...).
//!
//! Reading covers Intel, DEC and MIPS processor types, integer and float storage with
//! POINT:SCALE, the residual word (negative = occluded), the header's pointer to the parameter
//! section, POINT:LABELS2.., frame counts past 65,535 (TRIAL:ACTUAL_START_FIELD/END_FIELD), and
//! counts analog channels (their samples are skipped). A truncated file gives the frames that are
//! present and a warning saying how many the header promised.
//!
//! Why not `c3dio` for the read path: on the files in `shared/data` it rejects TESTBPI.c3d
//! (`AnalogBytesPerFrameMismatch`), keeps first/last frame in `u16` (long takes are miscounted),
//! underflows on a zero block pointer in the header, and builds a per-point struct grid that is
//! slower than decoding straight into the take. It stays in the test suite as an independent
//! oracle: where it reads a file, both readers must agree.
//!
//! Writing produces Intel, float storage with POINT:USED/FRAMES/RATE/SCALE/UNITS/LABELS(2)/
//! DATA_START and TRIAL:ACTUAL_START_FIELD/END_FIELD, so long takes survive py-c3d and ezc3d.

use crate::error::ParseError;
use crate::formats::take::{mm_per_unit, Take};
use std::collections::HashMap;

const BLOCK: usize = 512;
/// Parameter-section processor codes (byte 4 of the parameter section).
const PROC_INTEL: u8 = 84;
const PROC_DEC: u8 = 85;
const PROC_MIPS: u8 = 86;
/// Largest value of a 16-bit header frame word; longer takes keep their count in TRIAL.
const HEADER_FRAME_MAX: u32 = 65_535;

/// How the file encodes numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Processor {
    /// Little-endian integers, IEEE floats.
    Intel,
    /// Little-endian integers, VAX F-floating floats.
    Dec,
    /// Big-endian integers and IEEE floats (SGI/MIPS).
    Mips,
}

impl Processor {
    /// Name as `inspect --json` prints it.
    pub fn name(self) -> &'static str {
        match self {
            Processor::Intel => "intel",
            Processor::Dec => "dec",
            Processor::Mips => "mips",
        }
    }

    #[inline(always)]
    fn u16(self, b: [u8; 2]) -> u16 {
        match self {
            Processor::Mips => u16::from_be_bytes(b),
            _ => u16::from_le_bytes(b),
        }
    }

    #[inline(always)]
    fn i16(self, b: [u8; 2]) -> i16 {
        self.u16(b) as i16
    }

    #[inline(always)]
    fn f32(self, b: [u8; 4]) -> f32 {
        match self {
            Processor::Intel => f32::from_le_bytes(b),
            Processor::Mips => f32::from_be_bytes(b),
            Processor::Dec => {
                // VAX F-floating: 16-bit words swapped relative to IEEE little-endian, and an
                // exponent bias two higher (hidden bit at 0.5 rather than 1.0), hence / 4.
                if b[1] & 0x7f == 0 && b[0] & 0x80 == 0 {
                    return 0.0;
                }
                f32::from_le_bytes([b[2], b[3], b[0], b[1]]) / 4.0
            }
        }
    }
}

/// How point coordinates are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// 16-bit integers times POINT:SCALE.
    Integer,
    /// 32-bit floats.
    Float,
}

impl Storage {
    /// Name as `inspect --json` prints it.
    pub fn name(self) -> &'static str {
        match self {
            Storage::Integer => "integer",
            Storage::Float => "float",
        }
    }
}

/// What the header and parameters of a C3D file say.
#[derive(Debug, Clone, PartialEq)]
pub struct C3dInfo {
    /// Number encoding.
    pub processor: Processor,
    /// Point storage.
    pub storage: Storage,
    /// POINT:RATE (or the header's rate).
    pub rate_hz: f64,
    /// First frame number.
    pub first_frame: u32,
    /// Frames the file declares.
    pub frames_declared: usize,
    /// Frames actually present in the data section.
    pub frames: usize,
    /// Point labels (POINT:LABELS, LABELS2, ...), one per point.
    pub labels: Vec<String>,
    /// POINT:UNITS as written.
    pub units: String,
    /// POINT:SCALE (negative = float storage).
    pub scale: f32,
    /// ANALOG:USED.
    pub analog_channels: usize,
    /// ANALOG:RATE.
    pub analog_rate_hz: f64,
    /// Analog words stored per point frame.
    pub analog_words_per_frame: usize,
    /// Byte offset of the data section.
    pub data_start: usize,
    /// Things a user should know (truncation, unknown units, ...).
    pub warnings: Vec<String>,
}

impl C3dInfo {
    /// Bytes per stored frame (points and analog).
    pub fn frame_bytes(&self) -> usize {
        let word = match self.storage {
            Storage::Integer => 2,
            Storage::Float => 4,
        };
        (self.labels.len() * 4 + self.analog_words_per_frame) * word
    }

    /// Millimetres per file unit.
    pub fn mm_per_unit(&self) -> f64 {
        mm_per_unit(&self.units).unwrap_or(1.0)
    }
}

/// A C3D file read into memory: its description and its points as a take in millimetres.
#[derive(Debug, Clone)]
pub struct C3d {
    /// Header and parameters.
    pub info: C3dInfo,
    /// The points, in mm, occluded = NaN.
    pub take: Take,
}

struct Param<'a> {
    dtype: i8,
    dims: Vec<usize>,
    data: &'a [u8],
}

struct Params<'a> {
    proc: Processor,
    map: HashMap<(String, String), Param<'a>>,
    /// Repairs made while reading the section.
    warnings: Vec<String>,
}

/// Whether a parameter or group record could start at `at`: a name of 1..=32 printable
/// characters and a non-zero group id.
fn plausible_record(bytes: &[u8], at: usize, end: usize) -> bool {
    let (Some(&nc), Some(&id)) = (bytes.get(at), bytes.get(at + 1)) else {
        return false;
    };
    let n = (nc as i8).unsigned_abs() as usize;
    if at + 2 + n > end {
        return false;
    }
    let name = &bytes[at + 2..at + 2 + n];
    (1..=32).contains(&n)
        && id != 0
        && name
            .iter()
            .all(|&b| b.is_ascii_alphanumeric() || b == b'_' || b == b' ')
}

fn err(place: impl Into<String>, what: impl Into<String>) -> ParseError {
    ParseError::new(place, what)
}

fn get<const N: usize>(b: &[u8], at: usize, place: &str) -> Result<[u8; N], ParseError> {
    b.get(at..at + N)
        .and_then(|s| s.try_into().ok())
        .ok_or_else(|| err(format!("byte {at}"), format!("file ends inside {place}")))
}

impl<'a> Params<'a> {
    fn parse(
        bytes: &'a [u8],
        start: usize,
        end: usize,
        proc: Processor,
    ) -> Result<Self, ParseError> {
        let mut map = HashMap::new();
        let mut groups: HashMap<i8, String> = HashMap::new();
        let mut pending: Vec<(i8, String, Param<'a>)> = Vec::new();
        let mut warnings = Vec::new();
        let end = end.min(bytes.len());
        let mut at = start + 4;
        while at + 2 <= end {
            let nchars = bytes[at] as i8;
            let id = bytes[at + 1] as i8;
            if nchars == 0 || id == 0 {
                break;
            }
            let n = nchars.unsigned_abs() as usize;
            let name_at = at + 2;
            let name_bytes = bytes.get(name_at..name_at + n).ok_or_else(|| {
                err(
                    format!("parameter section, byte {at}"),
                    "name runs past the end",
                )
            })?;
            let name = String::from_utf8_lossy(name_bytes)
                .trim()
                .to_ascii_uppercase();
            let off_at = name_at + n;
            let offset = proc.i16(get::<2>(bytes, off_at, "a parameter")?) as i64;
            let body = off_at + 2;
            let next = if offset <= 0 {
                end
            } else {
                off_at + offset as usize
            };
            let past_end = || {
                err(
                    format!("parameter {name}, byte {off_at}"),
                    "offset to the next parameter points past the parameter section",
                )
            };
            if next > end && offset > 0 && id < 0 {
                return Err(past_end());
            }
            if id < 0 {
                groups.insert(-id, name);
            } else {
                let dtype = *bytes
                    .get(body)
                    .ok_or_else(|| err(format!("parameter {name}"), "missing type"))?
                    as i8;
                let ndims = *bytes
                    .get(body + 1)
                    .ok_or_else(|| err(format!("parameter {name}"), "missing dimensions"))?
                    as usize;
                let dims: Vec<usize> = bytes
                    .get(body + 2..body + 2 + ndims)
                    .ok_or_else(|| err(format!("parameter {name}"), "dimensions run past the end"))?
                    .iter()
                    .map(|&d| d as usize)
                    .collect();
                let elem = match dtype {
                    -1 | 1 => 1,
                    2 => 2,
                    4 => 4,
                    t => {
                        return Err(err(
                            format!("parameter {name}"),
                            format!("unknown data type {t}"),
                        ))
                    }
                };
                let count = dims
                    .iter()
                    .try_fold(1usize, |a, &d| a.checked_mul(d))
                    .and_then(|c| c.checked_mul(elem))
                    .ok_or_else(|| {
                        err(
                            format!("parameter {name}"),
                            "dimensions are impossibly large",
                        )
                    })?;
                let data_at = body + 2 + ndims;
                let data = bytes
                    .get(data_at..data_at.saturating_add(count))
                    .ok_or_else(|| {
                        err(
                            format!("parameter {name}"),
                            "data run past the end of the file",
                        )
                    })?;
                // Where the record really ends: data, a description length, the description.
                let desc_at = data_at + count;
                let own_end = desc_at + 1 + bytes.get(desc_at).copied().unwrap_or(0) as usize;
                if offset > 0
                    && next != own_end
                    && own_end < end
                    && !plausible_record(bytes, next, end)
                    && plausible_record(bytes, own_end, end)
                {
                    // Some writers (OptiTrack exports of POINT:LABELS among them) get the offset
                    // wrong; the record's own length finds the next one.
                    warnings.push(format!(
                        "parameter {name}: its offset to the next parameter points to byte {next}, but the parameter ends at byte {own_end}; read on from its end"
                    ));
                    pending.push((id, name, Param { dtype, dims, data }));
                    at = own_end;
                    continue;
                }
                if next > end && offset > 0 {
                    return Err(past_end());
                }
                pending.push((id, name, Param { dtype, dims, data }));
            }
            if offset <= 0 {
                break;
            }
            at = next;
        }
        for (gid, name, p) in pending {
            let group = groups
                .get(&gid)
                .cloned()
                .unwrap_or_else(|| format!("#{gid}"));
            map.insert((group, name), p);
        }
        Ok(Params {
            proc,
            map,
            warnings,
        })
    }

    fn get(&self, group: &str, name: &str) -> Option<&Param<'a>> {
        self.map.get(&(group.to_string(), name.to_string()))
    }

    /// Numeric values of a parameter as f64 (integers read unsigned when `unsigned`).
    fn numbers(&self, group: &str, name: &str, unsigned: bool) -> Option<Vec<f64>> {
        let p = self.get(group, name)?;
        let v = match p.dtype {
            1 => p.data.iter().map(|&b| b as f64).collect(),
            2 => p
                .data
                .chunks_exact(2)
                .map(|c| {
                    let b = [c[0], c[1]];
                    if unsigned {
                        self.proc.u16(b) as f64
                    } else {
                        self.proc.i16(b) as f64
                    }
                })
                .collect(),
            4 => p
                .data
                .chunks_exact(4)
                .map(|c| self.proc.f32([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            _ => return None,
        };
        Some(v)
    }

    fn number(&self, group: &str, name: &str, unsigned: bool) -> Option<f64> {
        self.numbers(group, name, unsigned)?
            .first()
            .copied()
            .filter(|v| v.is_finite())
    }

    fn strings(&self, group: &str, name: &str) -> Option<Vec<String>> {
        let p = self.get(group, name)?;
        if p.dtype != -1 {
            return None;
        }
        let width = p.dims.first().copied().unwrap_or(p.data.len()).max(1);
        if p.dims.is_empty() {
            return Some(vec![clean(p.data)]);
        }
        Some(p.data.chunks(width).map(clean).collect())
    }
}

fn clean(b: &[u8]) -> String {
    String::from_utf8_lossy(b)
        .trim_end_matches(['\0', ' '])
        .trim_start()
        .to_string()
}

/// Reads the header and parameter section (no point data).
pub fn read_info(bytes: &[u8]) -> Result<C3dInfo, ParseError> {
    if bytes.len() < BLOCK {
        return Err(err(
            "header",
            format!(
                "file is {} bytes, shorter than the 512-byte C3D header",
                bytes.len()
            ),
        ));
    }
    let param_block = bytes[0] as usize;
    if param_block == 0 {
        return Err(err(
            "header byte 0",
            "parameter section pointer is 0 (not a C3D file?)",
        ));
    }
    let pstart = (param_block - 1) * BLOCK;
    if bytes.len() < pstart + 4 {
        return Err(err(
            "header byte 0",
            format!("parameter section at block {param_block} lies past the end of the file"),
        ));
    }
    let proc = match bytes[pstart + 3] {
        PROC_INTEL => Processor::Intel,
        PROC_DEC => Processor::Dec,
        PROC_MIPS => Processor::Mips,
        other => {
            return Err(err(
                format!("parameter section byte {}", pstart + 3),
                format!("unknown processor type {other} (expected 84 Intel, 85 DEC or 86 MIPS)"),
            ))
        }
    };
    let nblocks = bytes[pstart + 2] as usize;
    let hw = |word: usize| proc.u16([bytes[2 * word - 2], bytes[2 * word - 1]]);
    let hf = |word: usize| {
        let i = 2 * word - 2;
        proc.f32([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]])
    };
    let h_points = hw(2) as usize;
    let h_analog_words = hw(3) as usize;
    let h_first = hw(4) as u32;
    let h_last = hw(5) as u32;
    let h_scale = hf(7);
    let h_data_block = hw(9) as usize;
    let h_rate = hf(11);

    let pend = pstart + nblocks.max(1) * BLOCK;
    let params = Params::parse(bytes, pstart, pend, proc)?;

    let points = params
        .number("POINT", "USED", true)
        .map(|v| v as usize)
        .unwrap_or(h_points);
    let scale = params
        .number("POINT", "SCALE", false)
        .map(|v| v as f32)
        .unwrap_or(h_scale);
    if !scale.is_finite() {
        return Err(err("POINT:SCALE", "scale is not a finite number"));
    }
    let storage = if scale < 0.0 {
        Storage::Float
    } else {
        Storage::Integer
    };
    let rate = params
        .number("POINT", "RATE", false)
        .unwrap_or(h_rate as f64);
    let rate_hz = if rate.is_finite() && rate > 0.0 {
        rate
    } else if h_rate.is_finite() && h_rate > 0.0 {
        h_rate as f64
    } else {
        return Err(err(
            "POINT:RATE",
            format!("frame rate {rate} is not positive"),
        ));
    };
    let data_block = params
        .number("POINT", "DATA_START", true)
        .map(|v| v as usize)
        .filter(|&b| b > 0)
        .unwrap_or(h_data_block);
    if data_block == 0 {
        return Err(err("header word 9", "data section pointer is 0"));
    }
    let data_start = (data_block - 1) * BLOCK;

    // Labels: POINT:LABELS, then LABELS2, LABELS3, ... (one parameter holds at most 255).
    let mut labels: Vec<String> = Vec::with_capacity(points);
    if let Some(l) = params.strings("POINT", "LABELS") {
        labels.extend(l);
        let mut k = 2;
        while labels.len() < points {
            match params.strings("POINT", &format!("LABELS{k}")) {
                Some(l) => labels.extend(l),
                None => break,
            }
            k += 1;
        }
    }
    labels.truncate(points);
    let mut warnings = params.warnings.clone();
    while labels.len() < points {
        labels.push(format!("Point{}", labels.len() + 1));
    }
    let units = params
        .strings("POINT", "UNITS")
        .and_then(|u| u.into_iter().next())
        .unwrap_or_else(|| "mm".to_string());
    if mm_per_unit(&units).is_none() {
        warnings.push(format!(
            "POINT:UNITS {units:?} is not a known length unit; treated as mm"
        ));
    }

    // Frame range: TRIAL fields carry 32-bit numbers for takes past the 16-bit header words.
    let trial = |name: &str| -> Option<u32> {
        let v = params.numbers("TRIAL", name, true)?;
        if v.len() >= 2 {
            Some(v[0] as u32 + ((v[1] as u32) << 16))
        } else {
            v.first().map(|&x| x as u32)
        }
    };
    let (first_frame, frames_declared) =
        match (trial("ACTUAL_START_FIELD"), trial("ACTUAL_END_FIELD")) {
            (Some(s), Some(e)) if e >= s && e >= h_last => (s, (e - s + 1) as usize),
            _ => {
                let mut n = if h_last >= h_first {
                    (h_last - h_first + 1) as usize
                } else {
                    0
                };
                if h_last == HEADER_FRAME_MAX {
                    if let Some(f) = params.number("POINT", "LONG_FRAMES", false) {
                        n = n.max(f as usize);
                    }
                }
                if let Some(f) = params.number("POINT", "FRAMES", true) {
                    if f as usize > n && h_last >= HEADER_FRAME_MAX - 1 {
                        n = f as usize;
                    }
                }
                (h_first, n)
            }
        };

    let analog_channels = params
        .number("ANALOG", "USED", true)
        .map(|v| v as usize)
        .unwrap_or(0);
    let analog_rate_hz = params.number("ANALOG", "RATE", false).unwrap_or(0.0);
    let ratio = analog_rate_hz / rate_hz;
    let analog_words_per_frame = if analog_channels > 0 && analog_rate_hz > 0.0 {
        if !(ratio.is_finite() && ratio < 65_536.0) {
            return Err(err(
                "ANALOG:RATE",
                format!("analog rate {analog_rate_hz} Hz is not a sensible multiple of the point rate {rate_hz} Hz"),
            ));
        }
        analog_channels * ratio.round() as usize
    } else if analog_channels > 0 {
        h_analog_words
    } else {
        0
    };

    let mut info = C3dInfo {
        processor: proc,
        storage,
        rate_hz,
        first_frame,
        frames_declared,
        frames: 0,
        labels,
        units,
        scale,
        analog_channels,
        analog_rate_hz,
        analog_words_per_frame,
        data_start,
        warnings,
    };
    let fb = info.frame_bytes();
    let avail = bytes.len().saturating_sub(data_start);
    let present = avail.checked_div(fb).unwrap_or(frames_declared);
    info.frames = frames_declared.min(present);
    if info.frames < frames_declared {
        info.warnings.push(format!(
            "truncated: the file declares {} frames but holds {} (read those)",
            frames_declared, info.frames
        ));
    }
    Ok(info)
}

/// Reads a whole C3D file into a take (mm, occluded = NaN).
pub fn read(bytes: &[u8]) -> Result<C3d, ParseError> {
    let info = read_info(bytes)?;
    let factor = info.mm_per_unit() as f32;
    let m = info.labels.len();
    let mut data = vec![0f32; info.frames * m * 3];
    decode_points(bytes, &info, 0, info.frames, factor, &mut data);
    let take = Take {
        labels: info.labels.clone(),
        rate_hz: info.rate_hz,
        first_frame: info.first_frame,
        data,
    };
    Ok(C3d { info, take })
}

/// Frame `f`'s points in the file's own units, `None` for occluded ones.
pub fn frame_in_file_units(bytes: &[u8], info: &C3dInfo, f: usize) -> Vec<Option<[f32; 3]>> {
    if f >= info.frames {
        return Vec::new();
    }
    let mut out = vec![0f32; info.labels.len() * 3];
    decode_points(bytes, info, f, 1, 1.0, &mut out);
    out.chunks_exact(3)
        .map(|p| {
            if p[0].is_finite() {
                Some([p[0], p[1], p[2]])
            } else {
                None
            }
        })
        .collect()
}

/// Decodes `count` frames starting at `first` into `out` (frame-major xyz), scaled by `factor`.
fn decode_points(
    bytes: &[u8],
    info: &C3dInfo,
    first: usize,
    count: usize,
    factor: f32,
    out: &mut [f32],
) {
    let m = info.labels.len();
    if m == 0 {
        // A file of analog channels only (or none): no points to decode.
        return;
    }
    let fb = info.frame_bytes();
    let proc = info.processor;
    let scale = info.scale.abs();
    for (k, dst) in out.chunks_exact_mut(m * 3).take(count).enumerate() {
        let start = info.data_start + (first + k) * fb;
        let frame = &bytes[start..start + fb];
        match info.storage {
            Storage::Float => {
                for (src, p) in frame[..m * 16]
                    .chunks_exact(16)
                    .zip(dst.chunks_exact_mut(3))
                {
                    let x = proc.f32([src[0], src[1], src[2], src[3]]);
                    let y = proc.f32([src[4], src[5], src[6], src[7]]);
                    let z = proc.f32([src[8], src[9], src[10], src[11]]);
                    let w = proc.f32([src[12], src[13], src[14], src[15]]);
                    // The fourth word is an integer (cameras << 8 | residual) stored as a float.
                    if w < 0.0 || !(x.is_finite() && y.is_finite() && z.is_finite()) {
                        p.fill(f32::NAN);
                    } else {
                        p[0] = x * factor;
                        p[1] = y * factor;
                        p[2] = z * factor;
                    }
                }
            }
            Storage::Integer => {
                let f = scale * factor;
                for (src, p) in frame[..m * 8].chunks_exact(8).zip(dst.chunks_exact_mut(3)) {
                    let w = proc.i16([src[6], src[7]]);
                    if w < 0 {
                        p.fill(f32::NAN);
                    } else {
                        p[0] = proc.i16([src[0], src[1]]) as f32 * f;
                        p[1] = proc.i16([src[2], src[3]]) as f32 * f;
                        p[2] = proc.i16([src[4], src[5]]) as f32 * f;
                    }
                }
            }
        }
    }
}

/// Residual and camera mask of frame `f`, marker `m` (`None` when occluded), as py-c3d reports them.
pub fn residual_camera(bytes: &[u8], info: &C3dInfo, f: usize, m: usize) -> Option<(f32, u8)> {
    if f >= info.frames || m >= info.labels.len() {
        return None;
    }
    let start = info.data_start + f * info.frame_bytes();
    let word: i32 = match info.storage {
        Storage::Float => {
            let i = start + m * 16 + 12;
            info.processor.f32(bytes[i..i + 4].try_into().ok()?) as i32
        }
        Storage::Integer => {
            let i = start + m * 8 + 6;
            info.processor.i16([bytes[i], bytes[i + 1]]) as i32
        }
    };
    if word < 0 {
        return None;
    }
    Some((
        (word & 0xff) as f32 * info.scale.abs(),
        ((word >> 8) & 0x7f) as u8,
    ))
}

// ---------------------------------------------------------------------------------------------
// Writing

/// The residual scale written in POINT:SCALE (negative: float storage).
const WRITE_SCALE: f32 = -0.1;

struct ParamWriter {
    out: Vec<u8>,
}

impl ParamWriter {
    fn group(&mut self, id: i8, name: &str) {
        self.out.push(name.len() as u8);
        self.out.push((-id) as u8);
        self.out.extend_from_slice(name.as_bytes());
        self.out.extend_from_slice(&3i16.to_le_bytes()); // offset (2) + description length (1)
        self.out.push(0);
    }

    fn param(&mut self, group: i8, name: &str, dtype: i8, dims: &[u8], data: &[u8]) {
        self.out.push(name.len() as u8);
        self.out.push(group as u8);
        self.out.extend_from_slice(name.as_bytes());
        let offset = 2 + 1 + 1 + dims.len() + data.len() + 1;
        self.out.extend_from_slice(&(offset as i16).to_le_bytes());
        self.out.push(dtype as u8);
        self.out.push(dims.len() as u8);
        self.out.extend_from_slice(dims);
        self.out.extend_from_slice(data);
        self.out.push(0);
    }

    fn i16s(&mut self, group: i8, name: &str, v: &[i16]) {
        let data: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        let dims: &[u8] = if v.len() == 1 { &[] } else { &[v.len() as u8] };
        self.param(group, name, 2, dims, &data);
    }

    fn f32s(&mut self, group: i8, name: &str, v: &[f32]) {
        let data: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        let dims: &[u8] = if v.len() == 1 { &[] } else { &[v.len() as u8] };
        self.param(group, name, 4, dims, &data);
    }

    fn strings(&mut self, group: i8, name: &str, v: &[String]) {
        let width = v.iter().map(|s| s.len()).max().unwrap_or(0).clamp(1, 255);
        let mut data = Vec::with_capacity(width * v.len());
        for s in v {
            let b = s.as_bytes();
            let n = b.len().min(width);
            data.extend_from_slice(&b[..n]);
            data.extend(std::iter::repeat_n(b' ', width - n));
        }
        self.param(group, name, -1, &[width as u8, v.len() as u8], &data);
    }
}

/// Header and parameter blocks for a float, Intel C3D of this take's shape and `frames` frames.
///
/// The size does not depend on `frames`, so a recorder can rewrite these blocks in place as a
/// take grows.
pub fn header_blocks(labels: &[String], rate_hz: f64, first_frame: u32, frames: usize) -> Vec<u8> {
    let m = labels.len();
    let last = first_frame as u64 + frames as u64 - if frames > 0 { 1 } else { 0 };
    let mut pw = ParamWriter { out: Vec::new() };
    pw.group(1, "POINT");
    pw.group(2, "ANALOG");
    pw.group(3, "TRIAL");
    pw.i16s(1, "USED", &[m as u16 as i16]);
    pw.i16s(
        1,
        "FRAMES",
        &[frames.min(HEADER_FRAME_MAX as usize) as u16 as i16],
    );
    pw.f32s(1, "RATE", &[rate_hz as f32]);
    pw.f32s(1, "SCALE", &[WRITE_SCALE]);
    pw.strings(1, "UNITS", &["mm".to_string()]);
    // DATA_START is patched below once the parameter section's size is known.
    let data_start_at = pw.out.len() + 2 + "DATA_START".len() + 2 + 2;
    pw.i16s(1, "DATA_START", &[0]);
    for (k, chunk) in labels.chunks(255).enumerate() {
        let name = if k == 0 {
            "LABELS".to_string()
        } else {
            format!("LABELS{}", k + 1)
        };
        pw.strings(1, &name, chunk);
    }
    if labels.is_empty() {
        pw.strings(1, "LABELS", &[]);
    }
    pw.i16s(2, "USED", &[0]);
    pw.f32s(2, "RATE", &[rate_hz as f32]);
    pw.f32s(2, "GEN_SCALE", &[1.0]);
    pw.i16s(
        3,
        "ACTUAL_START_FIELD",
        &[
            (first_frame & 0xffff) as u16 as i16,
            (first_frame >> 16) as u16 as i16,
        ],
    );
    pw.i16s(
        3,
        "ACTUAL_END_FIELD",
        &[
            (last & 0xffff) as u16 as i16,
            ((last >> 16) & 0xffff) as u16 as i16,
        ],
    );
    pw.out.extend_from_slice(&[0, 0]); // end of parameters

    let param_len = 4 + pw.out.len();
    let nblocks = param_len.div_ceil(BLOCK);
    let data_block = 2 + nblocks;
    let mut params = vec![0u8; nblocks * BLOCK];
    params[0] = 1;
    params[1] = 0x50;
    params[2] = nblocks as u8;
    params[3] = PROC_INTEL;
    params[4..4 + pw.out.len()].copy_from_slice(&pw.out);
    let ds = 4 + data_start_at;
    params[ds..ds + 2].copy_from_slice(&(data_block as u16).to_le_bytes());

    let mut header = vec![0u8; BLOCK];
    header[0] = 2;
    header[1] = 0x50;
    let put16 = |h: &mut Vec<u8>, word: usize, v: u16| {
        h[2 * word - 2..2 * word].copy_from_slice(&v.to_le_bytes())
    };
    let putf = |h: &mut Vec<u8>, word: usize, v: f32| {
        h[2 * word - 2..2 * word + 2].copy_from_slice(&v.to_le_bytes())
    };
    put16(&mut header, 2, m as u16);
    put16(&mut header, 3, 0);
    put16(&mut header, 4, first_frame.min(HEADER_FRAME_MAX) as u16);
    put16(&mut header, 5, last.min(HEADER_FRAME_MAX as u64) as u16);
    put16(&mut header, 6, 0);
    putf(&mut header, 7, WRITE_SCALE);
    put16(&mut header, 9, data_block as u16);
    put16(&mut header, 10, 1); // analog samples per frame: ANALOG:RATE equals POINT:RATE
    putf(&mut header, 11, rate_hz as f32);
    header.extend_from_slice(&params);
    header
}

/// Appends one frame (mm, NaN = occluded) in the written layout.
pub fn encode_frame(frame: &[f32], out: &mut Vec<u8>) {
    for p in frame.chunks_exact(3) {
        if p.iter().all(|v| v.is_finite()) {
            for v in p {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&0f32.to_le_bytes());
        } else {
            out.extend_from_slice(&[0u8; 12]);
            out.extend_from_slice(&(-1f32).to_le_bytes());
        }
    }
}

/// The whole file for a take: Intel, float storage, mm.
pub fn write(take: &Take) -> Vec<u8> {
    let frames = take.frames();
    let mut out = header_blocks(&take.labels, take.rate_hz, take.first_frame, frames);
    out.reserve(frames * take.markers() * 16 + BLOCK);
    for f in 0..frames {
        encode_frame(take.frame(f), &mut out);
    }
    let pad = out.len().div_ceil(BLOCK) * BLOCK - out.len();
    out.extend(std::iter::repeat_n(0u8, pad));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_take(frames: usize, markers: usize) -> Take {
        let labels = (0..markers).map(|i| format!("M{i:03}")).collect();
        let mut t = Take::new(labels, 120.0, frames);
        for (i, v) in t.data.iter_mut().enumerate() {
            *v = (i as f32 * 0.37).sin() * 100.0;
        }
        t.data[4] = f32::NAN;
        t.data[3] = f32::NAN;
        t.data[5] = f32::NAN;
        t
    }

    #[test]
    fn round_trip_keeps_every_value_and_occlusion() {
        let t = small_take(50, 7);
        let bytes = write(&t);
        let back = read(&bytes).unwrap();
        assert_eq!(back.info.frames, 50);
        assert_eq!(back.take.labels, t.labels);
        for (a, b) in t.data.iter().zip(&back.take.data) {
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
        }
    }

    #[test]
    fn long_take_frame_count_survives_header_limit() {
        let t = small_take(70_000, 1);
        let back = read(&write(&t)).unwrap();
        assert_eq!(back.info.frames_declared, 70_000);
        assert_eq!(back.take.frames(), 70_000);
    }

    #[test]
    fn more_than_255_labels_use_labels2() {
        let t = small_take(3, 300);
        let back = read(&write(&t)).unwrap();
        assert_eq!(back.take.labels, t.labels);
    }

    #[test]
    fn dec_float_conversion() {
        // 1.0 in VAX F-floating is 0x4080 0x0000 (words), stored little-endian per word.
        assert_eq!(Processor::Dec.f32([0x80, 0x40, 0, 0]), 1.0);
        assert_eq!(Processor::Dec.f32([0x80, 0xc0, 0, 0]), -1.0);
        assert_eq!(Processor::Dec.f32([0, 0, 0, 0]), 0.0);
    }
}
