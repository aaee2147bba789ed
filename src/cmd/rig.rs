//! `expressd rig`: `rig rom` (a cue sheet) and `rig fit` (from a ROM take, or from takes with
//! known weights).

use super::Report;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum RigCmd {
    /// Write a range-of-motion cue sheet: neutral, then each shape held at 1 between rests.
    Rom(RomArgs),
    /// Learn a rig from a ROM take and its cue sheet (--rom, --cues), or from takes recorded
    /// with known weights (TAKE.c3d:WEIGHTS.csv ...).
    Fit(FitArgs),
}

#[derive(clap::Args)]
pub struct RomArgs {
    /// Cue sheet to write (CSV start_s,end_s,shape,weight).
    #[arg(short, long)]
    pub output: PathBuf,
    /// The shapes to cue: arkit (all 52), or a file of ARKit names (one per line or comma separated).
    #[arg(long, default_value = "arkit")]
    pub shapes: String,
    /// Seconds each shape is held.
    #[arg(long, default_value_t = 1.5)]
    pub hold: f64,
    /// Seconds of rest before each hold (and after the last).
    #[arg(long, default_value_t = 1.0)]
    pub rest: f64,
}

#[derive(clap::Args)]
pub struct FitArgs {
    /// Pairs TAKE.c3d:WEIGHTS.csv.
    #[arg(required_unless_present = "rom", conflicts_with = "rom")]
    pub pairs: Vec<String>,
    /// A range-of-motion take (C3D) performed to --cues.
    #[arg(long, requires = "cues")]
    pub rom: Option<PathBuf>,
    /// The cue sheet the ROM take was performed to (from `expressd rig rom`).
    #[arg(long, requires = "rom")]
    pub cues: Option<PathBuf>,
    /// Rig file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Markers rigid with the skull: labels, comma lists or globs (default: labels naming
    /// temples, ears, nose bridge, upper forehead, else the markers that stay most rigid).
    #[arg(long, num_args = 1..)]
    pub stable: Option<Vec<String>>,
}

pub fn run(cmd: RigCmd) -> expressd::Result<Report> {
    let (pairs, output, stable) = match cmd {
        RigCmd::Rom(a) => return rom(a),
        RigCmd::Fit(FitArgs {
            rom: Some(rom),
            cues: Some(cues),
            output,
            stable,
            ..
        }) => return fit_rom(&rom, &cues, &output, stable.as_deref()),
        RigCmd::Fit(FitArgs {
            pairs,
            output,
            stable,
            ..
        }) => (pairs, output, stable),
    };
    let mut report = Report::default();
    use expressd::rig::fit::{fit_rig, read_weights_csv, TrainingTake};
    let mut takes = Vec::new();
    for p in &pairs {
        let (c3d, csv) = p.rsplit_once(':').ok_or_else(|| {
            expressd::Error::Usage(format!("{p:?}: give each take as TAKE.c3d:WEIGHTS.csv"))
        })?;
        let (c3d, csv) = (PathBuf::from(c3d), PathBuf::from(csv));
        let take = expressd::formats::read_c3d_file(&c3d)?.take;
        let text = std::fs::read_to_string(&csv).map_err(|e| expressd::Error::read(&csv, e))?;
        let (shapes, weights) = read_weights_csv(&text).map_err(|e| e.in_file(&csv))?;
        if weights.len() != take.frames() {
            return Err(expressd::Error::input(
                &csv,
                "",
                format!(
                    "{} rows, but {} has {} frames",
                    weights.len(),
                    c3d.display(),
                    take.frames()
                ),
            ));
        }
        takes.push(TrainingTake {
            take,
            shapes,
            weights,
        });
    }
    let rep = fit_rig(&takes, stable.as_deref())?;
    for n in &rep.notes {
        report.err.push(format!("note: {n}"));
    }
    rep.rig.save(&output)?;
    report.out.push(format!(
        "fitted {} shapes over {} markers from {} frames: residual {:.3} mm rms (worst marker {} at {:.3} mm)",
        rep.rig.shapes.len(),
        rep.rig.markers.len(),
        rep.frames,
        rep.rms_mm,
        rep.worst_marker.0,
        rep.worst_marker.1
    ));
    report.out.push(format!("wrote {}", output.display()));
    Ok(report)
}

