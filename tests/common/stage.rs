//! A target's response stage for the tests and benches of the per-frame path: a One Euro
//! filter on the 14 eye shapes, a gain on the smile, a curve on jawOpen, then VRM 1.0 names.

use expressd::live::response::{FilterRule, Located, NameMap, Names, ResponseRule, Stage};

/// The stage and the names for `names` (its curve file written in `dir`).
pub fn example_stage(names: &[String], dir: &std::path::Path) -> (Stage, NameMap) {
    let curve = dir.join("c.csv");
    std::fs::write(&curve, "0,0\n0.5,0.25\n1,1\n").unwrap();
    let rule = |shapes: &str, gain: f64, curve: Option<std::path::PathBuf>| ResponseRule {
        shapes: Located::new(shapes.into()),
        gain,
        offset: 0.0,
        min: 0.0,
        max: 1.0,
        curve,
    };
    let filter = FilterRule {
        shapes: Located::new("eye*".into()),
        min_cutoff_hz: Located::new(1.0),
        beta: Located::new(0.5),
        d_cutoff_hz: Located::new(1.0),
    };
    let stage = Stage::new(
        &[
            rule("mouthSmile*", 2.0, None),
            rule("jawOpen", 1.0, Some(curve)),
        ],
        &[filter],
        names,
        60.0,
    )
    .unwrap()
    .unwrap();
    let vrm = NameMap::new(&Located::new(Names::Preset("vrm1".into())), names, names).unwrap();
    (stage, vrm)
}
