//! Solver speed: one frame, 102 markers x 52 shapes, warm-started from the previous frame.
//! Target (issue: rig): median under 20 microseconds on this machine, no allocation.

use criterion::{criterion_group, criterion_main, Criterion};
use expressd::rig::solve::{Solver, SolverParams};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 2, 3, false, false).unwrap();
    let rig = expressd::rig::Rig::load(&dir.path().join("rig.json")).unwrap();
    let take = expressd::formats::read_c3d_file(&dir.path().join("happy/utt001.c3d"))
        .unwrap()
        .take;
    let mut s = Solver::new(&rig, &take.labels, SolverParams::default()).unwrap();
    let mut f = 0;
    c.bench_function("solve_frame_102_markers_52_shapes_warm", |b| {
        b.iter(|| {
            s.solve_frame(black_box(take.frame(f)));
            f = (f + 1) % take.frames();
            black_box(s.weights()[17])
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