fn rom(a: RomArgs) -> expressd::Result<Report> {
    use expressd::rig::rom::{cue_sheet, shape_list, write_cues};
    for (name, v) in [("--hold", a.hold), ("--rest", a.rest)] {
        if !(v > 0.0 && v.is_finite() && v <= 60.0) {
            return Err(expressd::Error::Usage(format!(
                "{name} {v} must be more than 0 and at most 60 seconds"
            )));
        }
    }
    let shapes: Vec<String> = if a.shapes == "arkit" {
        expressd::shapes::ARKIT
            .iter()
            .map(|s| s.to_string())
            .collect()
    } else {
        let p = PathBuf::from(&a.shapes);
        let text = std::fs::read_to_string(&p).map_err(|e| expressd::Error::read(&p, e))?;
        shape_list(&text).map_err(|e| e.in_file(&p))?
    };
    let (cues, len) = cue_sheet(&shapes, a.hold, a.rest);
    std::fs::write(&a.output, write_cues(&cues))
        .map_err(|e| expressd::Error::write(&a.output, e))?;
    let mut report = Report::default();
    report.out.push(format!(
        "wrote {}: neutral for {:.1} s, then {} shapes held {} s with {} s rests ({:.0} s in all; record it with expressd record --cues)",
        a.output.display(),
        expressd::rig::rom::NEUTRAL_S,
        shapes.len(),
        a.hold,
        a.rest,
        len
    ));
    Ok(report)
}

fn fit_rom(
    rom: &std::path::Path,
    cues_path: &std::path::Path,
    output: &std::path::Path,
    stable: Option<&[String]>,
) -> expressd::Result<Report> {
    use expressd::rig::rom::{read_cues, Found};
    let text =
        std::fs::read_to_string(cues_path).map_err(|e| expressd::Error::read(cues_path, e))?;
    let cues = read_cues(&text).map_err(|e| e.in_file(cues_path))?;
    let take = expressd::formats::read_c3d_file(rom)?.take;
    let rep = expressd::rig::rom::fit_rom(&take, &cues, stable).map_err(|e| match e {
        expressd::Error::Usage(what) => {
            expressd::Error::input(rom, "", format!("{what} ({})", cues_path.display()))
        }
        other => other,
    })?;
    let mut report = Report::default();
    for n in &rep.notes {
        report.err.push(format!("note: {n}"));
    }
    report.out.push(format!(
        "{:<22} {:>8} {:>8} {:>7} {:>8}  {}",
        "shape", "cue s", "offset", "held s", "peak mm", "clarity (marker)"
    ));
    for c in &rep.cues[1..] {
        match &c.found {
            Found::Hold {
                offset_s,
                held_s,
                peak_mm,
                marker,
                clarity,
                ..
            } => report.out.push(format!(
                "{:<22} {:>8.2} {:>+8.2} {:>7.2} {:>8.2}  {:.0}{} ({marker})",
                c.cue.shape,
                c.cue.start_s,
                offset_s,
                held_s,
                peak_mm,
                clarity,
                if *clarity < 5.0 { " weak" } else { "" }
            )),
            Found::Nothing => report.out.push(format!(
                "{:<22} {:>8.2} {:>8} {:>7} {:>8}  no movement",
                c.cue.shape, c.cue.start_s, "-", "-", "-"
            )),
        }
    }
    let missing: Vec<&expressd::rig::rom::CueReport> = rep.missing().collect();
    for c in &missing {
        report.err.push(format!(
            "warning: {} (cued {:.1}-{:.1} s): no movement of more than {:.2} mm within {} s of its cue; not fitted (left at zero): was the cue skipped, or does the shape move no marker?",
            c.cue.shape,
            c.cue.start_s,
            c.cue.end_s,
            rep.threshold_mm,
            expressd::rig::rom::TIMING_S
        ));
    }
    if missing.len() + 1 == rep.cues.len() {
        report.print();
        return Err(expressd::Error::input(
            rom,
            "",
            format!(
                "no cue of {} was found in the take (is it the take performed to this sheet?); no rig written",
                cues_path.display()
            ),
        ));
    }
    rep.rig.save(output)?;
    report.out.push(format!(
        "found {} of {} cues in {} ({:.1} s); neutral from {:.1}-{:.1} s; wrote {}",
        rep.cues.len() - 1 - missing.len(),
        rep.cues.len() - 1,
        rom.display(),
        take.duration_s(),
        rep.cues[0].cue.start_s,
        rep.cues[0].cue.end_s,
        output.display()
    ));
    Ok(report)
}
