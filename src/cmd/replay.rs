//! `expressd replay`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The take (C3D).
    pub take: PathBuf,
    /// Destination HOST:PORT (with --format vicon, the address the server listens on).
    #[arg(long)]
    pub to: String,
    /// Playback speed.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Start again at the end.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Stream id.
    #[arg(long, default_value_t = 0)]
    pub stream_id: u32,
    /// Fraction of frames not sent (for tests).
    #[arg(long, default_value_t = 0.0)]
    pub loss: f64,
    /// Random extra delay per frame, up to this many ms (for tests).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_ms: f64,
    /// Wire format: mkf1, natnet (NatNet 3.0 FrameOfData, labeled markers) or vicon (serve
    /// the take as a Vicon DataStream server on --to).
    #[arg(long, default_value = "mkf1")]
    pub format: String,
    /// Subject name: with --format vicon, the subject served (default Face); with --format
    /// natnet, the asset (marker set) the markers are also sent under, as Motive sends an
    /// asset's markers (default: none, labeled markers only).
    #[arg(long)]
    pub subject: Option<String>,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        take,
        to,
        speed,
        looping,
        stream_id,
        loss,
        jitter_ms,
        format,
        subject,
    } = a;
    let mut report = Report::default();
    let natnet = match format.as_str() {
        "mkf1" => false,
        "natnet" => true,
        "vicon" => {
            let subject = subject.unwrap_or_else(|| "Face".into());
            let t = expressd::formats::read_c3d_file(&take)?.take;
            let listener = std::net::TcpListener::bind(&to)
                .map_err(|e| expressd::Error::Usage(format!("--to {to}: {e}")))?;
            let at = listener
                .local_addr()
                .map_err(|e| expressd::Error::Other(e.to_string()))?;
            eprintln!(
                "expressd: serving {} as Vicon DataStream subject {subject:?} on {at} (waiting for a client)",
                take.display()
            );
            let opts = expressd::live::vicon_server::ServerOptions {
                subject,
                looping,
                speed,
                ..Default::default()
            };
            let stop = std::sync::atomic::AtomicBool::new(false);
            let n = expressd::live::vicon_server::serve(listener, &t, &opts, &stop)
                .map_err(|e| expressd::Error::Other(format!("Vicon server on {at}: {e}")))?;
            report.out.push(format!(
                "sent {n} frames of {} as a Vicon DataStream server on {at}",
                take.display()
            ));
            return Ok(report);
        }
        other => {
            return Err(expressd::Error::Usage(format!(
                "--format {other:?}: use mkf1, natnet or vicon"
            )))
        }
    };
    let t = expressd::formats::read_c3d_file(&take)?.take;
    let to = std::net::ToSocketAddrs::to_socket_addrs(&to)
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| expressd::Error::Usage(format!("--to {to:?} is not HOST:PORT")))?;
    let opts = expressd::live::replay::ReplayOptions {
        to,
        speed,
        looping,
        stream_id,
        loss,
        jitter_ms,
        seed: 1,
        natnet,
        asset: subject.filter(|_| natnet),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let n = expressd::live::replay::replay(&t, &opts, &stop)?;
    report
        .out
        .push(format!("sent {n} frames of {} to {to}", take.display()));
    Ok(report)
}
