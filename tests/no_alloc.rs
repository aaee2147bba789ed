//! The real-time contract, proven: after start, a synthesis step allocates nothing.
//! This test binary counts every allocation made on the thread that runs the steps.

use expressd::synthesis::{Engine, PatchParams};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

#[path = "common/stage.rs"]
mod stage;
#[path = "common/ws.rs"]
mod ws;

struct Counting;

thread_local! {
    static COUNT: Cell<usize> = const { Cell::new(0) };
    /// Whether this thread is a daemon's synthesis thread: 0 not yet known, 1 no, 2 yes.
    static SYNTH: Cell<u8> = const { Cell::new(0) };
}

/// Allocations made on any thread named `expressd-synth*` (a daemon run in this process).
static SYNTH_ALLOCS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

fn count() {
    COUNT.with(|c| c.set(c.get() + 1));
    let known = SYNTH.with(|s| s.get());
    let synth = match known {
        0 => {
            // Provisionally "no", so that an allocation made while finding out is not
            // counted twice (or recursed on).
            SYNTH.with(|s| s.set(1));
            let yes = std::thread::current()
                .name()
                .is_some_and(|n| n.starts_with("expressd-synth"));
            SYNTH.with(|s| s.set(if yes { 2 } else { 1 }));
            yes
        }
        k => k == 2,
    };
    if synth {
        SYNTH_ALLOCS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        // SAFETY: forwarding the caller's layout to the system allocator unchanged.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from `System.alloc` with this layout (see `alloc`).
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        // SAFETY: `p` came from this allocator with layout `l`; forwarded unchanged.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocations() -> usize {
    COUNT.with(|c| c.get())
}

#[test]
fn engine_step_allocates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 12, 5, false, false).unwrap();
    let model = expressd::analysis::analyze(dir.path(), &Default::default())
        .unwrap()
        .model;
    let emotions: Vec<String> = vec!["happy".into(), "angry".into(), "sad".into()];
    let mut engine = Engine::new(&model, &emotions, PatchParams::default(), 7).unwrap();
    let weights = [0.7f32, 0.2, 0.0];
    let mut sink = 0.0f32;
    // Warm up past several patches, then count.
    for _ in 0..200 {
        sink += engine.step(&weights)[0];
    }
    let before = allocations();
    for k in 0..50_000 {
        let w = [
            (k % 100) as f32 / 100.0,
            0.3,
            if k % 2 == 0 { 0.5 } else { 0.0 },
        ];
        sink += engine.step(&w)[5];
    }
    let after = allocations();
    // The counter itself works: one allocation is seen.
    let probe = allocations();
    let v = std::hint::black_box(vec![1u8; 64]);
    assert!(allocations() > probe);
    drop(v);
    assert!(sink.is_finite());
    assert_eq!(
        after - before,
        0,
        "engine.step allocated {} times in 50,000 frames",
        after - before
    );
}

#[test]
fn solver_frame_allocates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 2, 9, false, false).unwrap();
    let rig = expressd::rig::Rig::load(&dir.path().join("rig.json")).unwrap();
    let take = expressd::formats::read_c3d_file(&dir.path().join("angry/utt002.c3d"))
        .unwrap()
        .take;
    let mut s = expressd::rig::solve::Solver::new(&rig, &take.labels, Default::default()).unwrap();
    for f in 0..10 {
        s.solve_frame(take.frame(f));
    }
    let before = allocations();
    let mut sink = 0.0;
    for k in 0..20_000 {
        // Occlusions come and go in the take, so the visible set changes too.
        s.solve_frame(take.frame(k % take.frames()));
        sink += s.weights()[17];
    }
    let after = allocations();
    assert!(sink.is_finite());
    assert_eq!(
        after - before,
        0,
        "solve_frame allocated {} times in 20,000 frames",
        after - before
    );
}

