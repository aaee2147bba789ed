//! The monitor (SPEC section 13): an HTTP server on the daemon's tokio runtime. `GET
//! /api/status` is one JSON object (its schema: `tools/status.schema.json`), `GET /metrics`
//! is Prometheus text exposition (`expressd_*`), `POST /api/control` takes the same controls
//! as OSC and sends them down the same bounded channel. It only reads the counters the
//! threads publish (atomics), so it costs the synthesis thread nothing. On an address other
//! machines reach, every request needs `Authorization: Bearer <[monitor] token>`.

use super::actors::Roster;
use super::control::{self, Controls};
use super::osc::Control;
use super::reject::Reject;
use super::stats::{self, Stats, BINS};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use std::fmt::Write;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

/// What the handlers read.
#[derive(Clone)]
pub(crate) struct Monitor {
    pub roster: tokio::sync::watch::Receiver<Roster>,
    pub stats: Arc<Stats>,
    pub controls: Controls,
    pub start: Instant,
    /// The bearer token every request needs (an address other machines reach); none = open.
    pub token: Option<String>,
}

/// The router.
pub(crate) fn router(m: Monitor) -> axum::Router {
    axum::Router::new()
        .route("/api/status", get(status))
        .route("/metrics", get(metrics))
        .route("/api/control", post(control_request))
        .with_state(m)
}

fn authorised(m: &Monitor, h: &HeaderMap) -> bool {
    let Some(t) = &m.token else { return true };
    let ok = h
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|v| v.trim() == t);
    if !ok {
        m.stats.monitor_refused.fetch_add(1, Ordering::Relaxed);
    }
    ok
}

fn unauthorised() -> Response {
    (
        StatusCode::UNAUTHORIZED,
        [(header::WWW_AUTHENTICATE, "Bearer")],
        "a bearer token ([monitor] token) is needed\n",
    )
        .into_response()
}

fn json(v: serde_json::Value) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], v.to_string()).into_response()
}

fn latency_ms(counts: &[u64; BINS]) -> serde_json::Value {
    let p = |q| stats::percentile(counts, q).map(|ns| ns / 1e6);
    serde_json::json!({ "p50": p(0.5), "p99": p(0.99) })
}

/// The status object (`tools/status.schema.json`).
pub(crate) fn status_json(m: &Monitor) -> serde_json::Value {
    let s = &m.stats;
    let r = m.roster.borrow().clone();
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let malformed: serde_json::Map<String, serde_json::Value> = Reject::ALL
        .iter()
        .zip(&s.bad)
        .map(|(r, c)| (r.name().to_string(), n(c).into()))
        .collect();
    let ignored: serde_json::Map<String, serde_json::Value> = s
        .ignored()
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.into()))
        .collect();
    let actors: Vec<serde_json::Value> = r
        .iter()
        .map(|v| {
            let st = &v.stats;
            let (e, mix) = st.mix(v.emotions.len());
            let mixes: serde_json::Map<String, serde_json::Value> = v
                .emotions
                .iter()
                .zip(&mix)
                .map(|(name, x)| (name.clone(), (*x as f64).into()))
                .collect();
            serde_json::json!({
                "name": v.name(),
                "stream_id": v.cfg.stream_id,
                "frames_in": n(&st.frames_in),
                "frames_out": n(&st.frames_out),
                "late": n(&st.late),
                "restarts": n(&st.restarts),
                "dropped_input_ring": n(&st.drop_input_ring),
                "markers_rig": n(&st.markers_rig),
                "markers_seen": n(&st.markers_seen),
                "emotion": v.emotions.get(e),
                "intensity": mix.get(e).map(|x| *x as f64),
                "mix": mixes,
                "latency_ms": latency_ms(&st.latency.snapshot()),
            })
        })
        .collect();
    serde_json::json!({
        "version": env!("CARGO_PKG_VERSION"),
        "uptime_s": m.start.elapsed().as_secs_f64(),
        "frames_in": n(&s.frames_in),
        "frames_out": n(&s.frames_out),
        "dropped": {
            "input_ring": n(&s.drop_input_ring),
            "output_ring": n(&s.drop_output_ring),
        },
        "malformed": malformed,
        "ignored": ignored,
        "late": n(&s.late),
        "restarts": n(&s.restarts),
        "send_errors": n(&s.send_errors),
        "sent_late": n(&s.sent_late),
        "ticks_skipped": n(&s.overruns),
        "latency_ms": latency_ms(&s.latency.snapshot()),
        "actors": actors,
    })
}

