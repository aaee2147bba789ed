//! The monitor (SPEC section 13): an HTTP server on the daemon's tokio runtime. `GET /` is
//! the page (`monitor.html`, embedded: no external scripts, fonts or CDNs), `GET /ws` streams
//! what the page shows as JSON at up to 30 Hz (and takes its controls), `GET
//! /api/status` is one JSON object (its schema: `tools/status.schema.json`), `GET /metrics`
//! is Prometheus text exposition (`expressd_*`), `POST /api/control` takes the same controls
//! as OSC and sends them down the same bounded channel. It only reads the counters the
//! threads publish (atomics), so it costs the synthesis thread nothing. On an address other
//! machines reach, every request needs `Authorization: Bearer <[monitor] token>` (or
//! `?token=`, which is how a browser's page and its WebSocket carry it).

use super::actors::Roster;
use super::control::{self, Controls};
use super::osc::Control;
use super::reject::Reject;
use super::stats::{self, Stats, BINS};
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use std::collections::HashMap;
use std::fmt::Write;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the handlers read.
#[derive(Clone)]
pub(crate) struct Monitor {
    pub roster: tokio::sync::watch::Receiver<Roster>,
    pub stats: Arc<Stats>,
    pub controls: Controls,
    pub start: Instant,
    /// The bearer token every request needs (an address other machines reach); none = open.
    pub token: Option<String>,
    /// Becomes true when the daemon stops (the page's sessions close then).
    pub stop: tokio::sync::watch::Receiver<bool>,
    /// The page's frames, built once for every page that watches ([`feed_loop`]).
    pub feed: Feed,
}

/// The newest frame of the page's data, shared by every `/ws` session, and the wake-up a
/// session gives the feed when it starts watching (with no page watching, the feed sleeps).
#[derive(Clone)]
pub(crate) struct Feed(
    Arc<tokio::sync::watch::Sender<Utf8Bytes>>,
    Arc<tokio::sync::Notify>,
);

impl Default for Feed {
    fn default() -> Self {
        Feed(
            Arc::new(tokio::sync::watch::Sender::new(Utf8Bytes::from_static(""))),
            Default::default(),
        )
    }
}

/// The page (HTML, CSS and JavaScript in one file).
const PAGE: &str = include_str!("monitor.html");

/// How often `/ws` sends a frame (30 Hz).
const WS_EVERY: Duration = Duration::from_millis(33);

/// The router (and the task that builds the page's frames while a page watches).
pub(crate) fn router(m: Monitor) -> axum::Router {
    tokio::spawn(feed_loop(m.clone()));
    axum::Router::new()
        .route("/", get(page))
        .route("/ws", get(ws))
        .route("/api/status", get(status))
        .route("/metrics", get(metrics))
        .route("/api/control", post(control_request))
        .with_state(m)
}

type Params = Query<HashMap<String, String>>;

fn authorised(m: &Monitor, h: &HeaderMap, q: &Params) -> bool {
    let Some(t) = &m.token else { return true };
    let header = h
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|v| v.trim() == t);
    let ok = header || q.get("token").is_some_and(|v| v == t);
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

/// Whether an actor's solve is offset by a calibration (any offset not zero).
fn calibrated(st: &stats::ActorStats) -> bool {
    st.calibration
        .iter()
        .any(|c| f64::from_bits(c.load(Ordering::Relaxed)) != 0.0)
}

/// Malformed datagrams by cause.
fn malformed(s: &Stats) -> serde_json::Map<String, serde_json::Value> {
    Reject::ALL
        .iter()
        .zip(&s.bad)
        .map(|(r, c)| (r.name().to_string(), c.load(Ordering::Relaxed).into()))
        .collect()
}

/// Traffic counted and ignored, by cause.
fn ignored(s: &Stats) -> serde_json::Map<String, serde_json::Value> {
    s.ignored()
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.into()))
        .collect()
}

