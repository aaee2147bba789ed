//! C3D reading and writing speed: a 10-minute, 102-marker, 120 Hz take (72,000 frames).
//! Target (issue: formats): at least 300 MB/s of C3D read on one core.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use expressd::formats::{c3d, Take};
use std::hint::black_box;

fn ten_minute_take() -> Take {
    let labels: Vec<String> = (0..102).map(|i| format!("M{i:03}")).collect();
    let frames = 72_000;
    let mut t = Take::new(labels, 120.0, frames);
    for (i, v) in t.data.iter_mut().enumerate() {
        *v = ((i % 9973) as f32).sin() * 80.0;
    }
    t
}

fn bench(c: &mut Criterion) {
    let take = ten_minute_take();
    let bytes = c3d::write(&take);
    let mut g = c.benchmark_group("c3d");
    g.sample_size(20);
    g.throughput(Throughput::Bytes(bytes.len() as u64));
    g.bench_function("read_10min_102markers", |b| {
        b.iter(|| c3d::read(black_box(&bytes)).unwrap())
    });
    g.bench_function("write_10min_102markers", |b| {
        b.iter(|| c3d::write(black_box(&take)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
