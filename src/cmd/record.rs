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
    let (sock, at, stop) = listen_until_stopped(&listen)?;
    eprintln!(
        "expressd: recording {at} to {} (Ctrl-C stops)",
        output.display()
    );
    let s = expressd::live::record::record_as(&sock, &output, rate, fmt, &stop)?;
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