async fn status(State(m): State<Monitor>, h: HeaderMap) -> Response {
    if !authorised(&m, &h) {
        return unauthorised();
    }
    json(status_json(&m))
}

/// A label value, escaped as the text format says.
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// The Prometheus text exposition.
pub(crate) fn metrics_text(m: &Monitor) -> String {
    let s = &m.stats;
    let r = m.roster.borrow().clone();
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let mut o = String::with_capacity(8192);
    let family = |o: &mut String, name: &str, kind: &str, help: &str| {
        let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}");
    };
    family(&mut o, "expressd_up", "gauge", "1 while the daemon runs.");
    let _ = writeln!(o, "expressd_up 1");
    family(
        &mut o,
        "expressd_uptime_seconds",
        "gauge",
        "Seconds since the daemon started.",
    );
    let _ = writeln!(
        o,
        "expressd_uptime_seconds {}",
        m.start.elapsed().as_secs_f64()
    );
    family(
        &mut o,
        "expressd_frames_in_total",
        "counter",
        "Good marker frames received, per actor.",
    );
    for v in r.iter() {
        let _ = writeln!(
            o,
            "expressd_frames_in_total{{actor=\"{}\"}} {}",
            label(v.name()),
            n(&v.stats.frames_in)
        );
    }
    family(
        &mut o,
        "expressd_frames_out_total",
        "counter",
        "Frames sent, per actor.",
    );
    for v in r.iter() {
        let _ = writeln!(
            o,
            "expressd_frames_out_total{{actor=\"{}\"}} {}",
            label(v.name()),
            n(&v.stats.frames_out)
        );
    }
    family(
        &mut o,
        "expressd_dropped_total",
        "counter",
        "Frames dropped, by cause.",
    );
    for (cause, c) in [
        ("input-ring", &s.drop_input_ring),
        ("output-ring", &s.drop_output_ring),
        ("record-ring", &s.record_dropped),
    ] {
        let _ = writeln!(o, "expressd_dropped_total{{cause=\"{cause}\"}} {}", n(c));
    }
    family(
        &mut o,
        "expressd_malformed_total",
        "counter",
        "Malformed datagrams, by cause.",
    );
    for (r, c) in Reject::ALL.iter().zip(&s.bad) {
        let _ = writeln!(
            o,
            "expressd_malformed_total{{cause=\"{}\"}} {}",
            r.name(),
            n(c)
        );
    }
    family(
        &mut o,
        "expressd_ignored_total",
        "counter",
        "Traffic counted and ignored, by cause.",
    );
    for (k, v) in s.ignored() {
        let _ = writeln!(o, "expressd_ignored_total{{cause=\"{k}\"}} {v}");
    }
    family(
        &mut o,
        "expressd_late_total",
        "counter",
        "Late or duplicate frames, per actor.",
    );
    for v in r.iter() {
        let _ = writeln!(
            o,
            "expressd_late_total{{actor=\"{}\"}} {}",
            label(v.name()),
            n(&v.stats.late)
        );
    }
    family(
        &mut o,
        "expressd_send_errors_total",
        "counter",
        "Datagrams a target refused.",
    );
    let _ = writeln!(o, "expressd_send_errors_total {}", n(&s.send_errors));
    family(
        &mut o,
        "expressd_sent_late_total",
        "counter",
        "Frames sent over 2 ms after their grid instant.",
    );
    let _ = writeln!(o, "expressd_sent_late_total {}", n(&s.sent_late));
    family(
        &mut o,
        "expressd_intensity",
        "gauge",
        "Each actor's intensity of each emotion (the current one has current=\"1\").",
    );
    for v in r.iter() {
        let (e, mix) = v.stats.mix(v.emotions.len());
        for (k, (name, x)) in v.emotions.iter().zip(&mix).enumerate() {
            let _ = writeln!(
                o,
                "expressd_intensity{{actor=\"{}\",emotion=\"{}\",current=\"{}\"}} {x}",
                label(v.name()),
                label(name),
                (k == e) as u8
            );
        }
    }
    family(
        &mut o,
        "expressd_latency_seconds",
        "histogram",
        "Receive-to-send time beyond the resampling delay.",
    );
    let counts = s.latency.snapshot();
    let mut acc = 0u64;
    // Buckets every four bins (about 19% apart) from 1 us, then +Inf.
    for (b, c) in counts.iter().enumerate() {
        acc += c;
        if b % 4 == 3 && b < BINS - 1 {
            let _ = writeln!(
                o,
                "expressd_latency_seconds_bucket{{le=\"{:e}\"}} {acc}",
                stats::bin_upper_ns(b) * 1e-9
            );
        }
    }
    let _ = writeln!(o, "expressd_latency_seconds_bucket{{le=\"+Inf\"}} {acc}");
    let _ = writeln!(
        o,
        "expressd_latency_seconds_sum {}",
        s.latency.sum_ns() as f64 * 1e-9
    );
    let _ = writeln!(o, "expressd_latency_seconds_count {acc}");
    o
}

