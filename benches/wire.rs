//! The wire formats on the per-frame path: an MKF1 frame of 102 markers decoded, and an output
//! frame of 52 weights encoded as OSC (VMC bundled, VMC unbundled, compact) and as Live Link Face into
//! reused buffers. Target: a few microseconds each, so neither matters beside the synthesis tick.

use criterion::{criterion_group, criterion_main, Criterion};
use expressd::live::mkf1::{self, FrameHeader};
use expressd::live::osc::{Encoder, FrameInfo};
use std::hint::black_box;

#[path = "../tests/common/stage.rs"]
mod stage;

fn bench(c: &mut Criterion) {
    let labels: Vec<String> = (0..102).map(|i| format!("M{i:03}")).collect();
    let xyz: Vec<f32> = (0..306).map(|i| (i as f32 * 0.37).sin() * 90.0).collect();
    let h = FrameHeader {
        stream_id: 1,
        frame_number: 7,
        capture_time_us: 123_456,
        marker_set_id: mkf1::marker_set_id(&labels),
        marker_count: 102,
    };
    let mut datagram = Vec::new();
    mkf1::encode_frame(&h, &xyz, &mut datagram);
    let mut out = vec![0f32; 306];
    c.bench_function("mkf1_decode_102_markers", |b| {
        b.iter(|| mkf1::decode_frame(black_box(&datagram), &mut out).unwrap())
    });
    let names: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    let weights: Vec<f32> = (0..52).map(|i| i as f32 / 52.0).collect();
    let frame = FrameInfo {
        weights: &weights,
        time_s: 1.5,
        head: Some([0.0, 1.6, 0.1, 0.0, 0.0, 0.0, 1.0]),
        stream_id: 1,
        frame_number: 7,
        capture_time_us: 123_456,
    };
    for (name, vmc, bundle) in [
        ("osc_encode_vmc_bundled_52", true, true),
        ("osc_encode_vmc_unbundled_52", true, false),
        ("osc_encode_compact_52", false, true),
    ] {
        let mut e = Encoder::new(&names, vmc, bundle, true, 1400);
        c.bench_function(name, |b| {
            b.iter(|| {
                e.encode(black_box(&frame))
                    .iter()
                    .map(|d| d.len())
                    .sum::<usize>()
            })
        });
    }
    let id = expressd::live::livelink::device_id("ana");
    let mut llf = expressd::live::livelink::Encoder::new(&id, "ana", &names, 60.0);
    let head = Some([0.01, 0.02, 0.0, 0.9997]);
    let mut k = 0u32;
    c.bench_function("livelink_encode_61", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            llf.encode(k, black_box(&weights), black_box(head)).len()
        })
    });
    // Live Link Face in: one packet from the iPhone app, decoded strictly.
    let packet = llf.encode(7, &weights, head).to_vec();
    c.bench_function("livelink_decode_61", |b| {
        b.iter(|| {
            expressd::live::livelink::decode(black_box(&packet))
                .map(|p| p.values[17])
                .unwrap_or(0.0)
        })
    });
    // A target's response stage: a One Euro filter on the 14 eye shapes, a gain on the smile,
    // a curve on jawOpen, then VRM 1.0 names.
    let dir = tempfile::tempdir().unwrap();
    let (mut stage, vrm) = stage::example_stage(&names, dir.path());
    let mut named = vec![0f32; vrm.names.len()];
    let mut w = weights.clone();
    c.bench_function("response_stage_52", |b| {
        b.iter(|| {
            w.copy_from_slice(&weights);
            stage.apply(black_box(&mut w));
            vrm.apply(&w, &mut named);
            named[0]
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