#[test]
fn output_encoders_and_the_response_stage_allocate_nothing() {
    let names: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut weights = vec![0f32; 52];
    let mut vmc = expressd::live::osc::Encoder::new(&names, true, true, true, 1472);
    let id = expressd::live::livelink::device_id("ana");
    let mut llf = expressd::live::livelink::Encoder::new(&id, "ana", &names, 60.0);
    // The response stage and names of a target: a filter, a gain, a curve, VRM names.
    let dir = tempfile::tempdir().unwrap();
    let (mut stage, vrm) = stage::example_stage(&names, dir.path());
    let mut named = vec![0f32; vrm.names.len()];
    let mut sink = 0usize;
    let before = allocations();
    for k in 0..20_000u32 {
        for (i, w) in weights.iter_mut().enumerate() {
            *w = ((k as usize + i) % 100) as f32 / 100.0;
        }
        let head = (k % 3 != 0).then_some([0.0, 1.6, 0.1, 0.01, 0.02, 0.0, 0.9997]);
        let frame = expressd::live::osc::FrameInfo {
            weights: &weights,
            time_s: k as f32 / 60.0,
            head,
            stream_id: 1,
            frame_number: k,
            capture_time_us: 0,
        };
        sink += vmc.encode_with(&frame, k % 60 == 0).len();
        sink += llf
            .encode(k, &weights, head.map(|h| [h[3], h[4], h[5], h[6]]))
            .len();
        stage.apply(&mut weights);
        vrm.apply(&weights, &mut named);
        sink += (named[0] > 0.5) as usize;
    }
    let after = allocations();
    assert!(sink > 0);
    assert_eq!(
        after - before,
        0,
        "the encoders and the response stage allocated {} times in 20,000 frames",
        after - before
    );
}

/// A small performer corpus, its model and rig, and one neutral take (the directory is kept
/// while the tests run).
fn live_fixture() -> (
    tempfile::TempDir,
    expressd::model::Model,
    expressd::rig::Rig,
    expressd::formats::Take,
) {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 8, 4, false, false).unwrap();
    let model = expressd::analysis::analyze(dir.path(), &Default::default())
        .unwrap()
        .model;
    let rig = expressd::rig::Rig::load(&dir.path().join("rig.json")).unwrap();
    let take = expressd::formats::read_c3d_file(&dir.path().join("neutral/utt001.c3d"))
        .unwrap()
        .take;
    (dir, model, rig, take)
}

#[test]
fn synthesis_thread_tick_allocates_nothing() {
    use expressd::live::pipeline::{Command, Core, InFrame, OutFrame, Timing};
    let (_dir, model, rig, take) = live_fixture();
    let timing = Timing::default();
    let mut core = Core::new(&rig, Some(&model), "sad", 0.8, 3, timing).unwrap();
    let mut out = OutFrame::empty();
    let mut frame = Box::new(InFrame::empty());
    let step = |core: &mut Core, k: u64, frame: &mut InFrame, out: &mut OutFrame| {
        let t = k as f64 / 120.0;
        // Every 1000 ticks, a half-second stall: hold, ease, resume.
        if k % 1000 < 940 {
            frame.recv_s = t;
            frame.frame_number = k as u32;
            let f = (k as usize) % take.frames();
            frame.xyz[..take.markers() * 3].copy_from_slice(take.frame(f));
            core.push(frame);
        }
        if k % 500 == 0 {
            core.command(Command::Intensity((k % 7) as f32 / 7.0));
            core.command(Command::Expression((k / 500 % 3) as usize));
        }
        core.tick(k, t, out);
    };
    for k in 0..300 {
        step(&mut core, k, &mut frame, &mut out);
    }
    let before = allocations();
    for k in 300..20_300 {
        step(&mut core, k, &mut frame, &mut out);
    }
    let after = allocations();
    assert!(out.weights.iter().all(|w| w.is_finite()));
    assert_eq!(
        after - before,
        0,
        "the synthesis tick allocated {} times in 20,000 ticks",
        after - before
    );
}

