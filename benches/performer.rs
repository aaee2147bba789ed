//! Synthetic performer speed: frames of 102-marker capture generated per second on one core,
//! with and without the expression ground truth. Target (issue: performer): one hour of capture
//! (4 emotions x 15 min = 432,000 frames) in under 60 s, i.e. at least 7,200 frames/s.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use expressd::performer::{emotion::EMOTIONS, utterances, Performer};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let perf = Performer::new(1);
    let utts = utterances(10, 1);
    let frames: usize = utts
        .iter()
        .flat_map(|u| EMOTIONS.iter().map(move |e| (u, e)))
        .map(|(u, e)| perf.perform(u, e).unwrap().take.frames())
        .sum();
    let mut g = c.benchmark_group("performer");
    g.sample_size(10);
    g.throughput(Throughput::Elements(frames as u64));
    g.bench_function("capture_10_utterances_x4_emotions", |b| {
        b.iter(|| {
            for u in &utts {
                for e in EMOTIONS {
                    black_box(perf.perform(u, e).unwrap());
                }
            }
        })
    });
    g.bench_function("capture_plus_expression_truth", |b| {
        b.iter(|| {
            for u in &utts {
                let n = perf.perform(u, "neutral").unwrap();
                for e in &EMOTIONS[1..] {
                    let p = perf.perform(u, e).unwrap();
                    black_box(p.expression_truth(&perf.face, &n).unwrap());
                }
            }
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
