//! `expressd serve`: the live daemon. I/O on tokio tasks (marker ingest, OSC control, status,
//! signals, systemd notifications); synthesis on its own thread (see [`super::pipeline`]); OSC
//! output on a sender thread that never blocks on a target (non-blocking sockets, errors
//! counted). Like mini-redis, the shutdown signal is handed in as a future, so tests start the
//! real daemon on `127.0.0.1:0` and stop it at will.

use super::config::Config;
use super::mkf1::{self, Reject};
use super::osc::{parse_control, Control, Encoder, FrameInfo};
use super::pipeline::{
    self, Command, Core, InFrame, OutFrame, State, Timing, MAX_MARKERS,
};
use super::stats::{percentile, Stats};
use crate::error::{Error, Result};
use crate::model::Model;
use crate::rig::Rig;
use ringbuf::traits::{Consumer, Producer, Split};
use ringbuf::HeapRb;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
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
    /// The configuration file (re-read on SIGHUP).
    pub config_path: Option<PathBuf>,
    /// Handle SIGHUP (reload) and SIGTERM/SIGINT (stop) itself.
    pub signals: bool,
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
    let rig = if cfg.rig.path.is_empty() {
        crate::live::builtin::assets(true)?.1
    } else {
        Rig::load(std::path::Path::new(&cfg.rig.path))?
    };
    let model = if cfg.model.path.is_empty() {
        Some(crate::live::builtin::assets(true)?.0)
    } else {
        Some(Model::load(std::path::Path::new(&cfg.model.path))?)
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
        Timing {
            rate_hz: cfg.resample.rate_hz,
            delay_s: 0.0,
            hold_s: 0.0,
            ease_s: 0.0,
            max_gap_s: 0.0,
        },
    )?;
    if !cfg.output.rename.is_empty() {
        let p = PathBuf::from(&cfg.output.rename);
        let text = std::fs::read_to_string(&p).map_err(|e| Error::read(&p, e))?;
        crate::rig::naming::parse_renames(&text, &rig.shapes).map_err(|e| e.in_file(&p))?;
    }
    labels_file(cfg)?;
    vicon_map(cfg, &rig.markers)?;
    natnet_map(cfg, &rig.markers)?;
    Ok(())
}

/// The `input.labels` file's labels, if one is named (a file that cannot be read is an error).
fn labels_file(cfg: &Config) -> Result<Option<Vec<String>>> {
    if cfg.input.labels.is_empty() {
        return Ok(None);
    }
    let p = PathBuf::from(&cfg.input.labels);
    let text = std::fs::read_to_string(&p).map_err(|e| Error::read(&p, e))?;
    let labels: Vec<String> = text
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    if labels.is_empty() {
        return Err(Error::input(&p, "", "names no marker (one label per line)"));
    }
    Ok(Some(labels))
}