#[test]
fn a_weights_input_tick_allocates_nothing() {
    // Live Link Face in: ARKit weights and head angles, expression added in weight space.
    use expressd::live::pipeline::{Command, Core, InFrame, OutFrame, Timing, WEIGHTS_IN};
    let model = expressd::live::builtin::weights_model(false).unwrap();
    let (_, rig) = expressd::live::builtin::assets(false).unwrap();
    let mut core =
        Core::weights_input(&rig, Some(&model), "happy", 0.8, 3, Timing::default()).unwrap();
    let mut out = OutFrame::empty();
    let mut frame = Box::new(InFrame::empty());
    let step = |core: &mut Core, k: u64, frame: &mut InFrame, out: &mut OutFrame| {
        let t = k as f64 / 120.0;
        if k % 1000 < 940 && k % 2 == 0 {
            frame.recv_s = t;
            frame.frame_number = k as u32 / 2;
            for (i, v) in frame.xyz[..WEIGHTS_IN].iter_mut().enumerate() {
                *v = 0.4 + 0.3 * ((k as f32) * 0.01 + i as f32).sin();
            }
            core.push(frame);
        }
        if k % 500 == 0 {
            core.command(Command::Intensity((k % 7) as f32 / 7.0));
            core.command(Command::Expression((k / 500 % 3) as usize));
            core.command(Command::Calibrate);
        }
        core.tick(k, t, out);
    };
    for k in 0..300 {
        step(&mut core, k, &mut frame, &mut out);
    }
    let before = allocations();
    for k in 300..20_300 {
        step(&mut core, k, &mut frame, &mut out);
    }
    let after = allocations();
    assert!(out.head.is_some() && out.weights[..out.n].iter().all(|w| w.is_finite()));
    assert_eq!(
        after - before,
        0,
        "the weights-input tick allocated {} times in 20,000 ticks",
        after - before
    );
}