/// An actor's name and counters, as the status and the page's frames both give them.
fn actor_counters(v: &super::actors::ActorView) -> serde_json::Map<String, serde_json::Value> {
    let st = &v.stats;
    let n = |a: &std::sync::atomic::AtomicU64| serde_json::Value::from(a.load(Ordering::Relaxed));
    [
        ("name", v.name().into()),
        ("frames_in", n(&st.frames_in)),
        ("frames_out", n(&st.frames_out)),
        ("late", n(&st.late)),
        ("reordered", n(&st.reordered)),
        ("duplicates", n(&st.duplicates)),
        ("held", n(&st.held)),
        (
            "delay_ms",
            (st.delay_us.load(Ordering::Relaxed) as f64 * 1e-3).into(),
        ),
        ("restarts", n(&st.restarts)),
        ("dropped_input_ring", n(&st.drop_input_ring)),
        ("markers_seen", n(&st.markers_seen)),
        ("calibrated", calibrated(st).into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The status object (`tools/status.schema.json`).
pub(crate) fn status_json(m: &Monitor) -> serde_json::Value {
    let s = &m.stats;
    let r = m.roster.borrow().clone();
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let (malformed, ignored) = (malformed(s), ignored(s));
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
            let mut o = actor_counters(v);
            o.insert("stream_id".into(), v.cfg.stream_id.into());
            o.insert("markers_rig".into(), n(&st.markers_rig).into());
            o.insert("emotion".into(), v.emotions.get(e).cloned().into());
            o.insert("intensity".into(), mix.get(e).map(|x| *x as f64).into());
            o.insert("mix".into(), mixes.into());
            o.insert("latency_ms".into(), latency_ms(&st.latency.snapshot()));
            o.insert(
                "capture_to_send_ms".into(),
                latency_ms(&st.capture_age.snapshot()),
            );
            serde_json::Value::Object(o)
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
        "reordered": n(&s.reordered),
        "duplicates": n(&s.duplicates),
        "held": n(&s.held),
        "restarts": n(&s.restarts),
        "clock_steps": n(&s.clock_steps),
        "reconnects": n(&s.reconnects),
        "send_errors": n(&s.send_errors),
        "sent_late": n(&s.sent_late),
        "ticks_skipped": n(&s.overruns),
        "latency_ms": latency_ms(&s.latency.snapshot()),
        "capture_to_send_ms": latency_ms(&s.capture_age.snapshot()),
        "surfaces": surfaces(s),
        "actors": actors,
    })
}

/// The serial fader's and the MIDI device's state: off, unplugged or open.
fn surfaces(s: &Stats) -> serde_json::Value {
    serde_json::json!({
        "fader": stats::surface_name(s.fader_state.load(Ordering::Relaxed)),
        "midi": stats::surface_name(s.midi_state.load(Ordering::Relaxed)),
    })
}

async fn status(State(m): State<Monitor>, h: HeaderMap, q: Params) -> Response {
    if !authorised(&m, &h, &q) {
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
    type Per = fn(&stats::ActorStats) -> &std::sync::atomic::AtomicU64;
    let per: [(&str, &str, Per); 4] = [
        ("expressd_late_total", "Frames that came too late to be used, per actor.", |s| &s.late),
        ("expressd_reordered_total", "Frames that came out of order, per actor.", |s| &s.reordered),
        ("expressd_duplicates_total", "Frames that came twice, per actor.", |s| &s.duplicates),
        (
            "expressd_held_ticks_total",
            "Output ticks sent from the newest frame held (the next had not come in time), per actor.",
            |s| &s.held,
        ),
    ];
    for (name, help, get) in per {
        family(&mut o, name, "counter", help);
        for v in r.iter() {
            let _ = writeln!(
                o,
                "{name}{{actor=\"{}\"}} {}",
                label(v.name()),
                n(get(&v.stats))
            );
        }
    }
    family(
        &mut o,
        "expressd_delay_seconds",
        "gauge",
        "The resampler's delay behind capture time, per actor.",
    );
    for v in r.iter() {
        let _ = writeln!(
            o,
            "expressd_delay_seconds{{actor=\"{}\"}} {}",
            label(v.name()),
            v.stats.delay_us.load(Ordering::Relaxed) as f64 * 1e-6
        );
    }
    for (name, help, c) in [
        (
            "expressd_clock_steps_total",
            "Steps of a sender's capture clock, followed.",
            &s.clock_steps,
        ),
        (
            "expressd_reconnects_total",
            "Connections to a silent Vicon server closed and made again.",
            &s.reconnects,
        ),
    ] {
        family(&mut o, name, "counter", help);
        let _ = writeln!(o, "{name} {}", n(c));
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

async fn metrics(State(m): State<Monitor>, h: HeaderMap, q: Params) -> Response {
    if !authorised(&m, &h, &q) {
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

/// Parses and applies one control request (POST or `/ws`), counted: how many actors it
/// reached, or what was wrong.
fn control_body(m: &Monitor, body: &[u8]) -> Result<usize, String> {
    let r = m.roster.borrow().clone();
    let result = parse_control(body)
        .and_then(|(actor, c)| control::apply(&r, &m.controls, actor.as_deref(), &c));
    match &result {
        Ok(_) => m.stats.control_ok.fetch_add(1, Ordering::Relaxed),
        Err(_) => m.stats.control_bad.fetch_add(1, Ordering::Relaxed),
    };
    result
}

async fn control_request(
    State(m): State<Monitor>,
    h: HeaderMap,
    q: Params,
    body: axum::body::Bytes,
) -> Response {
    if !authorised(&m, &h, &q) {
        return unauthorised();
    }
    match control_body(&m, &body) {
        Ok(reached) => json(serde_json::json!({ "reached": reached })),
        Err(e) => (
            StatusCode::BAD_REQUEST,
            [(header::CONTENT_TYPE, "application/json")],
            serde_json::json!({ "error": e }).to_string(),
        )
            .into_response(),
    }
}

async fn page(State(m): State<Monitor>, h: HeaderMap, q: Params) -> Response {
    if !authorised(&m, &h, &q) {
        return unauthorised();
    }
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        PAGE,
    )
        .into_response()
}

async fn ws(State(m): State<Monitor>, h: HeaderMap, q: Params, up: WebSocketUpgrade) -> Response {
    if !authorised(&m, &h, &q) {
        return unauthorised();
    }
    up.on_upgrade(move |sock| session(m, sock))
}

/// What the page is told once, and again whenever the actors change: each actor's markers,
/// shapes and emotions.
fn layout_json(r: &Roster) -> serde_json::Value {
    let actors: Vec<serde_json::Value> = r
        .iter()
        .map(|v| {
            serde_json::json!({
                "name": v.name(),
                "markers": v.markers,
                "shapes": v.shapes,
                "emotions": v.emotions,
            })
        })
        .collect();
    serde_json::json!({ "type": "layout", "actors": actors })
}

/// The send buffer of each monitor connection, bytes: about 20 frames of one actor's page. A
/// page that reads slowly (a slow link, a hidden tab) gets at most this much of the past, then
/// the newest frame whenever it reads again: it misses frames, and nothing waits for it.
pub(crate) const SEND_BUFFER: usize = 64 * 1024;

/// The receive-to-send latency of the last second, per actor: each `/ws` session keeps the
/// histograms it last read and the window they give.
struct Window {
    at: Instant,
    last: Vec<[u64; BINS]>,
    p: Vec<serde_json::Value>,
}

impl Window {
    fn new() -> Self {
        Window {
            at: Instant::now(),
            last: Vec::new(),
            p: Vec::new(),
        }
    }

    fn update(&mut self, r: &Roster) {
        if self.last.len() == r.len() && self.at.elapsed() < Duration::from_secs(1) {
            return;
        }
        let fresh = self.last.len() != r.len();
        self.at = Instant::now();
        let now: Vec<[u64; BINS]> = r.iter().map(|v| v.stats.latency.snapshot()).collect();
        self.p = now
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let mut d = *c;
                if !fresh {
                    for (d, was) in d.iter_mut().zip(&self.last[k]) {
                        *d = d.saturating_sub(*was);
                    }
                }
                latency_ms(&d)
            })
            .collect();
        self.last = now;
    }
}

/// Rounds for the wire (NaN and infinities are null).
fn round(x: f32, places: i32) -> serde_json::Value {
    if !x.is_finite() {
        return serde_json::Value::Null;
    }
    let k = 10f64.powi(places);
    ((x as f64 * k).round() / k).into()
}

/// One frame of the page's data.
fn frame_json(m: &Monitor, r: &Roster, w: &mut Window) -> String {
    w.update(r);
    let s = &m.stats;
    let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let bits = |a: &std::sync::atomic::AtomicU32| f32::from_bits(a.load(Ordering::Relaxed));
    let actors: Vec<String> = r
        .iter()
        .enumerate()
        .map(|(k, v)| {
            let st = &v.stats;
            let (e, mix) = st.mix(v.emotions.len());
            // The two long arrays are written as text (most of a frame; a tree of values for
            // them cost several times as much).
            let mut markers = String::with_capacity(st.scope_markers.len() * 8 + 2);
            markers.push('[');
            for (k, p) in st.scope_markers.chunks_exact(3).enumerate() {
                if k > 0 {
                    markers.push(',');
                }
                let (x, y, z) = (bits(&p[0]), bits(&p[1]), bits(&p[2]));
                if x.is_finite() && y.is_finite() && z.is_finite() {
                    let _ = write!(markers, "[{x:.1},{y:.1},{z:.1}]");
                } else {
                    markers.push_str("null");
                }
            }
            markers.push(']');
            let mut weights = String::with_capacity(v.shapes.len() * 6 + 2);
            weights.push('[');
            let n_shapes = v.shapes.len().min(st.scope_weights.len());
            for (k, a) in st.scope_weights[..n_shapes].iter().enumerate() {
                if k > 0 {
                    weights.push(',');
                }
                match bits(a) {
                    w if w.is_finite() => {
                        let _ = write!(weights, "{w:.3}");
                    }
                    _ => weights.push_str("null"),
                }
            }
            weights.push(']');
            let mut o = actor_counters(v);
            o.insert("emotion".into(), v.emotions.get(e).cloned().into());
            o.insert("intensity".into(), mix.get(e).map(|x| round(*x, 3)).into());
            o.insert(
                "mix".into(),
                mix.iter().map(|x| round(*x, 3)).collect::<Vec<_>>().into(),
            );
            o.insert("latency_ms".into(), w.p.get(k).cloned().unwrap_or_default());
            // The object as text, then the arrays as written, before its closing brace.
            let mut t = serde_json::Value::Object(o).to_string();
            t.pop();
            let _ = write!(t, ",\"markers\":{markers},\"weights\":{weights}}}");
            t
        })
        .collect();
    let mut f = serde_json::json!({
        "type": "frame",
        "uptime_s": m.start.elapsed().as_secs_f64(),
        "frames_in": n(&s.frames_in),
        "frames_out": n(&s.frames_out),
        "dropped": {
            "input-ring": n(&s.drop_input_ring),
            "output-ring": n(&s.drop_output_ring),
            "record-ring": n(&s.record_dropped),
        },
        "malformed": malformed(s),
        "ignored": ignored(s),
        "late": n(&s.late),
        "sent_late": n(&s.sent_late),
        "send_errors": n(&s.send_errors),
        "surfaces": surfaces(s),
    })
    .to_string();
    f.pop();
    let _ = write!(f, ",\"actors\":[{}]}}", actors.join(","));
    f
}

/// Builds a frame of the page's data every [`WS_EVERY`] while any page watches (once for
/// all of them), until the daemon stops. With no page watching it sleeps until one starts
/// (a daemon nobody looks at wakes for nothing: 30 wake-ups a second were a tenth of its CPU).
async fn feed_loop(m: Monitor) {
    let mut stop = m.stop.clone();
    let mut roster_rx = m.roster.clone();
    let mut window = Window::new();
    let mut tick = tokio::time::interval(WS_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        if m.feed.0.receiver_count() == 0 {
            tokio::select! {
                _ = async { let _ = stop.wait_for(|s| *s).await; } => break,
                _ = m.feed.1.notified() => {}
            }
            // The latency window starts again with the page.
            window = Window::new();
            tick.reset_immediately();
            continue;
        }
        tokio::select! {
            _ = async { let _ = stop.wait_for(|s| *s).await; } => break,
            _ = tick.tick() => {
                if m.feed.0.receiver_count() == 0 {
                    continue;
                }
                if roster_rx.has_changed().unwrap_or(false) {
                    roster_rx.borrow_and_update();
                    window = Window::new();
                }
                let roster = roster_rx.borrow().clone();
                let f = frame_json(&m, &roster, &mut window);
                m.feed.0.send_replace(f.into());
            }
        }
    }
}

/// One page's WebSocket: the layout (again whenever the actors change), then each frame the
/// feed builds (a slow page misses frames, and nothing else waits for it), and the page's
/// controls, each answered.
async fn session(m: Monitor, mut sock: WebSocket) {
    let mut stop = m.stop.clone();
    let mut roster_rx = m.roster.clone();
    let roster = roster_rx.borrow_and_update().clone();
    let mut feed = m.feed.0.subscribe();
    feed.mark_unchanged();
    m.feed.1.notify_one();
    if sock
        .send(Message::Text(layout_json(&roster).to_string().into()))
        .await
        .is_err()
    {
        return;
    }
    loop {
        tokio::select! {
            _ = async { let _ = stop.wait_for(|s| *s).await; } => break,
            changed = feed.changed() => {
                if changed.is_err() {
                    break;
                }
                if roster_rx.has_changed().unwrap_or(false) {
                    let roster = roster_rx.borrow_and_update().clone();
                    let layout = layout_json(&roster).to_string();
                    if sock.send(Message::Text(layout.into())).await.is_err() {
                        return;
                    }
                }
                let f = feed.borrow_and_update().clone();
                if sock.send(Message::Text(f)).await.is_err() {
                    return;
                }
            }
            got = sock.recv() => match got {
                Some(Ok(Message::Text(t))) => {
                    let reply = match control_body(&m, t.as_bytes()) {
                        Ok(reached) => serde_json::json!({ "type": "reply", "reached": reached }),
                        Err(e) => serde_json::json!({ "type": "reply", "error": e }),
                    };
                    if sock.send(Message::Text(reply.to_string().into())).await.is_err() {
                        return;
                    }
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
        }
    }
    let _ = sock.send(Message::Close(None)).await;
}