fn allowed(allow: &[String], src: SocketAddr) -> bool {
    allow.is_empty()
        || allow.iter().any(|a| match a.parse::<SocketAddr>() {
            Ok(s) => s == src,
            Err(_) => a
                .parse::<IpAddr>()
                .map(|ip| ip == src.ip())
                .unwrap_or(false),
        })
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
    let timing = Timing {
        rate_hz: cfg.resample.rate_hz,
        delay_s: cfg.resample.delay_ms * 1e-3,
        hold_s: cfg.resample.hold_ms * 1e-3,
        ease_s: cfg.resample.ease_ms * 1e-3,
        max_gap_s: cfg.resample.max_gap_ms * 1e-3,
    };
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
        eprintln!("expressd: no model fits the rig's markers: expression is off, weights are the solve of the input alone");
    }
    let preset: crate::rig::naming::Preset = cfg.output.naming.parse().map_err(Error::Usage)?;
    let renames = if cfg.output.rename.is_empty() {
        Default::default()
    } else {
        let p = PathBuf::from(&cfg.output.rename);
        let text = std::fs::read_to_string(&p).map_err(|e| Error::read(&p, e))?;
        crate::rig::naming::parse_renames(&text, &rig.shapes).map_err(|e| e.in_file(&p))?
    };
    let names = crate::rig::naming::output_names(&rig.shapes, preset, &renames);
    // Every file the configuration names is read now, whichever input uses it: a bad one is
    // refused at start, as `serve --check` refuses it.
    labels_file(&cfg)?;
    let vicon_markers = vicon_map(&cfg, &rig.markers)?;
    let natnet_markers = natnet_map(&cfg, &rig.markers)?;

    let stats = Arc::new(Stats::default());
    stats
        .markers_rig
        .store(rig.markers.len() as u64, Ordering::Relaxed);
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let (in_prod, in_cons) = HeapRb::<InFrame>::new(INPUT_RING).split();
    let (out_prod, out_cons) = HeapRb::<OutFrame>::new(OUTPUT_RING).split();
    let (ctl_tx, ctl_rx) = crossbeam_channel::bounded::<Command>(64);

    let input = tokio::net::UdpSocket::bind(&cfg.input.bind)
        .await
        .map_err(|e| Error::Usage(format!("input.bind {}: {e}", cfg.input.bind)))?;
    super::grow_input_buffer(&input);
    if !cfg.input.multicast.is_empty() {
        let group: std::net::Ipv4Addr = cfg
            .input
            .multicast
            .parse()
            .map_err(|_| Error::Usage("input.multicast".into()))?;
        let iface: std::net::Ipv4Addr = cfg
            .input
            .interface
            .parse()
            .map_err(|_| Error::Usage("input.interface".into()))?;
        input
            .join_multicast_v4(group, iface)
            .map_err(|e| Error::Usage(format!("input.multicast {group} on {iface}: {e}")))?;
    }
    let control = if cfg.control.listen.is_empty() {
        None
    } else {
        Some(
            tokio::net::UdpSocket::bind(&cfg.control.listen)
                .await
                .map_err(|e| Error::Usage(format!("control.listen {}: {e}", cfg.control.listen)))?,
        )
    };
    let bound = Bound {
        input: input
            .local_addr()
            .map_err(|e| Error::Other(e.to_string()))?,
        control: control.as_ref().and_then(|c| c.local_addr().ok()),
    };

    // Held until serve returns (the kernel drops the request when the file closes).
    let _latency = match cfg.realtime.cpu_dma_latency_us {
        us if us >= 0 => match super::realtime::hold_cpu_latency(us as i32) {
            Ok(r) => {
                eprintln!("expressd: holding {} at {us} us while running (processors stay out of slower idle states)", super::realtime::CPU_DMA_LATENCY);
                Some(r)
            }
            Err(e) => {
                eprintln!("expressd: realtime.cpu_dma_latency_us: {e}; idle states stay as the system sets them");
                None
            }
        },
        _ => None,
    };
    // The synthesis thread.
    let synth = {
        let (stats, stop) = (stats.clone(), stop.clone());
        let cpu = cfg.realtime.synth_cpu;
        let wait = cfg.realtime.wait;
        if wait == pipeline::Wait::Spin {
            eprintln!("expressd: while frames arrive, the synthesis thread polls the clock between ticks and keeps processor {} busy (realtime.wait = \"spin\", for an isolated processor; \"sleep\" is the default)", cfg.realtime.synth_cpu);
        }
        std::thread::Builder::new()
            .name("expressd-synth".into())
            .spawn(move || {
                super::realtime::tight_timer_slack();
                if cpu >= 0 {
                    match super::realtime::pin_current_thread(cpu as usize) {
                        Ok(()) => eprintln!("expressd: synthesis thread pinned to processor {cpu}"),
                        Err(e) => eprintln!("expressd: realtime.synth_cpu: {e}; it runs unpinned"),
                    }
                }
                pipeline::run(wait, core, in_cons, ctl_rx, out_prod, stats, start, stop)
            })
            .map_err(|e| Error::Other(format!("cannot start the synthesis thread: {e}")))?
    };
    // The OSC sender thread.
    let targets: Arc<Mutex<Vec<SocketAddr>>> =
        Arc::new(Mutex::new(parse_targets(&cfg.output.targets)?));
    let sender = {
        let (stats, stop, targets) = (stats.clone(), stop.clone(), targets.clone());
        let enc = Encoder::new(
            &names,
            cfg.output.profile == "vmc",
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
                send_loop(
                    out_cons, enc, step, tick, delay, targets, stats, start, stop,
                )
            })
            .map_err(|e| Error::Other(format!("cannot start the OSC thread: {e}")))?
    };

    // The serial fader, on its own blocking thread.
    let fader_stop = Arc::new(AtomicBool::new(false));
    let fader = if cfg.fader.device.is_empty() {
        None
    } else {
        let fc = super::fader::FaderConfig {
            device: cfg.fader.device.clone(),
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
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let ingest = if cfg.input.format == "vicon" && cfg.input.server.is_empty() {
        tokio::spawn(vicon_udp_loop(
            input,
            cfg.clone(),
            vicon_markers,
            rig.markers.clone(),
            in_prod,
            stats.clone(),
            start,
            stop_rx.clone(),
        ))
    } else if cfg.input.format == "vicon" {
        tokio::spawn(vicon_loop(
            cfg.clone(),
            vicon_markers,
            rig.markers.clone(),
            in_prod,
            stats.clone(),
            start,
            stop_rx.clone(),
        ))
    } else if cfg.input.format == "natnet" {
        tokio::spawn(natnet_loop(
            input,
            cfg.clone(),
            natnet_markers,
            rig.markers.len(),
            in_prod,
            stats.clone(),
            start,
            stop_rx.clone(),
        ))
    } else {
        tokio::spawn(ingest_loop(
            input,
            cfg.clone(),
            rig.markers.clone(),
            in_prod,
            stats.clone(),
            start,
            stop_rx.clone(),
        ))
    };
    let ctl_task = control.map(|c| {
        tokio::spawn(control_loop(
            c,
            emotions.clone(),
            ctl_tx.clone(),
            stats.clone(),
            stop_rx.clone(),
        ))
    });
    let status_task = if opts.status && cfg.log.status_interval_s > 0.0 {
        Some(tokio::spawn(status_loop(
            stats.clone(),
            emotions.clone(),
            cfg.log.status_interval_s,
            stop_rx.clone(),
        )))
    } else {
        None
    };
    eprintln!("expressd: {}", start_line(&cfg, &bound, &emotions));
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
    #[cfg(unix)]
    let mut hup = if opts.signals {
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok()
    } else {
        None
    };
    #[cfg(unix)]
    let mut term = if opts.signals {
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok()
    } else {
        None
    };
    let mut tick = tokio::time::interval(watchdog.unwrap_or(Duration::from_secs(3600)));
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = async { match term.as_mut() { Some(s) => { s.recv().await; } None => std::future::pending::<()>().await } } => break,
            _ = async { match hup.as_mut() { Some(s) => { s.recv().await; } None => std::future::pending::<()>().await } } => {
                reload(&opts.config_path, &mut running, &emotions, &ctl_tx, &targets);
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
        late: stats.late.load(Ordering::Relaxed),
        ignored: stats.ignored_text(),
        restarts: stats.restarts.load(Ordering::Relaxed),
        ring_drops: stats.drop_input_ring.load(Ordering::Relaxed)
            + stats.drop_output_ring.load(Ordering::Relaxed),
    })
}

/// The one line that says where the daemon listens, where it sends, and what it runs.
fn start_line(cfg: &Config, bound: &Bound, emotions: &[String]) -> String {
    let what = |p: &str| {
        if p.is_empty() {
            "built-in".to_string()
        } else {
            p.to_string()
        }
    };
    let input = if cfg.input.format == "vicon" && !cfg.input.server.is_empty() {
        format!("vicon from server {}", cfg.input.server)
    } else {
        format!("{} on {}", cfg.input.format, bound.input)
    };
    let control = bound.control.map_or("no OSC control".to_string(), |c| {
        format!("OSC control on {c}")
    });
    let expression = if emotions.is_empty() {
        "expression off (no model fits the rig)".to_string()
    } else {
        format!(
            "expression {} {:.2} (of {})",
            cfg.expression.emotion,
            cfg.expression.intensity,
            emotions.join(", ")
        )
    };
    format!(
        "listening for {input}, {control}; sending {} at {} Hz to {}; model {}, rig {}, {expression}",
        cfg.output.profile,
        cfg.output.rate_hz,
        if cfg.output.targets.is_empty() {
            "no target".to_string()
        } else {
            cfg.output.targets.join(", ")
        },
        what(&cfg.model.path),
        what(&cfg.rig.path),
    )
}

