//! `expressd serve`: the live daemon, put together. I/O on tokio tasks (marker input in
//! [`super::ingest`], OSC control and reloads in [`super::control`], the status line in
//! [`super::status`], systemd notifications); synthesis on its own thread
//! ([`super::pipeline`]); OSC output on a sender thread that never blocks on a target
//! ([`super::sender`]). Like mini-redis, the caller hands in the shutdown as a future and the
//! reloads as a channel (`main` makes them from SIGTERM and SIGHUP), so tests start the real
//! daemon on `127.0.0.1:0`, reload and stop it at will.

use super::config::Config;
use super::ingest::{self, Ingest, Maps};
use super::osc::Encoder;
use super::pipeline::{self, Command, Core, InFrame, OutFrame, Timing};
use super::stats::{percentile, Stats};
use crate::error::{Error, Result};
use crate::model::Model;
use crate::rig::Rig;
use ringbuf::traits::Split;
use ringbuf::HeapRb;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Frames the input ring holds (about 4 s at 240 Hz; 3 MB): room for a stream replayed at
/// 100x while the synthesis thread is preempted for a few ticks.
const INPUT_RING: usize = 1024;
/// Frames the output ring holds.
const OUTPUT_RING: usize = 256;

/// Where the daemon listens, once it does.
#[derive(Debug, Clone, Copy)]
pub struct Bound {
    /// Marker input.
    pub input: SocketAddr,
    /// OSC control, if enabled.
    pub control: Option<SocketAddr>,
}

/// How the daemon was started.
#[derive(Default)]
pub struct ServeOptions {
    /// The configuration file (re-read on each reload).
    pub config_path: Option<PathBuf>,
    /// Each message re-reads the configuration file and applies what can change live (`main`
    /// sends one per SIGHUP).
    pub reloads: Option<tokio::sync::mpsc::UnboundedReceiver<()>>,
    /// Told the bound addresses once listening.
    pub ready: Option<tokio::sync::oneshot::Sender<Bound>>,
    /// The model and rig to use (otherwise from the configuration, or built in).
    pub assets: Option<(Option<Model>, Rig)>,
    /// Print the status line (every `log.status_interval_s`).
    pub status: bool,
}

/// What the daemon did, when it stops.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Good frames in.
    pub frames_in: u64,
    /// OSC frames out.
    pub frames_out: u64,
    /// Malformed datagrams.
    pub bad: u64,
    /// The malformed datagrams' causes, as printed after their count (" (truncated 2,
    /// length 1)", or "" for none).
    pub bad_causes: String,
    /// Late or duplicate frames.
    pub late: u64,
    /// Traffic counted and ignored, by cause (see [`Stats::ignored`]), as printed.
    pub ignored: String,
    /// New input sequences (a sender that started again).
    pub restarts: u64,
    /// Frames dropped in the rings.
    pub ring_drops: u64,
    /// Synthesis wall time per tick, p50 and p99, microseconds.
    pub synth_us: (f64, f64),
    /// Synthesis CPU time per tick, p50 and p99, microseconds.
    pub synth_cpu_us: (f64, f64),
    /// Receive-to-send latency beyond the resampling delay, p50 and p99, milliseconds.
    pub latency_ms: (f64, f64),
    /// Datagrams a target refused.
    pub send_errors: u64,
    /// Output ticks skipped because the machine stalled the synthesis thread for more than
    /// four periods (it goes on from the present rather than bursting the backlog).
    pub skipped_ticks: u64,
    /// Output frames sent more than 2 ms after their tick's grid instant.
    pub sent_late: u64,
}

/// Loads the configured model and rig, or the built-in ones.
pub fn load_assets(cfg: &Config) -> Result<(Option<Model>, Rig)> {
    let rig = match &cfg.rig.path {
        None => crate::live::builtin::assets(true)?.1,
        Some(p) => Rig::load(p)?,
    };
    let model = match &cfg.model.path {
        None => Some(crate::live::builtin::assets(true)?.0),
        Some(p) => Some(Model::load(p)?),
    };
    Ok((model, rig))
}

