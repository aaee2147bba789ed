//! `expressd serve`: the live daemon, put together. I/O on tokio tasks (marker input in
//! [`super::ingest`], OSC control and reloads in [`super::control`], the status line in
//! [`super::status`], systemd notifications); synthesis on its own thread
//! ([`super::pipeline`]); OSC output on a sender thread that never blocks on a target
//! ([`super::sender`]). Like mini-redis, the caller hands in the shutdown as a future and the
//! reloads as a channel (`main` makes them from SIGTERM and SIGHUP), so tests start the real
//! daemon on `127.0.0.1:0`, reload and stop it at will.

use super::actors::{self, ActorView, Assets, Preset, Roster, StateWriter};
use super::config::Config;
use super::control::{Controls, Stage};
use super::ingest::{self, Ingest, Maps};
use super::pipeline::{self, Actor, Change, Command, InFrame, OutFrame, MAX_ACTORS};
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
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Frames an input ring holds at least (about 4 s at 240 Hz; 3 MB): room for a stream
/// replayed at 100x while the synthesis thread is preempted for a few ticks; with many actors,
/// 16 frames per actor of the thread.
const INPUT_RING: usize = 1024;
/// Frames an output ring holds at least (16 per actor of the thread with many actors).
const OUTPUT_RING: usize = 256;

/// Where the daemon listens, once it does.
#[derive(Debug, Clone)]
pub struct Bound {
    /// Marker input.
    pub input: SocketAddr,
    /// OSC control, if enabled.
    pub control: Option<SocketAddr>,
    /// The monitor's address, when it is on and its address was free.
    pub monitor: Option<SocketAddr>,
    /// The daemon's counters (what the status line and the monitor read).
    pub stats: Arc<super::stats::Stats>,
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
    /// Frames that came too late to be used.
    pub late: u64,
    /// Frames that came out of order (and were used in their place when in time).
    pub reordered: u64,
    /// Frames that came twice.
    pub duplicates: u64,
    /// Output ticks sent from the newest frame held (the next had not come in time).
    pub held: u64,
    /// Steps of a sender's capture clock, followed.
    pub clock_steps: u64,
    /// Connections to a silent Vicon server closed and made again.
    pub reconnects: u64,
    /// Capture-to-send age, p50 and p99, milliseconds (NaN when the input's capture clock
    /// cannot be compared with ours).
    pub capture_ms: (f64, f64),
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
    /// Each actor's figures, in slot order.
    pub actors: Vec<ActorSummary>,
    /// `[record] weights`: frames written, dropped (the recorder's ring full) and write
    /// errors; none when not recording.
    pub recorded: Option<(u64, u64, u64)>,
}

/// Actors made for the synthesis threads, and their views.
type Made = (Vec<Box<Actor>>, Vec<Arc<ActorView>>);

/// Makes every actor of the configuration (slots 0, 1, ...); the first problem, naming the
/// actor or the file.
fn make_actors(cfg: &Config, assets: &mut Assets, preset: Option<&Preset>) -> Result<Made> {
    let mut actors = Vec::new();
    let mut views = Vec::new();
    for (slot, a) in cfg.actors().iter().enumerate() {
        let (actor, view) = actors::make(cfg, a, slot, assets, preset)?;
        actors.push(actor);
        views.push(view);
    }
    Ok((actors, views))
}

/// What `serve --check` does: validates the configuration and opens and checks every file it
/// names (each actor's model and rig, labels, rename tables, NatNet and Vicon marker maps), as
/// `serve` would at start. The first problem, naming the file and the line.
pub fn check(cfg: &Config) -> Result<Vec<String>> {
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
    let mut quiet = cfg.clone();
    quiet.state.keep = false;
    let (_, views) = make_actors(&quiet, &mut Assets::default(), None)?;
    let rigs: Vec<&[String]> = views.iter().map(|v| v.markers.as_slice()).collect();
    Maps::load(cfg, &rigs)?;
    if cfg.midi.device.is_some() || cfg.midi.map.is_some() {
        midi_map(cfg, &views)?;
    }
    let input = match (cfg.input.format, &cfg.input.server) {
        (super::config::InputFormat::Vicon, Some(server)) => format!("vicon from server {server}"),
        (format, _) => format!("{format} on {}", cfg.input.bind),
    };
    Ok(std::iter::once(format!("input: {input}"))
        .chain(views.iter().map(|v| {
            let what = |p: &Option<std::path::PathBuf>| {
                p.as_ref()
                    .map_or("built-in".to_string(), |p| p.display().to_string())
            };
            let port = v
                .cfg
                .bind
                .map_or(String::new(), |b| format!("input on {b}, "));
            format!(
                "actor {}: {port}model {}, rig {}: {}",
                v.name(),
                what(&v.cfg.model),
                what(&v.cfg.rig),
                v.space
            )
        }))
        .collect())
}