/// Most datagrams an input reads once the daemon is stopping: those already queued on its
/// socket when the stop came (a sender that never stops cannot hold the daemon up).
const DRAIN: usize = 100_000;

/// The next datagram on an input socket. Once `stop` changes, the datagrams already queued are
/// still read (up to [`DRAIN`] of them, without waiting for more), so a stop loses no frame the
/// machine had received; then `None`. Receive errors (an ICMP error from an earlier send, say)
/// are skipped.
async fn next_datagram(
    sock: &tokio::net::UdpSocket,
    buf: &mut [u8],
    stop: &mut tokio::sync::watch::Receiver<bool>,
    draining: &mut Option<usize>,
) -> Option<(usize, SocketAddr)> {
    loop {
        if let Some(left) = draining {
            while *left > 0 {
                *left -= 1;
                match sock.try_recv_from(buf) {
                    Ok(x) => return Some(x),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return None,
                    Err(_) => {}
                }
            }
            return None;
        }
        tokio::select! {
            r = sock.recv_from(buf) => if let Ok(x) = r { return Some(x) },
            _ = stop.changed() => *draining = Some(DRAIN),
        }
    }
}

fn parse_targets(t: &[String]) -> Result<Vec<SocketAddr>> {
    t.iter()
        .map(|s| {
            s.parse::<SocketAddr>()
                .map_err(|_| Error::Usage(format!("output.targets: {s:?} is not an address:port")))
        })
        .collect()
}

/// SIGHUP: re-read the configuration and apply what can change live (expression, intensity,
/// targets: [`super::config::LIVE_KEYS`]); every other key that changed is named in one line
/// as needing a restart (and is named again on the next reload while it differs). A bad file
/// keeps the running configuration. Every SIGHUP does this, and says so.
fn reload(
    path: &Option<PathBuf>,
    running: &mut Config,
    emotions: &[String],
    ctl: &crossbeam_channel::Sender<Command>,
    targets: &Arc<Mutex<Vec<SocketAddr>>>,
) {
    let Some(path) = path else {
        eprintln!("expressd: SIGHUP: started without a configuration file; nothing to reload");
        return;
    };
    sd_notify("RELOADING=1");
    match Config::load(path) {
        Ok(c) => {
            let mut applied = Vec::new();
            if c.expression.emotion != running.expression.emotion {
                match emotions.iter().position(|e| *e == c.expression.emotion) {
                    Some(i) => {
                        let _ = ctl.try_send(Command::Expression(i));
                        running.expression.emotion = c.expression.emotion.clone();
                        applied.push(format!("expression {}", c.expression.emotion));
                    }
                    None => eprintln!(
                        "expressd: reload: expression.emotion {:?} is not an emotion of the model ({}); keeping {}",
                        c.expression.emotion,
                        emotions.join(", "),
                        running.expression.emotion
                    ),
                }
            }
            if c.expression.intensity != running.expression.intensity {
                let _ = ctl.try_send(Command::Intensity(c.expression.intensity as f32));
                running.expression.intensity = c.expression.intensity;
                applied.push(format!("intensity {:.2}", c.expression.intensity));
            }
            if c.output.targets != running.output.targets {
                match parse_targets(&c.output.targets) {
                    Ok(t) => {
                        if let Ok(mut g) = targets.lock() {
                            *g = t;
                        }
                        running.output.targets = c.output.targets.clone();
                        applied.push(format!("targets {}", c.output.targets.join(", ")));
                    }
                    Err(e) => eprintln!("expressd: reload: {e}; keeping the running targets"),
                }
            }
            let restart: Vec<String> = running
                .changed_keys(&c)
                .into_iter()
                .filter(|k| !super::config::LIVE_KEYS.contains(&k.as_str()))
                .collect();
            eprintln!(
                "expressd: reloaded {}: {}",
                path.display(),
                if applied.is_empty() {
                    "nothing that changes live has changed".to_string()
                } else {
                    applied.join(", ")
                }
            );
            if !restart.is_empty() {
                eprintln!(
                    "expressd: reload: needs a restart: {} (the running values stay until then)",
                    restart.join(", ")
                );
            }
        }
        Err(e) => eprintln!("expressd: reload refused, keeping the running configuration: {e}"),
    }
    sd_notify("READY=1");
}

/// Frame-number order of one input (see [`super::sequence`]), with what it has said.
struct InputOrder {
    seq: super::sequence::Sequence,
    said: [bool; 4],
}

impl InputOrder {
    fn new(cfg: &Config) -> Self {
        InputOrder {
            seq: super::sequence::Sequence::new(cfg.resample.hold_ms * 1e-3),
            said: [false; 4],
        }
    }

