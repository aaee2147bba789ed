//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared/data/<sub>` when it exists; otherwise prints why the test is skipped.
pub fn shared(sub: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(sub);
    if p.exists() {
        Some(p)
    } else {
        eprintln!(
            "skipped: {} is absent (the shared test data is not beside this checkout)",
            p.display()
        );
        None
    }
}

/// Parses a JSON file.
pub fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The real daemon running on its own runtime, for black-box tests.
pub struct Daemon {
    /// The runtime it runs on.
    pub rt: tokio::runtime::Runtime,
    /// Where it listens.
    pub bound: expressd::live::daemon::Bound,
    handle: tokio::task::JoinHandle<expressd::Result<expressd::live::daemon::Summary>>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl Daemon {
    /// Starts `serve` with this configuration and these assets; the daemon's error if it does not start.
    pub fn start(
        cfg: expressd::live::config::Config,
        assets: Option<(Option<expressd::model::Model>, expressd::rig::Rig)>,
    ) -> Result<Daemon, expressd::Error> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = expressd::live::daemon::ServeOptions {
            ready: Some(ready_tx),
            assets,
            ..Default::default()
        };
        let handle = rt.spawn(expressd::live::daemon::serve(
            cfg,
            async {
                let _ = stop_rx.await;
            },
            opts,
        ));
        match rt.block_on(ready_rx) {
            Ok(bound) => Ok(Daemon {
                rt,
                bound,
                handle,
                stop,
            }),
            Err(_) => Err(rt.block_on(handle).unwrap().unwrap_err()),
        }
    }

    /// Stops it and returns what it did.
    pub fn stop(self) -> expressd::live::daemon::Summary {
        self.stop.send(()).unwrap();
        self.rt.block_on(self.handle).unwrap().unwrap()
    }
}