#[test]
fn synthesis_thread_loop_allocates_nothing_from_start_to_stop() {
    // The whole thread, not only the tick: its rings, its control channel, its counters, its
    // sleeps (both ways of waiting), several actors, and an actor added and another removed
    // while it runs (a reload). The thread counts its own allocations from the moment it
    // enters the loop until the loop returns.
    use expressd::live::pipeline::{
        self, Actor, Cast, Change, Command, Core, InFrame, Links, OutFrame, Timing, Wait,
    };
    use expressd::live::stats::ActorStats;
    use ringbuf::traits::{Consumer, Producer, Split};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};
    let (_dir, model, rig, take) = live_fixture();
    let actor = |slot: usize| {
        let core = Core::new(
            &rig,
            Some(&model),
            "sad",
            0.8,
            3 + slot as u64,
            Timing::default(),
        )
        .unwrap();
        let stats = Arc::new(ActorStats::new(
            rig.markers.len(),
            core.emotion(),
            core.intensities(),
            core.calibration(),
        ));
        // Outputs at 60 Hz and, for the actor added, 40 Hz: the thread computes two or
        // three ticks a wake-up.
        let steps = if slot == 2 { vec![2, 3] } else { vec![2] };
        Box::new(Actor {
            slot,
            core,
            stats,
            steps,
        })
    };
    for wait in [Wait::Sleep, Wait::Spin] {
        let cast = Cast::new(vec![actor(0), actor(1)]);
        let (mut in_prod, in_cons) = ringbuf::HeapRb::<InFrame>::new(256).split();
        let (out_prod, mut out_cons) = ringbuf::HeapRb::<OutFrame>::new(1024).split();
        let (ctl_tx, ctl_rx) = crossbeam_channel::bounded(16);
        let (chg_tx, chg_rx) = crossbeam_channel::bounded(16);
        let (retired_tx, retired_rx) = crossbeam_channel::bounded(16);
        let links = Links {
            input: in_cons,
            control: ctl_rx,
            changes: chg_rx,
            retired: retired_tx,
            output: out_prod,
            early_ns: Arc::default(),
        };
        let stats = Arc::new(expressd::live::stats::Stats::default());
        let stop = Arc::new(AtomicBool::new(false));
        let start = Instant::now();
        let thread = {
            let (stats, stop) = (stats.clone(), stop.clone());
            std::thread::spawn(move || {
                let before = allocations();
                pipeline::run(wait, 120.0, cast, links, stats, start, stop);
                allocations() - before
            })
        };
        // Half a second of a 120 Hz stream per actor, an intensity change, an emotion switch,
        // an actor added and one removed.
        let mut frame = Box::new(InFrame::empty());
        let added = actor(2);
        let mut added = Some(added);
        for k in 0..60usize {
            for slot in 0..3u32 {
                frame.actor = slot;
                frame.recv_s = start.elapsed().as_secs_f64();
                frame.frame_number = k as u32;
                let f = (k + 100 * slot as usize) % take.frames();
                frame.xyz[..take.markers() * 3].copy_from_slice(take.frame(f));
                let _ = in_prod.try_push(*frame);
            }
            if k == 20 {
                ctl_tx.send((1, Command::Intensity(0.3))).unwrap();
            }
            if k == 25 {
                chg_tx.send(Change::Add(added.take().unwrap())).unwrap();
            }
            if k == 40 {
                ctl_tx.send((0, Command::Expression(1))).unwrap();
                chg_tx.send(Change::Remove(0)).unwrap();
            }
            std::thread::sleep(Duration::from_micros(8333));
        }
        stop.store(true, Ordering::Relaxed);
        let allocated = thread.join().unwrap();
        let mut outs = [0usize; 3];
        let mut live = 0;
        while let Some(o) = out_cons.try_pop() {
            outs[o.actor as usize] += 1;
            assert!(o.weights.iter().all(|w| w.is_finite()));
            if o.state == pipeline::State::Live {
                live += 1;
            }
        }
        assert!(outs[1] >= 40, "{wait:?}: only {outs:?} frames came out");
        assert!(
            (15..=45).contains(&outs[0]),
            "{wait:?}: the removed actor: {outs:?}"
        );
        assert!(
            (5..=40).contains(&outs[2]),
            "{wait:?}: the added actor: {outs:?}"
        );
        assert!(live >= 40, "{wait:?}: only {live} frames were live");
        let back = retired_rx
            .try_recv()
            .expect("the removed actor is given back");
        assert_eq!(back.slot, 0);
        assert_eq!(back.core.emotion(), 1, "its last command was applied");
        assert!(
            stats.unclaimed.load(Ordering::Relaxed) > 0,
            "frames for slot 2 before it came, and for slot 0 after it left, are counted"
        );
        assert_eq!(
            allocated, 0,
            "{wait:?}: the synthesis thread allocated {allocated} times in {outs:?} ticks"
        );
    }
}