    /// True when frame `n` from `origin`, received now, is to be taken. A new sequence (the
    /// sender started again) is counted and named once per cause, and marks the frame; late
    /// and lone far-ahead frames are counted and refused.
    fn take(
        &mut self,
        origin: u64,
        n: u32,
        start: Instant,
        frame: &mut InFrame,
        stats: &Stats,
    ) -> bool {
        use super::sequence::{Restart, Verdict};
        match self.seq.accept(origin, n, start.elapsed().as_secs_f64()) {
            Verdict::Take => {
                frame.restart = false;
                true
            }
            Verdict::Restart(r) => {
                stats.restarts.fetch_add(1, Ordering::Relaxed);
                let k = match r {
                    Restart::Origin => 0,
                    Restart::Back => 1,
                    Restart::Ahead => 2,
                    Restart::Pause => 3,
                };
                if !self.said[k] {
                    self.said[k] = true;
                    eprintln!(
                        "expressd: new input sequence from frame {n}: {} (counted as restarts; said once)",
                        r.name()
                    );
                }
                frame.restart = true;
                true
            }
            Verdict::Late => {
                stats.late.fetch_add(1, Ordering::Relaxed);
                false
            }
            Verdict::FarAhead => {
                stats.far_ahead.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }
}

/// Hands a frame to the synthesis thread: counted in; a full ring drops it and counts it, and
/// never waits.
fn deliver(ring: &mut impl Producer<Item = InFrame>, frame: &InFrame, stats: &Stats) {
    stats.frames_in.fetch_add(1, Ordering::Relaxed);
    // How many of the rig's markers this frame carries, for the status line.
    let m = stats.markers_rig.load(Ordering::Relaxed) as usize;
    let seen = frame.xyz[..3 * m.min(MAX_MARKERS)]
        .chunks_exact(3)
        .filter(|p| p[0].is_finite())
        .count();
    stats.markers_seen.store(seen as u64, Ordering::Relaxed);
    if ring.try_push(*frame).is_err() {
        stats.drop_input_ring.fetch_add(1, Ordering::Relaxed);
    }
}

async fn ingest_loop(
    sock: tokio::net::UdpSocket,
    cfg: Config,
    rig_labels: Vec<String>,
    mut ring: impl Producer<Item = InFrame>,
    stats: Arc<Stats>,
    start: Instant,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 65_536];
    let mut xyz = vec![0f32; MAX_MARKERS * 3];
    let mut frame = Box::new(InFrame::empty());
    let mut map: Option<(u32, Vec<Option<usize>>)> = None;
    // Checked at start (serve refuses a labels file it cannot read).
    if let Ok(Some(labels)) = labels_file(&cfg) {
        map = Some((
            mkf1::marker_set_id(&labels),
            labels
                .iter()
                .map(|l| rig_labels.iter().position(|r| r == l))
                .collect(),
        ));
    }
    let mut stream: Option<u32> = (cfg.input.stream_id >= 0).then_some(cfg.input.stream_id as u32);
    let mut order = InputOrder::new(&cfg);
    let mut said = [false; 12];
    let mut once = |k: usize, msg: &str| {
        if !said[k] {
            said[k] = true;
            eprintln!("expressd: {msg} (counted from now on; said once)");
        }
    };
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        if !allowed(&cfg.input.allow, src) {
            stats.not_allowed.fetch_add(1, Ordering::Relaxed);
            once(
                8,
                &format!("ignoring datagrams from {src}, which input.allow does not list"),
            );
            continue;
        }
        let d = &buf[..n];
        if d.starts_with(mkf1::MAGIC_DESC) {
            match mkf1::decode_description(d) {
                Ok(desc) => {
                    if stream.is_some_and(|s| s != desc.stream_id) {
                        continue;
                    }
                    let m: Vec<Option<usize>> = desc
                        .labels
                        .iter()
                        .map(|l| rig_labels.iter().position(|r| r == l))
                        .collect();
                    let known = m.iter().filter(|x| x.is_some()).count();
                    if known < rig_labels.len() {
                        once(
                            9,
                            &format!(
                                "the stream names {} markers, {known} of them the rig's {}",
                                desc.labels.len(),
                                rig_labels.len()
                            ),
                        );
                    }
                    if map.as_ref().is_none_or(|(id, _)| *id != desc.marker_set_id) {
                        map = Some((desc.marker_set_id, m));
                    }
                }
                Err(r) => {
                    stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
                    once(
                        r as usize,
                        &format!("malformed MKD1 from {src} ({})", r.name()),
                    );
                }
            }
            continue;
        }
        let h = match mkf1::decode_frame(d, &mut xyz) {
            Ok(h) => h,
            Err(r) => {
                stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
                once(
                    r as usize,
                    &format!("malformed datagram from {src} ({})", r.name()),
                );
                continue;
            }
        };
        match stream {
            None => stream = Some(h.stream_id),
            Some(s) if s != h.stream_id => {
                stats.other_stream.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            _ => {}
        }
        let Some((set, idx)) = map.as_ref().filter(|(id, _)| *id == h.marker_set_id) else {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            once(
                10,
                "marker frames arrive before their labels (waiting for MKD1 or input.labels)",
            );
            continue;
        };
        let _ = set;
        if h.marker_count != idx.len() {
            let r = Reject::Count;
            stats.bad[r as usize].fetch_add(1, Ordering::Relaxed);
            once(
                11,
                &format!(
                    "malformed datagram from {src}: {} markers under a marker set of {} labels",
                    h.marker_count,
                    idx.len()
                ),
            );
            continue;
        }
        if !order.take(
            super::sequence::origin_of(src),
            h.frame_number,
            start,
            &mut frame,
            &stats,
        ) {
            continue;
        }
        frame.xyz[..rig_labels.len() * 3].fill(f32::NAN);
        for (k, r) in idx.iter().enumerate().take(h.marker_count) {
            if let Some(r) = r {
                frame.xyz[3 * r..3 * r + 3].copy_from_slice(&xyz[3 * k..3 * k + 3]);
            }
        }
        frame.recv_s = start.elapsed().as_secs_f64();
        frame.capture_us = h.capture_time_us;
        frame.frame_number = h.frame_number;
        deliver(&mut ring, &frame, &stats);
    }
}

/// The NatNet marker table: (model id, marker id) -> rig marker index.
fn natnet_map(
    cfg: &Config,
    rig: &[String],
) -> Result<std::collections::HashMap<(u16, u16), usize>> {
    let mut map = std::collections::HashMap::new();
    if cfg.input.natnet_map.is_empty() {
        for k in 0..rig.len() {
            map.insert((1u16, k as u16 + 1), k);
        }
        return Ok(map);
    }
    let path = PathBuf::from(&cfg.input.natnet_map);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::read(&path, e))?;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(|x| x.trim()).collect();
        let bad = || {
            Error::input(
                &path,
                format!("line {}", i + 1),
                format!("expected model_id,marker_id,label; found {line:?}"),
            )
        };
        if f.len() != 3 {
            return Err(bad());
        }
        let (m, k) = (
            f[0].parse::<u16>().map_err(|_| bad())?,
            f[1].parse::<u16>().map_err(|_| bad())?,
        );
        let r = rig.iter().position(|l| l == f[2]).ok_or_else(|| {
            Error::input(
                &path,
                format!("line {}", i + 1),
                format!("{:?} is not a rig marker", f[2]),
            )
        })?;
        map.insert((m, k), r);
    }
    Ok(map)
}

