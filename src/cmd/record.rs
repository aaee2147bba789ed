//! `expressd record`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// UDP address to listen on.
    #[arg(long)]
    pub listen: String,
    /// C3D file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// The stream's frame rate, Hz.
    #[arg(long, default_value_t = 120.0)]
    pub rate: f64,
    /// Input: mkf1, or natnet (labeled markers, named M<model>_<marker>). With --weights, the
    /// file's layout: csv, or livelinkface (the Live Link Face app's CSV).
    #[arg(long)]
    pub format: Option<String>,
    /// Record the blend-shape weights a sender sends (VMC OSC, or Live Link Face packets) to a
    /// CSV file, instead of markers to C3D.
    #[arg(long)]
    pub weights: bool,
    /// A range-of-motion cue sheet (from `expressd rig rom`): each cue is shown as the take
    /// reaches it (the next shape, a countdown, HOLD, rest), timed from the first frame.
    #[arg(long, conflicts_with = "weights")]
    pub cues: Option<PathBuf>,
    /// NatNet version of the stream.
    #[arg(long, default_value = "3.0")]
    pub natnet_version: String,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        listen,
        output,
        rate,
        format,
        natnet_version,
        weights,
        cues,
    } = a;
    let mut report = Report::default();
    if weights {
        return record_weights(listen, output, rate, format);
    }
    let fmt = match format.as_deref().unwrap_or("mkf1") {
        "mkf1" => expressd::live::record::RecordFormat::Mkf1,
        "natnet" => expressd::live::record::RecordFormat::NatNet(
            expressd::live::config::parse_version(&natnet_version).ok_or_else(|| {
                expressd::Error::Usage(format!("--natnet-version {natnet_version:?}"))
            })?,
        ),
        other => {
            return Err(expressd::Error::Usage(format!(
                "--format {other:?}: use mkf1 or natnet"
            )))
        }
    };
    if !(rate > 0.0 && rate.is_finite()) {
        return Err(expressd::Error::Usage(format!(
            "--rate {rate} must be positive"
        )));
    }
    let cues = match &cues {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| expressd::Error::read(p, e))?;
            Some(expressd::rig::rom::read_cues(&text).map_err(|e| e.in_file(p))?)
        }
        None => None,
    };
    let (sock, at, stop) = listen_until_stopped(&listen)?;
    eprintln!(
        "expressd: recording {at} to {} (Ctrl-C stops)",
        output.display()
    );
    let frames = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let prompter = cues.map(|c| {
        let (frames, stop) = (frames.clone(), stop.clone());
        std::thread::spawn(move || prompt(&c, rate, &frames, &stop))
    });
    let s = expressd::live::record::record_as(&sock, &output, rate, fmt, &stop, &frames);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let shown = prompter.and_then(|p| p.join().ok());
    let s = s?;
    if let Some((shown, all)) = shown {
        if shown < all {
            report.err.push(format!(
                "warning: the take stopped before its last {} of {all} cues: a fit needs the whole sheet",
                all - shown
            ));
        }
    }
    report.out.push(format!(
        "wrote {} frames to {} ({} received, {} gap frames left occluded, {} datagrams rejected)",
        s.frames,
        output.display(),
        s.received,
        s.gap_frames,
        s.bad
    ));
    Ok(report)
}

/// Opens the socket and the stop signal for a recording: SIGTERM and Ctrl-C end it cleanly,
/// and the handlers are in place before the caller says the recorder is listening.
fn listen_until_stopped(
    listen: &str,
) -> expressd::Result<(
    std::net::UdpSocket,
    std::net::SocketAddr,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
)> {
    let sock = std::net::UdpSocket::bind(listen)
        .map_err(|e| expressd::Error::Usage(format!("--listen {listen}: {e}")))?;
    let at = sock
        .local_addr()
        .map_err(|e| expressd::Error::Other(e.to_string()))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| expressd::Error::Other(e.to_string()))?;
    let stopped = {
        let _in = rt.enter();
        super::terminated()
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    std::thread::spawn(move || {
        rt.block_on(stopped);
        s2.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    Ok((sock, at, stop))
}

/// `record --weights`: what a sender sends, to CSV.
fn record_weights(
    listen: String,
    output: PathBuf,
    rate: f64,
    format: Option<String>,
) -> expressd::Result<Report> {
    use expressd::live::weights_record::WeightsFormat;
    let format = match format.as_deref().unwrap_or("csv") {
        "csv" => WeightsFormat::Csv,
        "livelinkface" => WeightsFormat::Livelinkface,
        other => {
            return Err(expressd::Error::Usage(format!(
                "--format {other:?}: with --weights, use csv or livelinkface"
            )))
        }
    };
    if !(rate > 0.0 && rate.is_finite()) {
        return Err(expressd::Error::Usage(format!(
            "--rate {rate} must be positive"
        )));
    }
    let (sock, at, stop) = listen_until_stopped(&listen)?;
    eprintln!(
        "expressd: recording the weights sent to {at} to {} (Ctrl-C stops)",
        output.display()
    );
    let s = expressd::live::weights_record::record_weights(&sock, &output, format, rate, &stop)?;
    let mut report = Report::default();
    report.out.push(format!(
        "wrote {} frames to {} ({} datagrams or frames not taken)",
        s.frames,
        output.display(),
        s.bad
    ));
    Ok(report)
}

/// Shows the cues to the actor as the take reaches them (one line each: the next shape and a
/// countdown, HOLD, rest), timed by the frames recorded. Returns (cues reached, cues).
fn prompt(
    cues: &[expressd::rig::rom::Cue],
    rate: f64,
    frames: &std::sync::atomic::AtomicUsize,
    stop: &std::sync::atomic::AtomicBool,
) -> (usize, usize) {
    use std::io::Write;
    use std::sync::atomic::Ordering::Relaxed;
    // Each moment to announce: (take time, text), in order.
    let mut marks: Vec<(f64, String, bool)> = Vec::new();
    for (i, c) in cues.iter().enumerate() {
        if c.shape == expressd::rig::rom::NEUTRAL {
            marks.push((
                0.0,
                format!(
                    "cue {i}: NEUTRAL: relax the face, look ahead ({:.1} s)",
                    c.end_s - c.start_s
                ),
                true,
            ));
        } else {
            for n in (1..=3).rev() {
                let t = c.start_s - n as f64;
                if t >= cues[i - 1].start_s - 1e-9 {
                    marks.push((t, format!("next: {} in {n}", c.shape), false));
                }
            }
            marks.push((
                c.start_s,
                format!("cue {i}: HOLD {} ({:.1} s)", c.shape, c.end_s - c.start_s),
                true,
            ));
        }
        marks.push((c.end_s, "rest".into(), false));
    }
    marks.sort_by(|a, b| a.0.total_cmp(&b.0));
    let all = cues.len();
    let (mut next, mut reached) = (0, 0);
    let mut err = std::io::stderr();
    if frames.load(Relaxed) == 0 {
        let _ = writeln!(err, "cues: waiting for the first frame");
    }
    while next < marks.len() && !stop.load(Relaxed) {
        let t = frames.load(Relaxed) as f64 / rate;
        while next < marks.len() && marks[next].0 <= t + 1e-9 && frames.load(Relaxed) > 0 {
            let (at, text, cue) = &marks[next];
            if *cue {
                reached += 1;
            }
            let _ = writeln!(err, "{at:>7.1} s  {text}");
            next += 1;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    if next == marks.len() {
        let _ = writeln!(
            err,
            "cues: all {all} shown; stop the recording when the actor is done"
        );
    }
    (reached, all)
}