/// The MIDI mapping (`[midi] map`, else control change 7 is the intensity), checked against
/// the stage's actors and emotions.
fn midi_map(cfg: &Config, roster: &[Arc<ActorView>]) -> Result<Vec<super::midi::Mapping>> {
    let map = match &cfg.midi.map {
        None => super::midi::default_map(),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::read(p, e))?;
            super::midi::parse_map(&text).map_err(|e| e.in_file(p))?
        }
    };
    super::midi::check_map(&map, roster).map_err(|e| match &cfg.midi.map {
        Some(p) => Error::input(p, "", e),
        None => Error::Usage(format!("midi: {e}")),
    })?;
    Ok(map)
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

/// What one actor did, when the daemon stops.
#[derive(Debug, Clone, Default)]
pub struct ActorSummary {
    /// The actor's name.
    pub name: String,
    /// Good frames in for it.
    pub frames_in: u64,
    /// Frames sent for it.
    pub frames_out: u64,
    /// Its frames that came too late to be used.
    pub late: u64,
    /// Its output ticks sent from the newest frame held.
    pub held: u64,
    /// Its resampling delay at the end, milliseconds.
    pub delay_ms: f64,
    /// Its frames dropped at the input ring.
    pub drops: u64,
    /// Its latency beyond the delay, p50 and p99, milliseconds.
    pub latency_ms: (f64, f64),
    /// Its expression at the end ("happy 0.50").
    pub expression: String,
}

/// A per-thread name: `base` alone with one thread, else `base` and the thread's number.
fn thread_name(base: &str, t: usize, threads: usize) -> String {
    if threads == 1 {
        base.to_string()
    } else {
        format!("{base}{t}")
    }
}