/// What `serve --check` does: validates the configuration and opens and checks every file it
/// names (model, rig, labels, rename table, NatNet and Vicon marker maps), as `serve` would
/// at start. The first problem, naming the file and the line.
pub fn check(cfg: &Config) -> Result<()> {
    cfg.validate()
        .map_err(|(k, w)| Error::Usage(format!("{k}: {w}")))?;
    for (key, path) in cfg.files() {
        if !path.exists() {
            return Err(Error::input(
                &path,
                "",
                format!("named by {key} but does not exist"),
            ));
        }
    }
    let (model, rig) = load_assets(cfg)?;
    Core::new(
        &rig,
        model.as_ref(),
        &cfg.expression.emotion,
        cfg.expression.intensity as f32,
        cfg.expression.seed,
        Timing::from(&cfg.resample),
    )?;
    if let Some(p) = &cfg.output.rename {
        let text = std::fs::read_to_string(p).map_err(|e| Error::read(p, e))?;
        crate::rig::naming::parse_renames(&text, &rig.shapes).map_err(|e| e.in_file(p))?;
    }
    Maps::load(cfg, &rig.markers)?;
    Ok(())
}

/// Sends a systemd notification when running under systemd (`NOTIFY_SOCKET`).
pub fn sd_notify(state: &str) {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let Ok(sock) = std::os::unix::net::UnixDatagram::unbound() else {
        return;
    };
    let p = path.to_string_lossy();
    if let Some(name) = p.strip_prefix('@') {
        use std::os::linux::net::SocketAddrExt;
        if let Ok(addr) = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()) {
            let _ = sock.send_to_addr(state.as_bytes(), &addr);
        }
    } else {
        let _ = sock.send_to(state.as_bytes(), &*p);
    }
}