async fn metrics(State(m): State<Monitor>, h: HeaderMap) -> Response {
    if !authorised(&m, &h) {
        return unauthorised();
    }
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        metrics_text(&m),
    )
        .into_response()
}

/// `POST /api/control` with a JSON body: `{"intensity": 0.4}`, `{"expression": "sad"}`,
/// `{"mix": ["happy", 0.3]}` or `{"calibrate": true}`, and `"actor": "ana"` for one actor.
pub(crate) fn parse_control(body: &[u8]) -> Result<(Option<String>, Control), String> {
    let v: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| format!("not JSON: {e}"))?;
    let o = v.as_object().ok_or("expected a JSON object")?;
    let actor = match o.get("actor") {
        None => None,
        Some(a) => Some(a.as_str().ok_or("\"actor\" is not a string")?.to_string()),
    };
    let unit = |x: &serde_json::Value| {
        x.as_f64()
            .filter(|x| (0.0..=1.0).contains(x))
            .map(|x| x as f32)
    };
    let c = if let Some(x) = o.get("intensity") {
        Control::Intensity(unit(x).ok_or("\"intensity\" is not a number 0..1")?)
    } else if let Some(e) = o.get("expression") {
        Control::Expression(
            e.as_str()
                .ok_or("\"expression\" is not a string")?
                .to_string(),
        )
    } else if let Some(m) = o.get("mix") {
        match m.as_array().map(|a| a.as_slice()) {
            Some([e, x]) => Control::Mix(
                e.as_str().ok_or("\"mix\" is [emotion, value]")?.to_string(),
                unit(x).ok_or("\"mix\" is [emotion, value 0..1]")?,
            ),
            _ => return Err("\"mix\" is [emotion, value]".into()),
        }
    } else if o.get("calibrate").and_then(|c| c.as_bool()) == Some(true) {
        Control::Calibrate
    } else {
        return Err("expected one of intensity, expression, mix, calibrate".into());
    };
    Ok((actor, c))
}

async fn control_request(
    State(m): State<Monitor>,
    h: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    if !authorised(&m, &h) {
        return unauthorised();
    }
    let r = m.roster.borrow().clone();
    let result = parse_control(&body)
        .and_then(|(actor, c)| control::apply(&r, &m.controls, actor.as_deref(), &c));
    match result {
        Ok(reached) => {
            m.stats.control_ok.fetch_add(1, Ordering::Relaxed);
            json(serde_json::json!({ "reached": reached }))
        }
        Err(e) => {
            m.stats.control_bad.fetch_add(1, Ordering::Relaxed);
            (
                StatusCode::BAD_REQUEST,
                [(header::CONTENT_TYPE, "application/json")],
                serde_json::json!({ "error": e }).to_string(),
            )
                .into_response()
        }
    }
}