/// Runs the daemon until `shutdown` completes.
pub async fn serve(
    cfg: Config,
    shutdown: impl Future<Output = ()>,
    mut opts: ServeOptions,
) -> Result<Summary> {
    cfg.validate()
        .map_err(|(k, w)| Error::Usage(format!("{k}: {w}")))?;
    let preset = opts.assets.take().map(|(model, rig)| Preset { model, rig });
    let mut assets = Assets::default();
    let (actors, views) = make_actors(&cfg, &mut assets, preset.as_ref())?;
    // Every file the configuration names is read now, whichever input uses it: a bad one is
    // refused at start, as `serve --check` refuses it.
    let rigs: Vec<&[String]> = views.iter().map(|v| v.markers.as_slice()).collect();
    let maps = Maps::load(&cfg, &rigs)?;
    let n_actors = views.len();
    let threads = cfg.realtime.threads.max(1);
    let (roster_tx, roster_rx) = tokio::sync::watch::channel::<Roster>(Arc::new(views));

    let stats = Arc::new(Stats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    // Room for every actor's frames of several ticks (and for actors a reload adds).
    let room = (n_actors.div_ceil(threads) * 2).max(8);
    let mut in_prods = Vec::new();
    let mut out_conss = Vec::new();
    let mut commands = Vec::new();
    let mut changes = Vec::new();
    let (retired_tx, retired_rx) = crossbeam_channel::bounded::<Box<Actor>>(MAX_ACTORS);
    let mut workers = Vec::new();
    // Each thread's lead before its deadlines, for its sender.
    let mut leads = Vec::new();
    let mut per_thread: Vec<Vec<Box<Actor>>> = (0..threads).map(|_| Vec::new()).collect();
    for a in actors {
        per_thread[a.slot % threads].push(a);
    }
    for (t, mine) in per_thread.into_iter().enumerate() {
        let (in_prod, in_cons) = HeapRb::<InFrame>::new(INPUT_RING.max(room * 16)).split();
        let (out_prod, out_cons) = HeapRb::<OutFrame>::new(OUTPUT_RING.max(room * 16)).split();
        let (ctl_tx, ctl_rx) = crossbeam_channel::bounded::<(usize, Command)>(64 + 4 * MAX_ACTORS);
        let (chg_tx, chg_rx) = crossbeam_channel::bounded::<Change>(MAX_ACTORS);
        in_prods.push(in_prod);
        out_conss.push(out_cons);
        commands.push(ctl_tx);
        changes.push(chg_tx);
        let early_ns = Arc::new(std::sync::atomic::AtomicU64::new(0));
        leads.push(early_ns.clone());
        workers.push((
            t,
            pipeline::Cast::new(mine),
            pipeline::Links {
                input: in_cons,
                control: ctl_rx,
                changes: chg_rx,
                retired: retired_tx.clone(),
                output: out_prod,
                early_ns,
            },
        ));
    }
    let controls = Controls { commands, changes };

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
    let own_inputs = ingest::bind_own(&roster_rx.borrow())?;
    let control = match cfg.control.listen {
        None => None,
        Some(at) => Some(
            tokio::net::UdpSocket::bind(at)
                .await
                .map_err(|e| Error::Usage(format!("control.listen {at}: {e}")))?,
        ),
    };
    let mut bound = Bound {
        input: input
            .local_addr()
            .map_err(|e| Error::Other(e.to_string()))?,
        control: control.as_ref().and_then(|c| c.local_addr().ok()),
        monitor: None,
        stats: stats.clone(),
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
    // The synthesis threads.
    let wait = cfg.realtime.wait;
    if wait == pipeline::Wait::Spin {
        tracing::warn!("while frames arrive, the synthesis thread polls the clock between ticks and keeps processor {} busy (realtime.wait = \"spin\", for an isolated processor; \"sleep\" is the default)", cfg.realtime.synth_cpu.unwrap_or(0));
    }
    let rate_hz = cfg.resample.rate_hz;
    let mut synths = Vec::new();
    for (t, mine, links) in workers {
        let (stats, stop) = (stats.clone(), stop.clone());
        // With several threads, the pinned processor is the first of as many in a row.
        let cpu = cfg.realtime.synth_cpu.map(|c| c + t as u32);
        let name = thread_name("expressd-synth", t, threads);
        synths.push(
            std::thread::Builder::new()
                .name(name)
                .spawn(move || {
                    super::realtime::tight_timer_slack();
                    if let Some(cpu) = cpu {
                        match super::realtime::pin_current_thread(cpu as usize) {
                            Ok(()) => {
                                tracing::info!("synthesis thread {t} pinned to processor {cpu}")
                            }
                            Err(e) => tracing::warn!("realtime.synth_cpu: {e}; it runs unpinned"),
                        }
                    }
                    pipeline::run(wait, rate_hz, mine, links, stats, start, stop)
                })
                .map_err(|e| Error::Other(format!("cannot start the synthesis thread: {e}")))?,
        );
    }
    // The weights recorder, fed by each sender through a ring of its own.
    let rec_stop = Arc::new(AtomicBool::new(false));
    let (rec_prods, recorder) = match &cfg.record.weights {
        None => ((0..threads).map(|_| None).collect::<Vec<_>>(), None),
        Some(path) => {
            let (prods, conss): (Vec<_>, Vec<_>) = (0..threads)
                .map(|_| {
                    let (p, c) =
                        ringbuf::HeapRb::<super::weights_record::RecFrame>::new(4096).split();
                    (Some(p), c)
                })
                .unzip();
            // It stops once the senders have stopped (and so pushed their last frames).
            let (stats, stop, roster) = (stats.clone(), rec_stop.clone(), roster_rx.clone());
            let (path, format) = (path.clone(), cfg.record.format);
            let several = cfg.actors.len() > 1;
            let wall_start = std::time::SystemTime::now() - start.elapsed();
            let t = std::thread::Builder::new()
                .name("expressd-record".into())
                .spawn(move || {
                    super::weights_record::record_loop(
                        conss, path, format, several, roster, wall_start, stats, stop,
                    )
                })
                .map_err(|e| Error::Other(format!("cannot start the recorder thread: {e}")))?;
            (prods, Some(t))
        }
    };
    // The OSC senders, one for each synthesis thread's ring.
    let refusals = Arc::new(super::sender::Refusals::default());
    let mut senders = Vec::new();
    let ends = out_conss.into_iter().zip(rec_prods).zip(leads);
    for (t, ((ring, rec), lead)) in ends.enumerate() {
        let (stats, stop, roster) = (stats.clone(), stop.clone(), roster_rx.clone());
        let refusals = refusals.clone();
        let name = thread_name("expressd-osc", t, threads);
        senders.push(
            std::thread::Builder::new()
                .name(name)
                .spawn(move || {
                    super::realtime::tight_timer_slack();
                    super::sender::send_loop(
                        ring, t, lead, rate_hz, roster, stats, refusals, start, stop, rec,
                    )
                })
                .map_err(|e| Error::Other(format!("cannot start the OSC thread: {e}")))?,
        );
    }

    // The serial fader and the MIDI device, each on its own blocking thread.
    let fader_stop = Arc::new(AtomicBool::new(false));
    let midi = match &cfg.midi.device {
        None => None,
        Some(device) => {
            let map = midi_map(&cfg, &roster_rx.borrow())?;
            let mc = super::midi::MidiConfig {
                device: device.to_string_lossy().to_string(),
                map,
            };
            let (ctl, roster, st) = (controls.clone(), roster_rx.clone(), fader_stop.clone());
            let mstats = stats.clone();
            std::thread::Builder::new()
                .name("expressd-midi".into())
                .spawn(move || super::midi::run(mc, roster, ctl, mstats, st))
                .ok()
        }
    };
    let fader = if let Some(device) = &cfg.fader.device {
        let fc = super::fader::FaderConfig {
            device: device.to_string_lossy().to_string(),
            baud: cfg.fader.baud,
            raw_min: cfg.fader.raw_min,
            raw_max: cfg.fader.raw_max,
            deadband: cfg.fader.deadband as f32,
        };
        let (ctl, roster, st) = (controls.clone(), roster_rx.clone(), fader_stop.clone());
        let fstats = stats.clone();
        std::thread::Builder::new()
            .name("expressd-fader".into())
            .spawn(move || super::fader::run(fc, roster, ctl, fstats, st))
            .ok()
    } else {
        None
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let ingest = ingest::spawn(
        &cfg,
        input,
        own_inputs,
        maps,
        Ingest::new(&cfg, in_prods, roster_rx.clone(), stats.clone(), start),
        stop_rx.clone(),
    );
    // The monitor's HTTP server; an address in use leaves the daemon running without it.
    let monitor_task = match cfg.monitor.listen {
        None => None,
        Some(addr) => match tokio::net::TcpListener::bind(addr).await {
            Err(e) => {
                tracing::warn!("monitor {addr}: {e}; running without the monitor");
                None
            }
            Ok(l) => {
                // Connections inherit the listener's send buffer: a page that reads slowly
                // holds at most this much of the past and misses the frames after it.
                let _ =
                    socket2::SockRef::from(&l).set_send_buffer_size(super::monitor::SEND_BUFFER);
                let at = l.local_addr().unwrap_or(addr);
                tracing::info!("monitor on http://{at}/ (the page; /ws, /api/status, /metrics)");
                bound.monitor = Some(at);
                let app = super::monitor::router(super::monitor::Monitor {
                    roster: roster_rx.clone(),
                    stats: stats.clone(),
                    controls: controls.clone(),
                    start,
                    token: cfg.monitor.token.clone(),
                    stop: stop_rx.clone(),
                    feed: Default::default(),
                });
                let mut stop = stop_rx.clone();
                Some(tokio::spawn(async move {
                    let _ = axum::serve(l, app)
                        .with_graceful_shutdown(async move {
                            let _ = stop.wait_for(|s| *s).await;
                        })
                        .await;
                }))
            }
        },
    };
    let ctl_task = control.map(|c| {
        tokio::spawn(super::control::control_loop(
            c,
            cfg.control.allow.clone(),
            roster_rx.clone(),
            controls.clone(),
            stats.clone(),
            stop_rx.clone(),
        ))
    });
    let status_task = if opts.status && cfg.log.status_interval_s > 0.0 {
        Some(tokio::spawn(super::status::status_loop(
            stats.clone(),
            roster_rx.clone(),
            cfg.log.status_interval_s,
            stop_rx.clone(),
        )))
    } else {
        None
    };
    let state_dir = cfg.state.directory();
    tracing::info!(
        "{}",
        super::status::start_line(&cfg, &bound, &roster_rx.borrow())
    );
    if let Some(d) = &state_dir {
        tracing::info!("keeping each actor's state in {}", d.display());
    }
    if let Some(r) = opts.ready.take() {
        let _ = r.send(bound);
    }
    sd_notify("READY=1");
    let watchdog = std::env::var("WATCHDOG_USEC")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .map(|us| Duration::from_micros(us / 2));

    // The configuration and actors as they run: what a reload compares against and changes.
    let mut stage = Stage {
        running: cfg.clone(),
        roster: roster_tx,
        controls,
        assets,
        preset,
        writer: StateWriter::spawn(state_dir, roster_rx.clone())
            .map_err(|e| Error::Other(format!("cannot start the state writer: {e}")))?,
    };
    let mut last_ticks = u64::MAX;
    tokio::pin!(shutdown);
    let mut reloads = opts.reloads.take();
    let mut tick = tokio::time::interval(watchdog.unwrap_or(Duration::from_secs(3600)));
    // Actors a reload removed are freed here rather than on their thread.
    let mut free = tokio::time::interval(Duration::from_secs(1));
    let mut failed = None;
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(()) = async { match reloads.as_mut() { Some(r) => r.recv().await, None => std::future::pending().await } } => {
                // Off the runtime thread: a reload reads files, and writes the state of the
                // actors it removes or replaces and waits for that (seconds, on a busy disk),
                // while the input, control and status tasks go on. The next reload, or the
                // stop, waits for this one.
                let path = opts.config_path.clone();
                let mut s = stage;
                let done = tokio::task::spawn_blocking(move || {
                    let fault = caught(|| s.reload(&path));
                    (s, fault)
                })
                .await;
                match done {
                    Ok((s, None)) => stage = s,
                    // A fault in the reload: the stage may be half changed, so the daemon
                    // stops as it does on SIGTERM (every thread joined, the state written)
                    // and says why; systemd starts it again on the file as it now stands.
                    Ok((s, Some(why))) => {
                        stage = s;
                        failed = Some(format!(
                            "a reload failed (a fault in expressd: {why}); the daemon stopped"
                        ));
                        break;
                    }
                    Err(e) => return Err(Error::Other(format!("a reload failed: {e}"))),
                }
            }
            _ = free.tick() => while retired_rx.try_recv().is_ok() {},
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
    if let Some(m) = midi {
        let _ = m.join();
    }
    let _ = ingest.await;
    if let Some(t) = ctl_task {
        let _ = t.await;
    }
    if let Some(t) = status_task {
        t.abort();
    }
    if let Some(t) = monitor_task {
        // Open keep-alive connections are closed; a client that holds on is not waited for.
        let _ = tokio::time::timeout(Duration::from_secs(1), t).await;
    }
    // Let the last frames drain through synthesis and out.
    tokio::time::sleep(Duration::from_millis(30)).await;
    stop.store(true, Ordering::Relaxed);
    for s in synths {
        let _ = s.join();
    }
    for s in senders {
        let _ = s.join();
    }
    rec_stop.store(true, Ordering::Relaxed);
    if let Some(r) = recorder {
        let _ = r.join();
    }
    stage.writer.finish();
    if let Some(f) = failed {
        return Err(Error::Other(f));
    }
    let roster = roster_rx.borrow().clone();
    let (syn, lat, cpu, age) = (
        stats.synth.snapshot(),
        stats.latency.snapshot(),
        stats.synth_cpu.snapshot(),
        stats.capture_age.snapshot(),
    );
    let p = |c: &[u64; super::stats::BINS], q: f64, scale: f64| {
        percentile(c, q).map_or(f64::NAN, |v| v / scale)
    };
    let actors = roster
        .iter()
        .map(|v| {
            let l = v.stats.latency.snapshot();
            ActorSummary {
                name: v.name().to_string(),
                frames_in: v.stats.frames_in.load(Ordering::Relaxed),
                frames_out: v.stats.frames_out.load(Ordering::Relaxed),
                late: v.stats.late.load(Ordering::Relaxed),
                held: v.stats.held.load(Ordering::Relaxed),
                delay_ms: v.stats.delay_us.load(Ordering::Relaxed) as f64 * 1e-3,
                drops: v.stats.drop_input_ring.load(Ordering::Relaxed),
                latency_ms: (p(&l, 0.5, 1e6), p(&l, 0.99, 1e6)),
                expression: super::status::expression_text(v),
            }
        })
        .collect();
    Ok(Summary {
        synth_us: (p(&syn, 0.5, 1e3), p(&syn, 0.99, 1e3)),
        synth_cpu_us: (p(&cpu, 0.5, 1e3), p(&cpu, 0.99, 1e3)),
        latency_ms: (p(&lat, 0.5, 1e6), p(&lat, 0.99, 1e6)),
        send_errors: stats.send_errors.load(Ordering::Relaxed),
        skipped_ticks: stats.overruns.load(Ordering::Relaxed),
        sent_late: stats.sent_late.load(Ordering::Relaxed),
        recorded: cfg.record.weights.as_ref().map(|_| {
            (
                stats.recorded.load(Ordering::Relaxed),
                stats.record_dropped.load(Ordering::Relaxed),
                stats.record_errors.load(Ordering::Relaxed),
            )
        }),
        frames_in: stats.frames_in.load(Ordering::Relaxed),
        frames_out: stats.frames_out.load(Ordering::Relaxed),
        bad: stats.bad_total(),
        bad_causes: stats.bad_causes(),
        late: stats.late.load(Ordering::Relaxed),
        reordered: stats.reordered.load(Ordering::Relaxed),
        duplicates: stats.duplicates.load(Ordering::Relaxed),
        held: stats.held.load(Ordering::Relaxed),
        clock_steps: stats.clock_steps.load(Ordering::Relaxed),
        reconnects: stats.reconnects.load(Ordering::Relaxed),
        capture_ms: (p(&age, 0.5, 1e6), p(&age, 0.99, 1e6)),
        ignored: stats.ignored_text(),
        restarts: stats.restarts.load(Ordering::Relaxed),
        ring_drops: stats.drop_input_ring.load(Ordering::Relaxed)
            + stats.drop_output_ring.load(Ordering::Relaxed),
        actors,
    })
}

/// Runs `f`, turning a panic in it into its message (`None` when it returns).
fn caught(f: impl FnOnce()) -> Option<String> {
    let p = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).err()?;
    Some(
        p.downcast_ref::<&str>()
            .map(|m| m.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".to_string()),
    )
}

#[cfg(test)]
mod tests {
    use super::caught;

    #[test]
    fn a_fault_in_a_reload_is_caught_with_its_message_and_the_value_kept() {
        let mut stage = vec![1, 2];
        assert_eq!(caught(|| stage.push(3)), None);
        let said = caught(|| {
            stage.push(4);
            let i = stage.len() + 10;
            let _ = stage[i];
        });
        let said = said.expect("the panic is caught");
        assert!(said.contains("index out of bounds"), "{said}");
        // What the closure did before its fault stays (the daemon then stops on it).
        assert_eq!(stage, [1, 2, 3, 4]);
        assert_eq!(
            caught(|| std::panic::panic_any(7u8)).as_deref(),
            Some("a panic without a message")
        );
        assert_eq!(caught(|| panic!("static")).as_deref(), Some("static"));
    }
}