#[test]
fn the_whole_daemon_with_the_monitor_page_attached_allocates_nothing_on_its_synthesis_thread() {
    // The real daemon in this process: a take streaming in, VMC out, the monitor on with two
    // pages' WebSockets reading 30 frames a second and sending intensity and emotion controls,
    // /api/status and /metrics read. Every allocation on the synthesis thread is counted
    // from a second after the frames start until the end.
    use expressd::live::config::Config;
    use expressd::live::daemon::{serve, ServeOptions};
    use expressd::live::replay::{replay, ReplayOptions};
    use std::net::SocketAddr;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};
    let (_dir, model, rig, take) = live_fixture();
    let out = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    out.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut cfg = Config::default();
    cfg.state.keep = false;
    cfg.input.bind = SocketAddr::from(([127, 0, 0, 1], 0));
    cfg.control.listen = None;
    cfg.monitor.listen = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
    cfg.output.targets = vec![out.local_addr().unwrap()];
    cfg.expression.emotion = "happy".into();
    cfg.log.status_interval_s = 0.0;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let opts = ServeOptions {
        ready: Some(ready_tx),
        assets: Some((Some(model), rig)),
        ..Default::default()
    };
    let daemon = rt.spawn(serve(
        cfg,
        async {
            let _ = stop_rx.await;
        },
        opts,
    ));
    let bound = rt.block_on(ready_rx).unwrap();
    let mon = bound.monitor.expect("the monitor listens");
    let stop = Arc::new(AtomicBool::new(false));
    let player = {
        let stop = stop.clone();
        let opts = ReplayOptions {
            to: bound.input,
            looping: true,
            ..Default::default()
        };
        std::thread::spawn(move || replay(&take, &opts, &stop))
    };
    // The synthesis thread is there, under the name counted. (A thread takes its name once it
    // runs: until then it has its parent's, and under load that can be after the daemon is
    // ready.)
    let names = || -> Vec<String> {
        std::fs::read_dir("/proc/self/task")
            .unwrap()
            .flatten()
            .filter_map(|t| std::fs::read_to_string(t.path().join("comm")).ok())
            .map(|n| n.trim().to_string())
            .collect()
    };
    let until = Instant::now() + Duration::from_secs(10);
    while !names().iter().any(|n| n == "expressd-synth") {
        assert!(
            Instant::now() < until,
            "no synthesis thread among {:?}",
            names()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // Frames flow out; then a second to settle.
    let mut buf = [0u8; 65536];
    out.recv_from(&mut buf).expect("the daemon sends");
    std::thread::sleep(Duration::from_secs(1));
    let before = SYNTH_ALLOCS.load(Ordering::Relaxed);
    // What it allocated while it started (its tables, its first ticks): the counting sees it.
    assert!(
        before > 0,
        "no allocation was ever seen on the synthesis thread"
    );
    let mut pages: Vec<ws::Ws> = (0..2).map(|_| ws::connect(mon, "/ws").unwrap()).collect();
    let t0 = Instant::now();
    let mut frames = 0;
    let mut k = 0;
    while t0.elapsed() < Duration::from_secs(3) {
        for p in pages.iter_mut() {
            if p.recv_type("frame").is_some() {
                frames += 1;
            }
        }
        k += 1;
        if k % 10 == 0 {
            pages[0].send(&format!(
                "{{\"intensity\": {:.2}}}",
                (k % 100) as f64 / 100.0
            ));
            let e = if k % 20 == 0 { "sad" } else { "happy" };
            pages[1].send(&format!("{{\"expression\": \"{e}\"}}"));
            for path in ["/api/status", "/metrics"] {
                use std::io::{Read, Write};
                let mut s = std::net::TcpStream::connect(mon).unwrap();
                write!(
                    s,
                    "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
                )
                .unwrap();
                let mut body = String::new();
                s.read_to_string(&mut body).unwrap();
                assert!(body.starts_with("HTTP/1.1 200"), "{path}: {body}");
            }
        }
        while out.recv_from(&mut buf).is_ok_and(|(n, _)| n > 0) {
            out.set_nonblocking(true).unwrap();
        }
        out.set_nonblocking(false).unwrap();
    }
    let during = SYNTH_ALLOCS.load(Ordering::Relaxed) - before;
    drop(pages);
    stop.store(true, Ordering::Relaxed);
    player.join().unwrap().unwrap();
    let _ = stop_tx.send(());
    let summary = rt.block_on(daemon).unwrap().unwrap();
    assert!(frames > 100, "the pages read only {frames} frames");
    assert!(
        summary.frames_out > 150,
        "{} frames out",
        summary.frames_out
    );
    assert_eq!(
        during, 0,
        "the synthesis thread allocated {during} times while two pages watched and steered"
    );
}
