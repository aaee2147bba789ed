//! Synthesis speed: one frame of patch sampling plus reconstruction onto the performer's
//! markers, on one core. Target (issue: synthesis): at least 200,000 frames/s.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use expressd::synthesis::{Engine, PatchParams};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 40, 1, false, false).unwrap();
    let model = expressd::analysis::analyze(dir.path(), &Default::default())
        .unwrap()
        .model;
    let mut g = c.benchmark_group("synthesis");
    g.throughput(Throughput::Elements(1));
    for emotions in [vec!["happy"], vec!["happy", "angry", "sad"]] {
        let names: Vec<String> = emotions.iter().map(|s| s.to_string()).collect();
        let mut engine = Engine::new(&model, &names, PatchParams::default(), 1).unwrap();
        let w = vec![0.8f32; names.len()];
        let label = format!(
            "step_{}_emotions_{}_markers",
            names.len(),
            model.markers.len()
        );
        g.bench_function(&label, |b| {
            b.iter(|| black_box(engine.step(black_box(&w))[0]))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
