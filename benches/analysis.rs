//! Analysis end to end on one hour of capture (4 emotions, about 15 minutes each, 102 markers
//! at 120 Hz). Target (issue: analysis): under 60 s on this machine, with EM-PCA's share and a
//! full eigendecomposition of the same covariance beside it. Then the same hour in weight space
//! (`analyze --space weights`: every take solved with the corpus rig first), pinned to one
//! processor. Target (issue: any actor): under 60 s on one core.
//!
//! Run: `cargo bench --bench analysis` (set EXPRESSD_BENCH_UTTERANCES for a shorter run).

use expressd::analysis::{analyze, empca, Options};
use expressd::performer::write_corpus_with;
use nalgebra::DMatrix;
use std::time::Instant;

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("analysis_one_hour: bench");
        return;
    }
    let n: usize = std::env::var("EXPRESSD_BENCH_UTTERANCES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(305);
    let dir = tempfile::tempdir().expect("temp dir");
    let t = Instant::now();
    let s = write_corpus_with(dir.path(), n, 1, false, false).expect("corpus");
    let minutes: f64 = s.seconds.iter().map(|(_, v)| v).sum::<f64>() / 60.0;
    println!(
        "corpus: {} takes, {:.1} min of capture ({}), {} frames, written in {:.1} s",
        s.takes,
        minutes,
        s.seconds
            .iter()
            .map(|(e, v)| format!("{e} {:.1} min", v / 60.0))
            .collect::<Vec<_>>()
            .join(", "),
        s.frames,
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let a = analyze(
        dir.path(),
        &Options {
            keep_piems: true,
            ..Default::default()
        },
    )
    .expect("analysis");
    let total = t.elapsed().as_secs_f64();
    let (load, warp, pca) = a.summary.seconds;
    println!(
        "analyze: {total:.1} s end to end (load+stabilise {load:.1} s, warp {warp:.1} s, EM-PCA {pca:.1} s over {} PIEMS frames, {} iterations); variance explained {:.1}%",
        a.pairs.iter().map(|p| p.frames).sum::<usize>(),
        a.summary.iterations,
        100.0 * a.model.variance_explained
    );
    let d = a.model.markers.len() * 3;
    let cols: Vec<&[f32]> = a
        .pairs
        .iter()
        .flat_map(|p| p.piems.chunks_exact(d))
        .filter(|f| f.iter().all(|v| v.is_finite()))
        .collect();
    let y = DMatrix::from_fn(d, cols.len(), |i, j| cols[j][i] as f64);
    let t = Instant::now();
    let em = empca::em_pca(y.clone(), empca::Options::default(), |_, _| {}).expect("em-pca");
    let t_em = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (v, _) = empca::full_eigen(&y, 3).expect("eigen");
    let t_full = t.elapsed().as_secs_f64();
    println!(
        "on the {} complete frames: EM-PCA {t_em:.2} s ({} iterations), full covariance + symmetric eigendecomposition {t_full:.2} s; principal angle {:.1e} degrees",
        cols.len(),
        em.iterations,
        empca::max_principal_angle(&em.basis, &v).to_degrees()
    );
    // Weight space, on one processor.
    // SAFETY: a zeroed cpu_set_t is valid; CPU_SET and sched_setaffinity only read and write it.
    let pinned = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(0, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    };
    let t = Instant::now();
    let w = analyze(
        dir.path(),
        &Options {
            weights: Some(None),
            ..Default::default()
        },
    )
    .expect("weight-space analysis");
    let total = t.elapsed().as_secs_f64();
    let (load, warp, pca) = w.summary.seconds;
    println!(
        "analyze --space weights: {total:.1} s end to end{} (solve+load {load:.1} s, warp {warp:.1} s, EM-PCA {pca:.1} s; {} shapes); variance explained {:.1}%",
        if pinned { " on one core" } else { " (not pinned)" },
        w.model.shapes.len(),
        100.0 * w.model.variance_explained
    );
}
