//! Matching the phone sequences of two takes of the same utterance, and the phone-by-phone
//! time map it gives (the paper's phoneme-based time warping, section 4).

use crate::formats::alignment::is_silence;
use crate::formats::Segment;

/// A phone as the matcher sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Phone {
    /// Label with stress digits removed, upper case.
    pub key: String,
    /// Start, seconds.
    pub start: f64,
    /// End, seconds.
    pub end: f64,
}

/// The speech phones of a tier: silences and pauses dropped, zero-length entries skipped.
pub fn speech_phones(entries: &[Segment]) -> Vec<Phone> {
    entries
        .iter()
        .filter(|s| !is_silence(&s.label) && s.end > s.start)
        .map(|s| Phone {
            key: s
                .label
                .trim()
                .trim_end_matches(|c: char| c.is_ascii_digit())
                .to_uppercase(),
            start: s.start,
            end: s.end,
        })
        .collect()
}

/// Aligns two phone sequences (Needleman-Wunsch: match +2, mismatch -1, gap -1) and returns the
/// index pairs of equal phones, in order.
pub fn match_phones(a: &[Phone], b: &[Phone]) -> Vec<(usize, usize)> {
    let (n, m) = (a.len(), b.len());
    let mut score = vec![0i32; (n + 1) * (m + 1)];
    let at = |i: usize, j: usize| i * (m + 1) + j;
    for i in 0..=n {
        score[at(i, 0)] = -(i as i32);
    }
    for j in 0..=m {
        score[at(0, j)] = -(j as i32);
    }
    for i in 1..=n {
        for j in 1..=m {
            let s = if a[i - 1].key == b[j - 1].key { 2 } else { -1 };
            score[at(i, j)] = (score[at(i - 1, j - 1)] + s)
                .max(score[at(i - 1, j)] - 1)
                .max(score[at(i, j - 1)] - 1);
        }
    }
    let (mut i, mut j) = (n, m);
    let mut pairs = Vec::new();
    while i > 0 && j > 0 {
        let s = if a[i - 1].key == b[j - 1].key { 2 } else { -1 };
        if score[at(i, j)] == score[at(i - 1, j - 1)] + s {
            if s > 0 {
                pairs.push((i - 1, j - 1));
            }
            i -= 1;
            j -= 1;
        } else if score[at(i, j)] == score[at(i - 1, j)] - 1 {
            i -= 1;
        } else {
            j -= 1;
        }
    }
    pairs.reverse();
    pairs
}

/// Reference-time width given to a pause that only the other take has, seconds.
const PAUSE_SQUEEZE_S: f64 = 1e-9;

/// A monotone piecewise-linear map from one take's time to another's.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeMap {
    /// (time in the reference take, time in the other take), increasing in both.
    pub anchors: Vec<(f64, f64)>,
}

impl TimeMap {
    /// The map through the boundaries of matched phones, from (0, 0) to the two take ends.
    pub fn new(a: &[Phone], b: &[Phone], pairs: &[(usize, usize)], end_a: f64, end_b: f64) -> Self {
        let mut anchors = vec![(0.0, 0.0)];
        for &(i, j) in pairs {
            anchors.push((a[i].start, b[j].start));
            anchors.push((a[i].end, b[j].end));
        }
        anchors.push((end_a, end_b));
        // Keep the map strictly increasing in the reference time and never decreasing in the
        // other. Where the other take pauses between two phones the reference speaks without a
        // break, the pause is squeezed into a nanosecond, so both phones still map one to one.
        let mut clean: Vec<(f64, f64)> = Vec::with_capacity(anchors.len());
        for p in anchors {
            match clean.last() {
                Some(&(_, y)) if p.1 < y => {}
                Some(&(x, y)) if p.0 <= x => {
                    if p.1 > y {
                        clean.push((x + PAUSE_SQUEEZE_S, p.1));
                    }
                }
                _ => clean.push(p),
            }
        }
        TimeMap { anchors: clean }
    }

    /// Reference times where the map jumps over a pause of the other take (squeezed out).
    pub fn squeezes(&self) -> impl Iterator<Item = f64> + '_ {
        self.anchors
            .windows(2)
            .filter(|w| w[1].0 - w[0].0 <= 2.0 * PAUSE_SQUEEZE_S)
            .map(|w| w[0].0)
    }

    /// The other take's time for reference time `t` (held at the ends).
    pub fn map(&self, t: f64) -> f64 {
        let a = &self.anchors;
        if t <= a[0].0 {
            return a[0].1;
        }
        let k = a.partition_point(|p| p.0 <= t);
        if k >= a.len() {
            return a[a.len() - 1].1;
        }
        let (p, q) = (a[k - 1], a[k]);
        p.1 + (t - p.0) / (q.0 - p.0) * (q.1 - p.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ph(labels: &str, dur: f64) -> Vec<Phone> {
        labels
            .split_whitespace()
            .enumerate()
            .map(|(i, k)| Phone {
                key: k.into(),
                start: i as f64 * dur,
                end: (i + 1) as f64 * dur,
            })
            .collect()
    }

    #[test]
    fn tolerates_an_inserted_and_a_changed_phone() {
        let a = ph("DH AH B ER CH K AH N UW", 0.1);
        let b = ph("DH AH B ER T CH K AX N UW", 0.12);
        let p = match_phones(&a, &b);
        assert_eq!(p.len(), 8);
        assert!(p.contains(&(4, 5)));
        let map = TimeMap::new(&a, &b, &p, 1.0, 1.3);
        assert!((map.map(0.45) - (b[5].start + 0.5 * 0.12)).abs() < 1e-9);
        assert_eq!(map.map(5.0), 1.3);
    }
}