/// Runs the daemon until `shutdown` completes (or SIGTERM, with `opts.signals`).
pub async fn serve(
    cfg: Config,
    shutdown: impl Future<Output = ()>,
    mut opts: ServeOptions,
) -> Result<Summary> {
    cfg.validate()
        .map_err(|(k, w)| Error::Usage(format!("{k}: {w}")))?;
    let (model, rig) = match opts.assets.take() {
        Some(a) => a,
        None => load_assets(&cfg)?,
    };
    let timing = Timing::from(&cfg.resample);
    let core = Core::new(
        &rig,
        model.as_ref(),
        &cfg.expression.emotion,
        cfg.expression.intensity as f32,
        cfg.expression.seed,
        timing,
    )?;
    let emotions: Vec<String> = core.emotions().to_vec();
    if !core.expression_on() {
        tracing::warn!("no model fits the rig's markers: expression is off, weights are the solve of the input alone");
    }
    let preset = cfg.output.naming;
    let renames = match &cfg.output.rename {
        None => Default::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::read(p, e))?;
            crate::rig::naming::parse_renames(&text, &rig.shapes).map_err(|e| e.in_file(p))?
        }
    };
    let names = crate::rig::naming::output_names(&rig.shapes, preset, &renames);
    // Every file the configuration names is read now, whichever input uses it: a bad one is
    // refused at start, as `serve --check` refuses it.
    let maps = Maps::load(&cfg, &rig.markers)?;

    let stats = Arc::new(Stats::default());
    stats
        .markers_rig
        .store(rig.markers.len() as u64, Ordering::Relaxed);
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let (in_prod, in_cons) = HeapRb::<InFrame>::new(INPUT_RING).split();
    let (out_prod, out_cons) = HeapRb::<OutFrame>::new(OUTPUT_RING).split();
    let (ctl_tx, ctl_rx) = crossbeam_channel::bounded::<Command>(64);

    let input = tokio::net::UdpSocket::bind(cfg.input.bind)
        .await
        .map_err(|e| Error::Usage(format!("input.bind {}: {e}", cfg.input.bind)))?;
    super::grow_input_buffer(&input);
    if let Some(group) = cfg.input.multicast {
        let iface = cfg.input.interface;
        input
            .join_multicast_v4(group, iface)
            .map_err(|e| Error::Usage(format!("input.multicast {group} on {iface}: {e}")))?;
    }
    let control = match cfg.control.listen {
        None => None,
        Some(at) => Some(
            tokio::net::UdpSocket::bind(at)
                .await
                .map_err(|e| Error::Usage(format!("control.listen {at}: {e}")))?,
        ),
    };
    let bound = Bound {
        input: input
            .local_addr()
            .map_err(|e| Error::Other(e.to_string()))?,
        control: control.as_ref().and_then(|c| c.local_addr().ok()),
    };

    // Held until serve returns (the kernel drops the request when the file closes).
    let _latency = match cfg.realtime.cpu_dma_latency_us {
        Some(us) => {
            match super::realtime::hold_cpu_latency(us as i32) {
                Ok(r) => {
                    tracing::info!("holding {} at {us} us while running (processors stay out of slower idle states)", super::realtime::CPU_DMA_LATENCY);
                    Some(r)
                }
                Err(e) => {
                    tracing::warn!("realtime.cpu_dma_latency_us: {e}; idle states stay as the system sets them");
                    None
                }
            }
        }
        _ => None,
    };
    // The synthesis thread.
    let synth = {
        let (stats, stop) = (stats.clone(), stop.clone());
        let cpu = cfg.realtime.synth_cpu;
        let wait = cfg.realtime.wait;
        if wait == pipeline::Wait::Spin {
            tracing::warn!("while frames arrive, the synthesis thread polls the clock between ticks and keeps processor {} busy (realtime.wait = \"spin\", for an isolated processor; \"sleep\" is the default)", cpu.unwrap_or(0));
        }
        std::thread::Builder::new()
            .name("expressd-synth".into())
            .spawn(move || {
                super::realtime::tight_timer_slack();
                if let Some(cpu) = cpu {
                    match super::realtime::pin_current_thread(cpu as usize) {
                        Ok(()) => tracing::info!("synthesis thread pinned to processor {cpu}"),
                        Err(e) => tracing::warn!("realtime.synth_cpu: {e}; it runs unpinned"),
                    }
                }
                pipeline::run(wait, core, in_cons, ctl_rx, out_prod, stats, start, stop)
            })
            .map_err(|e| Error::Other(format!("cannot start the synthesis thread: {e}")))?
    };
    // The OSC sender thread.
    let targets: Arc<Mutex<Vec<SocketAddr>>> = Arc::new(Mutex::new(cfg.output.targets.clone()));
    let sender = {
        let (stats, stop, targets) = (stats.clone(), stop.clone(), targets.clone());
        let enc = Encoder::new(
            &names,
            cfg.output.profile == super::config::Profile::Vmc,
            cfg.output.bundle,
            cfg.output.head_pose,
            cfg.output.max_datagram,
        );
        let step = (cfg.resample.rate_hz / cfg.output.rate_hz).round().max(1.0) as u64;
        let delay = cfg.resample.delay_ms * 1e-3;
        let tick = Duration::from_secs_f64(1.0 / cfg.resample.rate_hz);
        std::thread::Builder::new()
            .name("expressd-osc".into())
            .spawn(move || {
                super::realtime::tight_timer_slack();
                super::sender::send_loop(
                    out_cons, enc, step, tick, delay, targets, stats, start, stop,
                )
            })
            .map_err(|e| Error::Other(format!("cannot start the OSC thread: {e}")))?
    };

    // The serial fader, on its own blocking thread.
    let fader_stop = Arc::new(AtomicBool::new(false));
    let fader = if let Some(device) = &cfg.fader.device {
        let fc = super::fader::FaderConfig {
            device: device.to_string_lossy().to_string(),
            baud: cfg.fader.baud,
            raw_min: cfg.fader.raw_min,
            raw_max: cfg.fader.raw_max,
            deadband: cfg.fader.deadband as f32,
        };
        let (tx, em, st) = (ctl_tx.clone(), emotions.clone(), fader_stop.clone());
        let fstats = stats.clone();
        std::thread::Builder::new()
            .name("expressd-fader".into())
            .spawn(move || super::fader::run(fc, em, tx, fstats, st))
            .ok()
    } else {
        None
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let ingest = ingest::spawn(
        &cfg,
        input,
        maps,
        &rig.markers,
        Ingest::new(&cfg, in_prod, stats.clone(), start),
        stop_rx.clone(),
    );
    let ctl_task = control.map(|c| {
        tokio::spawn(super::control::control_loop(
            c,
            emotions.clone(),
            ctl_tx.clone(),
            stats.clone(),
            stop_rx.clone(),
        ))
    });
    let status_task = if opts.status && cfg.log.status_interval_s > 0.0 {
        Some(tokio::spawn(super::status::status_loop(
            stats.clone(),
            emotions.clone(),
            cfg.log.status_interval_s,
            stop_rx.clone(),
        )))
    } else {
        None
    };
    tracing::info!("{}", super::status::start_line(&cfg, &bound, &emotions));
    if let Some(r) = opts.ready.take() {
        let _ = r.send(bound);
    }
    sd_notify("READY=1");
    let watchdog = std::env::var("WATCHDOG_USEC")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .map(|us| Duration::from_micros(us / 2));

    // The configuration as it runs: what a reload compares against and changes.
    let mut running = cfg.clone();
    let mut last_ticks = u64::MAX;
    tokio::pin!(shutdown);
    let mut reloads = opts.reloads.take();
    let mut tick = tokio::time::interval(watchdog.unwrap_or(Duration::from_secs(3600)));
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(()) = async { match reloads.as_mut() { Some(r) => r.recv().await, None => std::future::pending().await } } => {
                super::control::reload(&opts.config_path, &mut running, &emotions, &ctl_tx, &targets);
            }
            _ = tick.tick() => {
                // Alive means ticking: a synthesis thread that is stuck stops the pings, and
                // systemd restarts the daemon.
                let ticks = stats.ticks.load(Ordering::Relaxed);
                if watchdog.is_some() && ticks != last_ticks {
                    sd_notify("WATCHDOG=1");
                }
                last_ticks = ticks;
            }
        }
    }
    sd_notify("STOPPING=1");
    let _ = stop_tx.send(true);
    fader_stop.store(true, Ordering::Relaxed);
    if let Some(f) = fader {
        let _ = f.join();
    }
    let _ = ingest.await;
    if let Some(t) = ctl_task {
        let _ = t.await;
    }
    if let Some(t) = status_task {
        t.abort();
    }
    // Let the last frames drain through synthesis and out.
    tokio::time::sleep(Duration::from_millis(30)).await;
    stop.store(true, Ordering::Relaxed);
    let _ = synth.join();
    let _ = sender.join();
    let (syn, lat, cpu) = (
        stats.synth.snapshot(),
        stats.latency.snapshot(),
        stats.synth_cpu.snapshot(),
    );
    let p = |c: &[u64; super::stats::BINS], q: f64, scale: f64| {
        percentile(c, q).map_or(f64::NAN, |v| v / scale)
    };
    Ok(Summary {
        synth_us: (p(&syn, 0.5, 1e3), p(&syn, 0.99, 1e3)),
        synth_cpu_us: (p(&cpu, 0.5, 1e3), p(&cpu, 0.99, 1e3)),
        latency_ms: (p(&lat, 0.5, 1e6), p(&lat, 0.99, 1e6)),
        send_errors: stats.send_errors.load(Ordering::Relaxed),
        skipped_ticks: stats.overruns.load(Ordering::Relaxed),
        sent_late: stats.sent_late.load(Ordering::Relaxed),
        frames_in: stats.frames_in.load(Ordering::Relaxed),
        frames_out: stats.frames_out.load(Ordering::Relaxed),
        bad: stats.bad_total(),
        bad_causes: stats.bad_causes(),
        late: stats.late.load(Ordering::Relaxed),
        ignored: stats.ignored_text(),
        restarts: stats.restarts.load(Ordering::Relaxed),
        ring_drops: stats.drop_input_ring.load(Ordering::Relaxed)
            + stats.drop_output_ring.load(Ordering::Relaxed),
    })
}
