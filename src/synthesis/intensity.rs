//! Expression intensity over time (the paper's section 6; SPEC section 6): a constant, or a CSV
//! curve `time_s,<emotion>[,<emotion>...]` (or `time_s,intensity` for the chosen expression),
//! values 0..1, interpolated by monotone cubic (Fritsch-Carlson: no overshoot), ends held.

use crate::error::ParseError;

/// A monotone cubic through points `(t, v)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    t: Vec<f64>,
    v: Vec<f64>,
    m: Vec<f64>,
}

impl Curve {
    /// A curve through the points (times strictly increasing).
    pub fn new(t: Vec<f64>, v: Vec<f64>) -> Self {
        let n = t.len();
        let mut m = vec![0.0; n];
        if n >= 2 {
            let d: Vec<f64> = (0..n - 1)
                .map(|i| (v[i + 1] - v[i]) / (t[i + 1] - t[i]))
                .collect();
            m[0] = d[0];
            m[n - 1] = d[n - 2];
            for i in 1..n - 1 {
                m[i] = if d[i - 1] * d[i] <= 0.0 {
                    0.0
                } else {
                    0.5 * (d[i - 1] + d[i])
                };
            }
            // Fritsch-Carlson: limit the tangents so each piece stays monotone.
            for i in 0..n - 1 {
                if d[i] == 0.0 {
                    m[i] = 0.0;
                    m[i + 1] = 0.0;
                    continue;
                }
                let a = m[i] / d[i];
                let b = m[i + 1] / d[i];
                let s = a * a + b * b;
                if s > 9.0 {
                    let tau = 3.0 / s.sqrt();
                    m[i] = tau * a * d[i];
                    m[i + 1] = tau * b * d[i];
                }
            }
        }
        Curve { t, v, m }
    }

    /// A constant.
    pub fn constant(v: f64) -> Self {
        Curve {
            t: vec![0.0],
            v: vec![v],
            m: vec![0.0],
        }
    }

    /// Value at time `t` (ends held).
    pub fn at(&self, t: f64) -> f64 {
        let n = self.t.len();
        if n == 1 || t <= self.t[0] {
            return self.v[0];
        }
        if t >= self.t[n - 1] {
            return self.v[n - 1];
        }
        let i = self.t.partition_point(|&x| x <= t) - 1;
        let h = self.t[i + 1] - self.t[i];
        let u = (t - self.t[i]) / h;
        let (u2, u3) = (u * u, u * u * u);
        let h00 = 2.0 * u3 - 3.0 * u2 + 1.0;
        let h10 = u3 - 2.0 * u2 + u;
        let h01 = -2.0 * u3 + 3.0 * u2;
        let h11 = u3 - u2;
        (h00 * self.v[i] + h10 * h * self.m[i] + h01 * self.v[i + 1] + h11 * h * self.m[i + 1])
            .clamp(0.0, 1.0)
    }
}

/// Intensity per emotion over time.
#[derive(Debug, Clone, PartialEq)]
pub struct Intensity {
    /// (emotion, curve) pairs.
    pub curves: Vec<(String, Curve)>,
}

impl Intensity {
    /// One emotion at a constant intensity.
    pub fn constant(emotion: &str, v: f64) -> Self {
        Intensity {
            curves: vec![(emotion.to_string(), Curve::constant(v))],
        }
    }

    /// Parses a curve file. A column named `intensity` belongs to `default_emotion`.
    pub fn parse_csv(text: &str, default_emotion: &str) -> Result<Self, ParseError> {
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines
            .next()
            .ok_or_else(|| ParseError::new("line 1", "the file is empty"))?;
        let cols: Vec<String> = header
            .split(',')
            .map(|s| s.trim().trim_start_matches('\u{feff}').to_string())
            .collect();
        if cols.first().map(|s| s.as_str()) != Some("time_s") || cols.len() < 2 {
            return Err(ParseError::new(
                "line 1",
                format!("header must be time_s,<emotion>[,<emotion>...] (or time_s,intensity); found {header:?}"),
            ));
        }
        let names: Vec<String> = cols[1..]
            .iter()
            .map(|c| {
                if c == "intensity" {
                    default_emotion.to_string()
                } else {
                    c.clone()
                }
            })
            .collect();
        let mut t = Vec::new();
        let mut v: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
        for (i, line) in lines {
            let place = format!("line {}", i + 1);
            let fields: Vec<&str> = line.split(',').map(|s| s.trim()).collect();
            if fields.len() != cols.len() {
                return Err(ParseError::new(
                    place,
                    format!("{} fields, the header has {}", fields.len(), cols.len()),
                ));
            }
            let num = |s: &str| s.parse::<f64>().ok().filter(|x| x.is_finite());
            let time = num(fields[0]).ok_or_else(|| {
                ParseError::new(&place, format!("time {:?} is not a number", fields[0]))
            })?;
            if let Some(&last) = t.last() {
                if time <= last {
                    return Err(ParseError::new(place, format!("time {time} s is not after the previous {last} s (times must increase)")));
                }
            }
            t.push(time);
            for (k, f) in fields[1..].iter().enumerate() {
                let x = num(f).ok_or_else(|| {
                    ParseError::new(&place, format!("{} value {f:?} is not a number", names[k]))
                })?;
                if !(0.0..=1.0).contains(&x) {
                    return Err(ParseError::new(
                        place,
                        format!("{} intensity {x} is outside 0..1", names[k]),
                    ));
                }
                v[k].push(x);
            }
        }
        if t.is_empty() {
            return Err(ParseError::new("line 2", "no rows after the header"));
        }
        Ok(Intensity {
            curves: names
                .into_iter()
                .zip(v)
                .map(|(n, vals)| (n, Curve::new(t.clone(), vals)))
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotone_cubic_does_not_overshoot() {
        let c = Curve::new(vec![0.0, 1.0, 2.0, 3.0], vec![0.0, 1.0, 1.0, 0.0]);
        for k in 0..=300 {
            let v = c.at(k as f64 / 100.0);
            assert!((0.0..=1.0).contains(&v));
        }
        assert_eq!(c.at(1.5), 1.0);
        assert_eq!(c.at(-1.0), 0.0);
        assert_eq!(c.at(9.0), 0.0);
        let steep = Curve::new(vec![0.0, 1.0, 1.1, 5.0], vec![0.0, 0.1, 0.9, 1.0]);
        let mut prev = 0.0;
        for k in 0..=500 {
            let v = steep.at(k as f64 / 100.0);
            assert!(v + 1e-12 >= prev, "not monotone at {k}");
            prev = v;
        }
    }

    #[test]
    fn csv_errors_name_the_line() {
        assert!(
            Intensity::parse_csv("time_s,happy\n0,0.5\n1,1.5\n", "happy")
                .unwrap_err()
                .to_string()
                .contains("line 3")
        );
        assert!(
            Intensity::parse_csv("time_s,happy\n1,0.5\n0.5,0.2\n", "happy")
                .unwrap_err()
                .to_string()
                .contains("increase")
        );
        assert!(Intensity::parse_csv("t,happy\n", "happy").is_err());
        let i = Intensity::parse_csv("time_s,intensity\n0,0\n2,1\n", "sad").unwrap();
        assert_eq!(i.curves[0].0, "sad");
        assert_eq!(i.curves[0].1.at(1.0), 0.5);
    }
}
