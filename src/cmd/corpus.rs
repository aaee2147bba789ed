//! `expressd corpus`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Number of utterances (each spoken in every emotion; about 2 minutes per emotion at 40).
    #[arg(long, default_value_t = 40)]
    pub utterances: usize,
    /// Seed (the same seed writes the same corpus).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write into a folder that already holds files (a corpus there is overwritten).
    #[arg(long)]
    pub force: bool,
    /// Marker layout: default (the performer's 102), animface (the 41 of the real facial
    /// capture), or head32.
    #[arg(long, default_value = "default")]
    pub layout: String,
    /// Also perform a range of motion to a cue sheet, with an actor's timing errors: rom/rom.c3d,
    /// rom/cues.csv, and the truth beside them (rom.weights.csv, holds.csv).
    #[arg(long)]
    pub rom: bool,
    /// The cue sheet to perform (default: `expressd rig rom`'s, all 52 shapes).
    #[arg(long, requires = "rom")]
    pub rom_cues: Option<PathBuf>,
    /// Shapes whose cues the performer misses (to see a fit report them).
    #[arg(long, requires = "rom", num_args = 1..)]
    pub skip_cue: Vec<String>,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        output,
        utterances,
        seed,
        force,
        rom,
        rom_cues,
        skip_cue,
        layout,
    } = a;
    let performer = expressd::performer::Performer::with_layout(seed, &layout)?;
    let mut report = Report::default();
    if utterances == 0 && !rom {
        return Err(expressd::Error::Usage(
            "--utterances must be at least 1 (or 0 with --rom, for the ROM alone)".into(),
        ));
    }
    for s in &skip_cue {
        if expressd::shapes::index(s).is_none() {
            return Err(expressd::Error::Usage(format!(
                "--skip-cue {s:?} is not an ARKit shape"
            )));
        }
    }
    let cues = match &rom_cues {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| expressd::Error::read(p, e))?;
            let c = expressd::rig::rom::read_cues(&text).map_err(|e| e.in_file(p))?;
            let len = c.last().map_or(0.0, |c| c.end_s) + 1.5;
            (c, len)
        }
        None => {
            let all: Vec<String> = expressd::shapes::ARKIT
                .iter()
                .map(|s| s.to_string())
                .collect();
            expressd::rig::rom::cue_sheet(&all, 1.5, 1.0)
        }
    };
    let occupied = std::fs::read_dir(&output).is_ok_and(|mut d| d.next().is_some());
    if occupied && !force {
        return Err(expressd::Error::Usage(format!(
            "{} already holds files: choose an empty or new folder, or --force to write over it",
            output.display()
        )));
    }
    let t = std::time::Instant::now();
    let s = if utterances > 0 {
        expressd::performer::write_corpus_by(&output, utterances, &performer, true, true)?
    } else {
        expressd::performer::write_rig(&output, &performer)?;
        Default::default()
    };
    let per: Vec<String> = s
        .seconds
        .iter()
        .map(|(e, secs)| format!("{e} {secs:.1} s"))
        .collect();
    report.out.push(format!(
        "wrote {} takes ({} frames at 120 Hz, {} markers, layout {layout}) to {}: {} (in {:.1} s)",
        s.takes,
        s.frames,
        performer.face.markers.len(),
        output.display(),
        per.join(", "),
        t.elapsed().as_secs_f64()
    ));
    if rom {
        let t = std::time::Instant::now();
        let secs =
            expressd::performer::rom::write_rom(&output, &performer, &cues.0, cues.1, &skip_cue)?;
        report.out.push(format!(
            "wrote a range of motion of {} cues ({secs:.1} s) to {} (in {:.1} s)",
            cues.0.len() - 1,
            output.join("rom").join("rom.c3d").display(),
            t.elapsed().as_secs_f64()
        ));
    }
    Ok(report)
}