#[allow(clippy::too_many_arguments)]
async fn natnet_loop(
    sock: tokio::net::UdpSocket,
    cfg: Config,
    map: std::collections::HashMap<(u16, u16), usize>,
    markers: usize,
    mut ring: impl Producer<Item = InFrame>,
    stats: Arc<Stats>,
    start: Instant,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    use super::natnet;
    let mut version =
        super::config::parse_version(&cfg.input.natnet_version).unwrap_or(natnet::Version(3, 0));
    let y_up = cfg.input.up_axis == "y";
    let mut buf = vec![0u8; 65_536];
    let mut frame = Box::new(InFrame::empty());
    let mut order = InputOrder::new(&cfg);
    let (mut said_bad, mut said_unknown) = (false, false);
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        if !allowed(&cfg.input.allow, src) {
            stats.not_allowed.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let d = &buf[..n];
        let id = if d.len() >= 2 {
            u16::from_le_bytes([d[0], d[1]])
        } else {
            u16::MAX
        };
        if id == natnet::NAT_SERVERINFO {
            if let Ok(info) = natnet::decode_server_info(d) {
                version = info.version();
                eprintln!(
                    "expressd: NatNet server {} speaks NatNet {}.{}",
                    info.app, version.0, version.1
                );
            }
            continue;
        }
        if id != natnet::NAT_FRAMEOFDATA {
            continue;
        }
        let f = match natnet::decode_frame(d, version) {
            Ok(f) => f,
            Err(e) => {
                stats.bad[Reject::Length as usize].fetch_add(1, Ordering::Relaxed);
                if !said_bad {
                    said_bad = true;
                    eprintln!("expressd: malformed NatNet frame from {src}: {e} (counted from now on; said once)");
                }
                continue;
            }
        };
        if !order.take(
            super::sequence::origin_of(src),
            f.frame as u32,
            start,
            &mut frame,
            &stats,
        ) {
            continue;
        }
        frame.xyz[..markers * 3].fill(f32::NAN);
        for m in &f.labeled_markers {
            match map.get(&(m.model_id, m.marker_id)) {
                Some(&r) if !m.occluded() => {
                    let p = m.pos.map(|v| v * 1000.0);
                    let q = if y_up { [p[0], -p[2], p[1]] } else { p };
                    frame.xyz[3 * r..3 * r + 3].copy_from_slice(&q);
                }
                Some(_) => {}
                None => {
                    stats.unlabelled.fetch_add(1, Ordering::Relaxed);
                    if !said_unknown {
                        said_unknown = true;
                        eprintln!(
                            "expressd: NatNet marker {}/{} is not in input.natnet_map; ignored (counted; said once)",
                            m.model_id, m.marker_id
                        );
                    }
                }
            }
        }
        frame.recv_s = start.elapsed().as_secs_f64();
        // 0 means "unknown" to the pipeline: a stream whose clock starts at 0 starts at 1 us.
        frame.capture_us = ((f.timestamp.max(0.0) * 1e6) as u64).max(1);
        frame.frame_number = f.frame as u32;
        deliver(&mut ring, &frame, &stats);
    }
}

/// The Vicon marker table: (subject, marker) -> rig index; `None` subject = any.
type ViconMap = Vec<(Option<String>, String, usize)>;

