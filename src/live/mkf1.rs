//! MKF1 marker frames and MKD1 descriptions (SPEC section 7): the UDP wire format relays and
//! `expressd replay` speak. Little-endian throughout.
//!
//! Decoding never panics and never allocates for frames: [`decode_frame`] validates and fills a
//! caller's buffer. Every rejection says why, so the daemon can count it by cause.

/// MKF1 magic.
pub const MAGIC_FRAME: &[u8; 4] = b"MKF1";
/// MKD1 magic.
pub const MAGIC_DESC: &[u8; 4] = b"MKD1";
/// Header length of MKF1 version 1.
pub const HEADER_LEN: usize = 32;
/// Flag: an f32 residual follows each xyz.
pub const FLAG_RESIDUAL: u8 = 1;

pub use super::reject::Reject;

/// Header of a decoded frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    /// Actor / stream id.
    pub stream_id: u32,
    /// Frame number (wraps).
    pub frame_number: u32,
    /// Sender capture time, microseconds (0 = unknown).
    pub capture_time_us: u64,
    /// CRC-32 of the labels joined by "\n".
    pub marker_set_id: u32,
    /// Markers in the frame.
    pub marker_count: usize,
}

fn u16le(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32le(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn f32le(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Decodes an MKF1 datagram, writing positions in mm into `xyz` (3 per marker; occluded = NaN).
pub fn decode_frame(d: &[u8], xyz: &mut [f32]) -> Result<FrameHeader, Reject> {
    if d.len() < 8 {
        return Err(if d.len() >= 4 && &d[..4] != MAGIC_FRAME {
            Reject::Magic
        } else {
            Reject::Short
        });
    }
    if &d[..4] != MAGIC_FRAME {
        return Err(Reject::Magic);
    }
    if u16le(d, 4) != 1 {
        return Err(Reject::Version);
    }
    let hlen = u16le(d, 6) as usize;
    if hlen < HEADER_LEN || d.len() < hlen {
        return Err(Reject::Short);
    }
    let count = u16le(d, 28) as usize;
    let units = d[30];
    let stride = if d[31] & FLAG_RESIDUAL != 0 { 16 } else { 12 };
    if d.len() != hlen + count * stride {
        return Err(Reject::Length);
    }
    if count * 3 > xyz.len() {
        return Err(Reject::TooMany);
    }
    let scale = match units {
        0 => 1.0,
        1 => 1000.0,
        _ => return Err(Reject::Units),
    };
    for k in 0..count {
        let at = hlen + k * stride;
        for a in 0..3 {
            let v = f32le(d, at + 4 * a);
            if v.is_infinite() {
                return Err(Reject::NotFinite);
            }
            xyz[3 * k + a] = v * scale;
        }
        if xyz[3 * k].is_nan() || xyz[3 * k + 1].is_nan() || xyz[3 * k + 2].is_nan() {
            xyz[3 * k..3 * k + 3].fill(f32::NAN);
        }
    }
    Ok(FrameHeader {
        stream_id: u32le(d, 8),
        frame_number: u32le(d, 12),
        capture_time_us: u64::from_le_bytes(d[16..24].try_into().unwrap_or([0; 8])),
        marker_set_id: u32le(d, 24),
        marker_count: count,
    })
}

/// Encodes an MKF1 datagram (mm, no residuals) into `out` (cleared first).
pub fn encode_frame(h: &FrameHeader, xyz: &[f32], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(MAGIC_FRAME);
    out.extend_from_slice(&1u16.to_le_bytes());
    out.extend_from_slice(&(HEADER_LEN as u16).to_le_bytes());
    out.extend_from_slice(&h.stream_id.to_le_bytes());
    out.extend_from_slice(&h.frame_number.to_le_bytes());
    out.extend_from_slice(&h.capture_time_us.to_le_bytes());
    out.extend_from_slice(&h.marker_set_id.to_le_bytes());
    out.extend_from_slice(&((xyz.len() / 3) as u16).to_le_bytes());
    out.push(0);
    out.push(0);
    for v in xyz {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// The marker-set id of a label list: CRC-32 (IEEE) of the labels joined by "\n".
pub fn marker_set_id(labels: &[String]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for (i, l) in labels.iter().enumerate() {
        if i > 0 {
            h.update(b"\n");
        }
        h.update(l.as_bytes());
    }
    h.finalize()
}

/// A decoded MKD1 description.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Description {
    /// Stream id.
    pub stream_id: u32,
    /// Marker-set id it describes.
    pub marker_set_id: u32,
    /// Labels in frame order.
    pub labels: Vec<String>,
}

/// Decodes an MKD1 datagram.
pub fn decode_description(d: &[u8]) -> Result<Description, Reject> {
    if d.len() < 4 || &d[..4] != MAGIC_DESC {
        return Err(Reject::Magic);
    }
    if d.len() < 16 {
        return Err(Reject::Short);
    }
    if u16le(d, 4) != 1 {
        return Err(Reject::Version);
    }
    let stream_id = u32le(d, 6);
    let set = u32le(d, 10);
    let count = u16le(d, 14) as usize;
    let mut labels = Vec::with_capacity(count.min(1024));
    let mut rest = &d[16..];
    for _ in 0..count {
        let end = rest.iter().position(|&b| b == 0).ok_or(Reject::Labels)?;
        let s = std::str::from_utf8(&rest[..end]).map_err(|_| Reject::Labels)?;
        labels.push(s.to_string());
        rest = &rest[end + 1..];
    }
    if !rest.is_empty() {
        return Err(Reject::Labels);
    }
    if marker_set_id(&labels) != set {
        return Err(Reject::Labels);
    }
    Ok(Description {
        stream_id,
        marker_set_id: set,
        labels,
    })
}

/// Encodes an MKD1 datagram.
pub fn encode_description(stream_id: u32, labels: &[String]) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC_DESC);
    out.extend_from_slice(&1u16.to_le_bytes());
    out.extend_from_slice(&stream_id.to_le_bytes());
    out.extend_from_slice(&marker_set_id(labels).to_le_bytes());
    out.extend_from_slice(&(labels.len() as u16).to_le_bytes());
    for l in labels {
        out.extend_from_slice(l.as_bytes());
        out.push(0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let labels: Vec<String> = vec!["A".into(), "B".into()];
        let h = FrameHeader {
            stream_id: 3,
            frame_number: 77,
            capture_time_us: 123456,
            marker_set_id: marker_set_id(&labels),
            marker_count: 2,
        };
        let mut buf = Vec::new();
        encode_frame(&h, &[1.0, 2.0, 3.0, f32::NAN, f32::NAN, f32::NAN], &mut buf);
        let mut xyz = [0f32; 6];
        let back = decode_frame(&buf, &mut xyz).unwrap();
        assert_eq!(back, h);
        assert_eq!(xyz[..3], [1.0, 2.0, 3.0]);
        assert!(xyz[3].is_nan());
        let d = encode_description(3, &labels);
        assert_eq!(decode_description(&d).unwrap().labels, labels);
        buf.pop();
        assert_eq!(decode_frame(&buf, &mut xyz), Err(Reject::Length));
    }
}
