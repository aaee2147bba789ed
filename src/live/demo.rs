//! `expressd demo`: the main job on built-in defaults. The built-in neutral speech is replayed
//! over loopback into the real daemon, which adds the expression at a slowly moving intensity
//! and sends VMC OSC to `--osc` (127.0.0.1:39539 by default), printing its status line, with
//! the monitor page on `--monitor` (127.0.0.1:39580). Once anyone else sets a control (the
//! page's slider, OSC, a fader), the demo stops moving the intensity and says so.

use super::config::Config;
use super::daemon::{serve, ServeOptions, Summary};
use super::replay::{replay, ReplayOptions};
use crate::error::{Error, Result};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Runs the demo for `seconds`, or until `shutdown` completes (`main` gives it Ctrl-C), and
/// returns what the daemon did.
pub fn run(
    seconds: Option<f64>,
    expression: &str,
    osc: &str,
    monitor: &str,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<Summary> {
    let (model, rig) = super::builtin::assets(true)?;
    if !model.emotions.contains_key(expression) {
        return Err(Error::Usage(format!(
            "the built-in model has no emotion {expression:?} (it has {:?})",
            model.emotions.keys().collect::<Vec<_>>()
        )));
    }
    let take = super::builtin::neutral_take()?;
    let mut cfg = Config::default();
    // The demo starts from its defaults every time.
    cfg.state.keep = false;
    cfg.input.bind = SocketAddr::from(([127, 0, 0, 1], 0));
    cfg.control.listen = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
    cfg.output.targets = vec![osc
        .parse()
        .map_err(|_| Error::Usage(format!("--osc {osc:?} is not an address:port")))?];
    cfg.monitor.listen = match monitor {
        "" => None,
        m => Some(m.parse().map_err(|_| {
            Error::Usage(format!(
                "--monitor {m:?} is not an address:port (or \"\" for off)"
            ))
        })?),
    };
    cfg.expression.emotion = expression.to_string();
    cfg.log.status_interval_s = 2.0;
    cfg.validate()
        .map_err(|(k, w)| Error::Usage(format!("--osc: {k}: {w}")))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::Other(e.to_string()))?;
    rt.block_on(async move {
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = ServeOptions { ready: Some(ready_tx), assets: Some((Some(model), rig)), status: true, ..Default::default() };
        let daemon = tokio::spawn(serve(cfg, async { let _ = stop_rx.await; }, opts));
        let bound = ready_rx.await.map_err(|_| Error::Other("the daemon did not start".into()))?;
        tracing::info!(
            "demo: replaying {:.0} s of neutral speech ({} markers at {} Hz) into {}, adding {expression}, sending VMC OSC to {osc}; Ctrl-C stops",
            take.duration_s(),
            take.markers(),
            take.rate_hz,
            bound.input
        );
        let stop = Arc::new(AtomicBool::new(false));
        let player = {
            let stop = stop.clone();
            let opts = ReplayOptions { to: bound.input, looping: true, ..Default::default() };
            std::thread::spawn(move || replay(&take, &opts, &stop))
        };
        // A moving intensity, as a fader would give: up and down over about ten seconds.
        let ctl = tokio::net::UdpSocket::bind("127.0.0.1:0").await.map_err(|e| Error::Other(e.to_string()))?;
        let control = bound.control.ok_or_else(|| Error::Other("no control socket".into()))?;
        let t0 = Instant::now();
        let deadline = seconds.map(|s| t0 + Duration::from_secs_f64(s));
        tokio::pin!(shutdown);
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        let (mut sent, mut user) = (0u64, false);
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                _ = tick.tick() => {
                    if deadline.is_some_and(|d| Instant::now() >= d) { break; }
                    if user { continue; }
                    // A control the demo did not send: someone has the intensity in hand.
                    if bound.stats.control_ok.load(Ordering::Relaxed) > sent {
                        user = true;
                        tracing::info!("demo: a control came from elsewhere (the page, OSC or a fader); the intensity is yours now");
                        continue;
                    }
                    let t = t0.elapsed().as_secs_f64();
                    let v = (0.55 - 0.45 * (t * std::f64::consts::TAU / 10.0).cos()) as f32;
                    let m = rosc::OscPacket::Message(rosc::OscMessage { addr: "/expressd/intensity".into(), args: vec![rosc::OscType::Float(v)] });
                    if let Ok(b) = rosc::encoder::encode(&m) {
                        if ctl.send_to(&b, control).await.is_ok() { sent += 1; }
                    }
                }
            }
        }
        stop.store(true, Ordering::Relaxed);
        let _ = player.join();
        let _ = stop_tx.send(());
        daemon.await.map_err(|e| Error::Other(e.to_string()))?
    })
}