fn vicon_map(cfg: &Config, rig: &[String]) -> Result<ViconMap> {
    if cfg.input.vicon_map.is_empty() {
        return Ok(rig
            .iter()
            .enumerate()
            .map(|(i, l)| (None, l.clone(), i))
            .collect());
    }
    let path = PathBuf::from(&cfg.input.vicon_map);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::read(&path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(|x| x.trim()).collect();
        if f.len() != 3 {
            return Err(Error::input(
                &path,
                format!("line {}", i + 1),
                format!("expected subject,marker,label; found {line:?}"),
            ));
        }
        let r = rig.iter().position(|l| l == f[2]).ok_or_else(|| {
            Error::input(
                &path,
                format!("line {}", i + 1),
                format!("{:?} is not a rig marker", f[2]),
            )
        })?;
        out.push((Some(f[0].to_string()), f[1].to_string(), r));
    }
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
async fn vicon_loop(
    cfg: Config,
    map: ViconMap,
    rig: Vec<String>,
    mut ring: impl Producer<Item = InFrame>,
    stats: Arc<Stats>,
    start: Instant,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    use super::vicon::{self, ViconError};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = cfg.input.server.clone();
    let mut backoff = Duration::from_millis(250);
    let mut said = [false; 8];
    let mut once = |k: usize, msg: String| {
        if !said[k] {
            said[k] = true;
            eprintln!("expressd: {msg} (said once)");
        }
    };
    let mut frame = Box::new(InFrame::empty());
    let mut order = InputOrder::new(&cfg);
    let mut said_unmatched = false;
    let mut session = 0u64;
    'connect: loop {
        if *stop.borrow() {
            return;
        }
        let conn = tokio::time::timeout(
            Duration::from_secs(2),
            tokio::net::TcpStream::connect(&server),
        )
        .await;
        let mut sock = match conn {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => {
                once(
                    0,
                    format!("Vicon server {server}: {e}; retrying with backoff"),
                );
                tokio::select! { _ = tokio::time::sleep(backoff) => {}, _ = stop.changed() => return }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
            Err(_) => {
                once(
                    0,
                    format!("Vicon server {server}: no answer in 2 s; retrying with backoff"),
                );
                continue;
            }
        };
        let _ = sock.set_nodelay(true);
        // Each connection is a new origin: a restarted server numbers its frames anew.
        session += 1;
        let mut dec = vicon::Decoder::new();
        let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
        let mut tmp = vec![0u8; 1 << 16];
        let mut requested = false;
        loop {
            let n = tokio::select! {
                r = tokio::time::timeout(Duration::from_secs(3), sock.read(&mut tmp)) => match r {
                    Ok(Ok(0)) | Ok(Err(_)) => {
                        once(1, format!("Vicon server {server} went away; reconnecting"));
                        continue 'connect;
                    }
                    Ok(Ok(n)) => n,
                    Err(_) => {
                        once(2, format!("Vicon server {server} sends nothing (is it a DataStream server, and streaming?)"));
                        continue 'connect;
                    }
                },
                _ = stop.changed() => return,
            };
            buf.extend_from_slice(&tmp[..n]);
            loop {
                let len = match vicon::packet_len(&buf) {
                    Ok(Some(l)) => l,
                    Ok(None) => break,
                    Err(e @ ViconError::Magic(_)) => {
                        once(3, format!("{server}: {e}"));
                        tokio::select! { _ = tokio::time::sleep(Duration::from_secs(5)) => {}, _ = stop.changed() => return }
                        continue 'connect;
                    }
                    Err(e) => {
                        stats.bad[Reject::Length as usize].fetch_add(1, Ordering::Relaxed);
                        once(4, format!("{server}: {e}; reconnecting"));
                        continue 'connect;
                    }
                };
                let p: Vec<u8> = buf.drain(..len).collect();
                let got = dec.feed(&p);
                if !requested {
                    if let Some(offered) = dec.offered.clone() {
                        let missing: Vec<u32> = vicon::REQUIRED
                            .iter()
                            .copied()
                            .filter(|t| !offered.contains(t))
                            .collect();
                        if !missing.is_empty() {
                            once(5, format!("Vicon server {server} does not offer object types {missing:?}, which expressd needs"));
                        }
                        let wants: std::collections::BTreeSet<u32> = vicon::REQUEST_SET
                            .iter()
                            .copied()
                            .filter(|t| offered.contains(t))
                            .collect();
                        if sock
                            .write_all(&vicon::client_request(&wants))
                            .await
                            .is_err()
                        {
                            continue 'connect;
                        }
                        requested = true;
                        backoff = Duration::from_millis(250);
                    }
                }
                let f = match got {
                    Ok(Some(f)) => f,
                    Ok(None) => continue,
                    Err(_) => {
                        stats.bad[Reject::Length as usize].fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                };
                if !dec.has_subjects() {
                    once(6, "Vicon: waiting for subject table".to_string());
                    continue;
                }
                if !order.take(session, f.frame_id, start, &mut frame, &stats) {
                    continue;
                }
                if vicon_frame(&f, &map, rig.len(), start, &mut frame) == 0 {
                    say_unmatched(&f, &rig, &mut said_unmatched);
                }
                deliver(&mut ring, &frame, &stats);
            }
        }
    }
}

/// A decoded Vicon frame as an input frame in rig order.
fn vicon_frame(
    f: &super::vicon::Frame,
    map: &ViconMap,
    markers: usize,
    start: Instant,
    frame: &mut InFrame,
) -> usize {
    frame.xyz[..markers * 3].fill(f32::NAN);
    let mut matched = 0;
    for s in &f.subjects {
        for (name, pos) in &s.markers {
            if let Some(&(_, _, r)) = map
                .iter()
                .find(|(sub, m, _)| m == name && sub.as_ref().is_none_or(|x| *x == s.name))
            {
                matched += 1;
                let Some(p) = pos else { continue };
                let q = if f.y_up { [p[0], -p[2], p[1]] } else { *p };
                for a in 0..3 {
                    frame.xyz[3 * r + a] = q[a] as f32;
                }
            }
        }
    }
    let rate = f.rate_hz.unwrap_or(120.0);
    frame.recv_s = start.elapsed().as_secs_f64();
    // 0 means "unknown" to the pipeline (its frames would be timed by arrival), and frame 0's
    // time is 0: the stream's clock starts at 1 us instead, so every frame is on one clock.
    frame.capture_us = ((f.frame_id as f64 * 1e6 / rate) as u64).max(1);
    frame.frame_number = f.frame_id;
    matched
}

/// Says once that a Vicon stream's markers match none of the rig's, naming some of each.
fn say_unmatched(f: &super::vicon::Frame, rig: &[String], said: &mut bool) {
    if *said || f.subjects.iter().all(|s| s.markers.is_empty()) {
        return;
    }
    *said = true;
    let few = |v: Vec<String>| {
        let n = v.len();
        let mut t: Vec<String> = v.into_iter().take(6).collect();
        if n > 6 {
            t.push(format!("... ({n} in all)"));
        }
        t.join(", ")
    };
    let theirs: Vec<String> = f
        .subjects
        .iter()
        .flat_map(|s| {
            s.markers
                .iter()
                .map(move |(m, _)| format!("{}:{m}", s.name))
        })
        .collect();
    eprintln!(
        "expressd: Vicon: none of the streamed markers is a rig marker, so no weight moves: the stream has {}; the rig expects {}; map them with input.vicon_map (lines subject,marker,rig_label) (said once; the status line shows the rig markers seen)",
        few(theirs),
        few(rig.to_vec())
    );
}

/// The passive form: DataStream packets as UDP datagrams (the server's multicast re-send, or
/// unicast), one complete packet per datagram, decoded by the same decoder.
#[allow(clippy::too_many_arguments)]
async fn vicon_udp_loop(
    sock: tokio::net::UdpSocket,
    cfg: Config,
    map: ViconMap,
    rig: Vec<String>,
    mut ring: impl Producer<Item = InFrame>,
    stats: Arc<Stats>,
    start: Instant,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let markers = rig.len();
    let mut said_unmatched = false;
    let mut buf = vec![0u8; 65_536];
    let mut dec = super::vicon::Decoder::new();
    let mut frame = Box::new(InFrame::empty());
    let mut order = InputOrder::new(&cfg);
    let (mut said_wait, mut said_bad) = (false, false);
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        if !allowed(&cfg.input.allow, src) {
            stats.not_allowed.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let f = match dec.feed(&buf[..n]) {
            Ok(Some(f)) => f,
            Ok(None) => continue,
            Err(e) => {
                stats.bad[Reject::Length as usize].fetch_add(1, Ordering::Relaxed);
                if !said_bad {
                    said_bad = true;
                    eprintln!(
                        "expressd: Vicon datagram from {src}: {e} (counted from now on; said once)"
                    );
                }
                continue;
            }
        };
        if !dec.has_subjects() {
            stats.unlabelled.fetch_add(1, Ordering::Relaxed);
            if !said_wait {
                said_wait = true;
                eprintln!("expressd: Vicon: waiting for subject table (frames count from the first SubjectInfo)");
            }
            continue;
        }
        if !order.take(
            super::sequence::origin_of(src),
            f.frame_id,
            start,
            &mut frame,
            &stats,
        ) {
            continue;
        }
        if vicon_frame(&f, &map, markers, start, &mut frame) == 0 {
            say_unmatched(&f, &rig, &mut said_unmatched);
        }
        deliver(&mut ring, &frame, &stats);
    }
}

async fn control_loop(
    sock: tokio::net::UdpSocket,
    emotions: Vec<String>,
    tx: crossbeam_channel::Sender<Command>,
    stats: Arc<Stats>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 4096];
    // What was already named in the log: each unknown address or emotion once (a few dozen at
    // most, so a flood of new names cannot grow this without bound).
    let mut said: Vec<String> = Vec::new();
    let mut once = |key: String, msg: String| {
        if !said.contains(&key) && said.len() < 64 {
            said.push(key);
            eprintln!("expressd: control: {msg} (counted; said once)");
        }
    };
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        match parse_control(&buf[..n]) {
            Ok(list) => {
                for c in list {
                    let name = match &c {
                        Control::Expression(e) | Control::Mix(e, _) => Some(e.clone()),
                        _ => None,
                    };
                    let cmd = match c {
                        Control::Intensity(v) => Some(Command::Intensity(v)),
                        Control::Expression(e) => emotions
                            .iter()
                            .position(|x| *x == e)
                            .map(Command::Expression),
                        Control::Mix(e, v) => emotions
                            .iter()
                            .position(|x| *x == e)
                            .map(|i| Command::Mix(i, v)),
                        Control::Calibrate => Some(Command::Calibrate),
                    };
                    match cmd {
                        Some(c) => {
                            let _ = tx.try_send(c);
                            stats.control_ok.fetch_add(1, Ordering::Relaxed);
                        }
                        None => {
                            stats.control_bad.fetch_add(1, Ordering::Relaxed);
                            let e = name.unwrap_or_default();
                            once(
                                format!("emotion {e}"),
                                format!(
                                    "{src} names emotion {e:?}, which the model does not have (it has {}); ignored",
                                    if emotions.is_empty() { "none: expression is off".to_string() } else { emotions.join(", ") }
                                ),
                            );
                        }
                    }
                }
            }
            Err(e) => {
                stats.control_bad.fetch_add(1, Ordering::Relaxed);
                once(e.clone(), format!("{e} from {src}; ignored"));
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn send_loop(
    mut ring: impl Consumer<Item = OutFrame>,
    mut enc: Encoder,
    step: u64,
    tick: Duration,
    delay: f64,
    targets: Arc<Mutex<Vec<SocketAddr>>>,
    stats: Arc<Stats>,
    start: Instant,
    stop: Arc<AtomicBool>,
) {
    // One socket per target: a target that is down answers with ICMP errors, which Linux
    // reports on the sending socket's next send; separate sockets keep that from the others.
    let mut socks: Vec<(SocketAddr, std::net::UdpSocket)> = Vec::new();
    let mut acc = [0f32; pipeline::MAX_SHAPES];
    let mut count = 0u64;
    let mut last_names = Instant::now() - Duration::from_secs(2);
    let mut said_down = false;
    let mut dests: Vec<SocketAddr> = Vec::new();
    let mut last_tick = None;
    loop {
        let mut any = false;
        while let Some(f) = ring.try_pop() {
            any = true;
            last_tick = Some(f.tick);
            stats.emotion.store(f.emotion, Ordering::Relaxed);
            stats
                .intensity
                .store(f.intensity.to_bits(), Ordering::Relaxed);
            // Lower output rates average the frames in between (a causal low-pass), then decimate.
            for k in 0..f.n {
                acc[k] += f.weights[k];
            }
            count += 1;
            if f.tick % step != step - 1 {
                continue;
            }
            let n = f.n;
            for v in acc[..n].iter_mut() {
                *v /= count as f32;
            }
            let info = FrameInfo {
                weights: &acc[..n],
                time_s: f.t_s as f32,
                head: if f.state == State::Neutral {
                    None
                } else {
                    f.head
                },
                stream_id: 0,
                frame_number: f.tick as u32,
                capture_time_us: f.capture_us,
            };
            if let Ok(g) = targets.lock() {
                if *g != dests {
                    dests.clear();
                    dests.extend_from_slice(&g);
                    socks = dests
                        .iter()
                        .filter_map(|t| {
                            let s = std::net::UdpSocket::bind(if t.is_ipv4() {
                                "0.0.0.0:0"
                            } else {
                                "[::]:0"
                            })
                            .ok()?;
                            s.set_nonblocking(true).ok()?;
                            Some((*t, s))
                        })
                        .collect();
                }
            }
            let dgrams = enc.encode(&info);
            for (t, sock) in &socks {
                for d in dgrams {
                    if sock.send_to(d, t).is_err() {
                        stats.send_errors.fetch_add(1, Ordering::Relaxed);
                        if !said_down {
                            said_down = true;
                            eprintln!("expressd: OSC target {t} refuses datagrams (counted; output goes on)");
                        }
                    }
                }
            }
            if !enc.names().is_empty()
                && last_names.elapsed() >= Duration::from_secs(1)
                && !enc_is_vmc(&enc)
            {
                let nd = enc.names_datagram();
                for (t, sock) in &socks {
                    let _ = sock.send_to(&nd, t);
                }
                last_names = Instant::now();
            }
            if f.recv_s.is_finite() {
                // Receive-to-send time beyond the configured resampling delay.
                let lat = start.elapsed().as_secs_f64() - f.recv_s - delay;
                stats.latency.record((lat.max(0.0) * 1e9) as u64);
            }
            stats.frames_out.fetch_add(1, Ordering::Relaxed);
            if start.elapsed().as_secs_f64() - f.t_s > super::stats::SENT_LATE.as_secs_f64() {
                stats.sent_late.fetch_add(1, Ordering::Relaxed);
            }
            acc[..n].fill(0.0);
            count = 0;
        }
        if stop.load(Ordering::Relaxed) && !any {
            break;
        }
        // The synthesis thread writes a frame per tick on the grid `start + k * tick`. Wake for
        // the next frame that will be sent (the ones decimated away are read with it)
        // `SEND_MARGIN` after its deadline, then look again every `SEND_POLL` until it is there.
        let due = match last_tick {
            Some(last) => start + tick.mul_f64(next_sent(last, step) as f64) + SEND_MARGIN,
            None => Instant::now() + SEND_POLL,
        };
        if due > Instant::now() {
            super::realtime::sleep_until(due);
        } else {
            std::thread::sleep(SEND_POLL);
        }
    }
}

/// The first tick after `last` whose frame is sent when every `step`th is (`step - 1`,
/// `2 step - 1`, ...).
fn next_sent(last: u64, step: u64) -> u64 {
    let k = last + 1;
    k + (step - 1 - k % step) % step
}

/// How long after a tick's deadline the sender wakes for its frame: more than the tick takes
/// (p99 of the tick's cost is under 0.2 ms on the machines in BENCHMARKS.md).
const SEND_MARGIN: Duration = Duration::from_micros(300);
/// How often the sender looks again for a frame that is not there yet (or before the first).
const SEND_POLL: Duration = Duration::from_micros(200);

fn enc_is_vmc(e: &Encoder) -> bool {
    e.names().is_empty() || e.is_vmc()
}

async fn status_loop(
    stats: Arc<Stats>,
    emotions: Vec<String>,
    every: f64,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let period = Duration::from_secs_f64(every);
    let (mut fin, mut fout) = (0u64, 0u64);
    let (mut lat0, mut syn0) = (stats.latency.snapshot(), stats.synth.snapshot());
    loop {
        tokio::select! {
            _ = tokio::time::sleep(period) => {}
            _ = stop.changed() => break,
        }
        let (a, b) = (
            stats.frames_in.load(Ordering::Relaxed),
            stats.frames_out.load(Ordering::Relaxed),
        );
        let (lat, syn) = (stats.latency.snapshot(), stats.synth.snapshot());
        let dl: [u64; super::stats::BINS] = std::array::from_fn(|i| lat[i] - lat0[i]);
        let ds: [u64; super::stats::BINS] = std::array::from_fn(|i| syn[i] - syn0[i]);
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.2}", x / 1e6));
        let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.0}", x / 1e3));
        let (e, v) = stats.expression();
        let mut expression = match emotions.get(e) {
            Some(name) => format!("{name} {v:.2}"),
            None => "off".to_string(),
        };
        // The other emotions mixed in (`/expressd/mix`, named faders).
        for (k, name) in emotions.iter().enumerate().take(super::stats::MIX) {
            let m = f32::from_bits(stats.mix[k].load(Ordering::Relaxed));
            if k != e && m > 0.0 {
                expression += &format!(" + {name} {m:.2}");
            }
        }
        eprintln!(
            "expressd: in {:.0}/s out {:.0}/s | drops in-ring {} out-ring {} late {} bad {} | rig markers seen {} | {} | restarts {} | latency beyond delay p50 {} p99 {} ms | synth p99 {} us | send errors {} | ticks skipped {} | expression {}",
            (a - fin) as f64 / every,
            (b - fout) as f64 / every,
            stats.drop_input_ring.load(Ordering::Relaxed),
            stats.drop_output_ring.load(Ordering::Relaxed),
            stats.late.load(Ordering::Relaxed),
            stats.bad_total(),
            if a > fin {
                format!(
                    "{}/{}",
                    stats.markers_seen.load(Ordering::Relaxed),
                    stats.markers_rig.load(Ordering::Relaxed)
                )
            } else {
                "- (no input)".to_string()
            },
            stats.ignored_text(),
            stats.restarts.load(Ordering::Relaxed),
            ms(percentile(&dl, 0.5)),
            ms(percentile(&dl, 0.99)),
            us(percentile(&ds, 0.99)),
            stats.send_errors.load(Ordering::Relaxed),
            stats.overruns.load(Ordering::Relaxed),
            expression,
        );
        fin = a;
        fout = b;
        lat0 = lat;
        syn0 = syn;
    }
}

/// Reject causes in counter order, for reports.
pub const REJECT_NAMES: [Reject; 9] = [
    Reject::Magic,
    Reject::Short,
    Reject::Version,
    Reject::Length,
    Reject::TooMany,
    Reject::Units,
    Reject::NotFinite,
    Reject::Labels,
    Reject::Count,
];

#[cfg(test)]
mod tests {
    use super::{next_datagram, next_sent};
    use std::time::Duration;

    #[test]
    fn a_stopping_input_reads_what_is_already_queued_and_then_ends() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let sock = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            let to = sock.local_addr().unwrap();
            let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let (stop_tx, mut stop) = tokio::sync::watch::channel(false);
            let mut buf = vec![0u8; 64];
            let mut draining = None;
            // Running: a datagram is read as it comes.
            tx.send_to(&[7], to).unwrap();
            let (n, _) = next_datagram(&sock, &mut buf, &mut stop, &mut draining)
                .await
                .unwrap();
            assert_eq!((n, buf[0]), (1, 7));
            // 50 arrive, then the stop: all 50 are still read, in order, and then it ends.
            for k in 0..50u8 {
                tx.send_to(&[k, k], to).unwrap();
            }
            stop_tx.send(true).unwrap();
            for k in 0..50u8 {
                let got = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await;
                assert_eq!(got.map(|(n, _)| (n, buf[0])), Some((2, k)), "datagram {k}");
            }
            // Nothing more queued: it ends at once rather than waiting for more.
            let end = tokio::time::timeout(
                Duration::from_secs(2),
                next_datagram(&sock, &mut buf, &mut stop, &mut draining),
            )
            .await
            .expect("ends without waiting");
            assert!(end.is_none());
            // Later datagrams are not read: the drain was of what had arrived.
            tx.send_to(&[99], to).unwrap();
            std::thread::sleep(Duration::from_millis(20));
            assert!(next_datagram(&sock, &mut buf, &mut stop, &mut draining)
                .await
                .is_none());
        });
    }

    #[test]
    fn the_sender_wakes_for_the_next_frame_it_sends() {
        // Every frame at 120 Hz out.
        assert_eq!(next_sent(0, 1), 1);
        assert_eq!(next_sent(41, 1), 42);
        // 60 Hz: ticks 1, 3, 5, ... are sent; the ones between are read with them.
        assert_eq!(next_sent(0, 2), 1);
        assert_eq!(next_sent(1, 2), 3);
        assert_eq!(next_sent(2, 2), 3);
        // 30 Hz: ticks 3, 7, 11, ...
        assert_eq!(next_sent(3, 4), 7);
        assert_eq!(next_sent(4, 4), 7);
        assert_eq!(next_sent(6, 4), 7);
        assert_eq!(next_sent(7, 4), 11);
        for step in 1..=4u64 {
            for last in 0..40u64 {
                let k = next_sent(last, step);
                assert!(k > last && k - last <= step && k % step == step - 1);
            }
        }
    }
}
