//! The whole per-frame path of the live daemon, without sockets: the synthesis thread's `Core`
//! (resample, head fit, expression from the patch samplers, solve) driven tick by tick on a
//! performer take with its occlusions, one 120 Hz input frame per tick. Prints the cost per
//! tick p50/p99/p99.9/max as the thread's own CPU time and as wall time (reported, not a
//! target: what a stage sees is the live bench's latency), the same by kind of tick (the visible marker set changed, a solve of 5+ iterations,
//! the rest), and the solver's work.
//!
//! Run: `cargo bench --bench tick` (EXPRESSD_TICK_FRAMES to change the length, default 72,000;
//! EXPRESSD_TICK_SPEED input frames per tick, default 1). Back to back, every tick finds its
//! memory in cache. To see what the daemon's pacing costs, the bench waits for each 120 Hz
//! deadline as the daemon's thread does: EXPRESSD_TICK_PACED=1 with one absolute sleep, as
//! `wait = "sleep"`, EXPRESSD_TICK_PACED=spin polling the clock, as `wait = "spin"`.
//! EXPRESSD_TICK_EVICT_KB=N writes N KB of other
//! memory before each tick, as other work on the processor would (4096 empties a 2 MB
//! second-level cache).

mod common;

use expressd::live::pipeline::{thread_cpu_ns, Core, InFrame, OutFrame, Timing};
use std::time::Instant;

fn pct(v: &mut [u64], q: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1000.0
}

fn main() {
    if common::listing("tick_core_102_markers") {
        return;
    }
    let frames: usize = common::env_or("EXPRESSD_TICK_FRAMES", 72_000);
    // Input frames per tick: 10 is a take replayed at 10x (the face moves ten frames a tick).
    let speed: usize = common::env_or("EXPRESSD_TICK_SPEED", 1);
    let a = common::assets(12);
    let model = expressd::model::Model::load(&a.model).unwrap();
    let rig = expressd::rig::Rig::load(&a.rig).unwrap();
    let parts = common::neutral_takes(&a.corpus);
    let map = rig.marker_map(&parts[0].labels).unwrap();
    let timing = Timing::default();
    let mut core = Core::new(&rig, Some(&model), "happy", 1.0, 7, timing).unwrap();
    let mut out = OutFrame::empty();
    let (mut cpu, mut wall) = (Vec::with_capacity(frames), Vec::with_capacity(frames));
    let (mut part, mut row) = (0, 0);
    let mut sink = 0.0f32;
    let mut n_in = 0u64;
    let mut batch = vec![InFrame::empty(); speed];
    let (mut iters, mut refs, mut last_ref) = (Vec::new(), Vec::new(), 0);
    let (mut upds, mut last_upd) = (Vec::new(), 0);
    // Cost by kind of tick: the visible marker set changed (B^T B updated, the factor made
    // afresh), the solve took 5 or more iterations, or neither.
    let mut kinds: [Vec<u64>; 3] = std::array::from_fn(|_| Vec::with_capacity(frames));
    let mut last_vis = 0;
    let paced = std::env::var("EXPRESSD_TICK_PACED").ok();
    if paced.is_some() {
        expressd::live::realtime::tight_timer_slack();
    }
    let evict_kb: usize = common::env_or("EXPRESSD_TICK_EVICT_KB", 0);
    let mut other = vec![0u64; evict_kb * 128];
    let start = Instant::now();
    for k in 0..frames {
        let t = k as f64 / 120.0;
        for (j, f) in batch.iter_mut().enumerate() {
            let take = &parts[part];
            for (r, &c) in map.iter().enumerate() {
                f.xyz[3 * r..3 * r + 3].copy_from_slice(&take.frame(row)[3 * c..3 * c + 3]);
            }
            let tc = (k * speed + j) as f64 / (120.0 * speed as f64);
            f.recv_s = t;
            f.capture_us = (tc * 1e6) as u64 + 1;
            f.frame_number = n_in as u32;
            n_in += 1;
            row += 1;
            if row == take.frames() {
                row = 0;
                part = (part + 1) % parts.len();
            }
        }
        let deadline = start + std::time::Duration::from_secs_f64(t);
        match paced.as_deref() {
            None => {}
            Some("spin") => {
                while Instant::now() < deadline {
                    std::hint::spin_loop();
                }
            }
            Some(_) => expressd::live::realtime::sleep_until(deadline),
        }
        // One store per cache line of the other memory.
        for v in other.iter_mut().step_by(8) {
            *v = v.wrapping_add(1);
        }
        std::hint::black_box(&mut other);
        let (w0, c0) = (Instant::now(), thread_cpu_ns());
        for f in &batch {
            core.push(f);
        }
        core.tick(k as u64, t + 0.0105, &mut out);
        let c1 = thread_cpu_ns();
        wall.push(w0.elapsed().as_nanos() as u64);
        cpu.push(c1 - c0);
        let vis = core.solver().visibility_changes();
        let kind = if vis != last_vis {
            0
        } else if core.solver().iterations() >= 5 {
            1
        } else {
            2
        };
        kinds[kind].push(c1 - c0);
        last_vis = vis;
        let r = core.solver().refactors();
        let u = core.solver().factor_updates();
        upds.push((u - last_upd) * 1000);
        last_upd = u;
        iters.push(core.solver().iterations() as u64 * 1000);
        refs.push((r - last_ref) * 1000);
        last_ref = r;
        sink += out.weights[3];
    }
    assert!(sink.is_finite());
    println!(
        "visibility changes: {} in {frames} ticks",
        core.solver().visibility_changes()
    );
    println!(
        "per-frame path: {frames} ticks, {speed} input frame(s) per tick, 102 markers, 52 shapes, one emotion at intensity 1; {}{}",
        match paced.as_deref() {
            None => "back to back",
            Some("spin") => "paced at 120 Hz, spinning",
            Some(_) => "paced at 120 Hz, sleeping",
        },
        if evict_kb > 0 { format!(", {evict_kb} KB of other memory written before each tick") } else { String::new() }
    );
    let mean = |v: &[u64]| v.iter().sum::<u64>() as f64 / v.len() as f64 / 1000.0;
    println!(
        "  solver per frame: iterations mean {:.2} p99 {:.0} max {:.0}; factorisations mean {:.2} p99 {:.0}; factor updates mean {:.2} p99 {:.0}",
        mean(&iters), pct(&mut iters, 0.99), pct(&mut iters, 1.0),
        mean(&refs), pct(&mut refs, 0.99),
        mean(&upds), pct(&mut upds, 0.99)
    );
    let by_kind: Vec<String> = ["visible set changed", "5+ solver iterations", "the rest"]
        .iter()
        .zip(kinds.iter_mut())
        .filter(|(_, v)| !v.is_empty())
        .map(|(name, v)| {
            format!(
                "{name}: n {}, p50 {:.1} p99 {:.1} max {:.1} us",
                v.len(),
                pct(v, 0.5),
                pct(v, 0.99),
                pct(v, 1.0)
            )
        })
        .collect();
    println!("  by kind of tick (thread CPU): {}", by_kind.join("; "));
    for (name, v) in [("thread CPU", &mut cpu), ("wall", &mut wall)] {
        println!(
            "  {name:>10}: p50 {:.1} us  p99 {:.1} us  p99.9 {:.1} us  max {:.1} us",
            pct(v, 0.5),
            pct(v, 0.99),
            pct(v, 0.999),
            pct(v, 1.0)
        );
    }
}
