//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

pub mod ws;

/// `../shared/data/<sub>` when it exists; otherwise prints why the test is skipped.
pub fn shared(sub: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(sub);
    if p.exists() {
        Some(p)
    } else {
        assert!(
            std::env::var("EXPRESSD_REQUIRE_SHARED_DATA").as_deref() != Ok("1"),
            "{} is required (EXPRESSD_REQUIRE_SHARED_DATA=1) but absent",
            p.display()
        );
        skip(&format!(
            "{} is absent (the shared test data is not beside this checkout)",
            p.display()
        ));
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
        mut cfg: expressd::live::config::Config,
        assets: Option<(Option<expressd::model::Model>, expressd::rig::Rig)>,
    ) -> Result<Daemon, expressd::Error> {
        // State is kept only where a test names the folder.
        if cfg.state.dir.is_none() {
            cfg.state.keep = false;
        }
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

/// Whether an outside program the test drives is on the PATH. Without it the test is skipped,
/// saying so in one line, unless `EXPRESSD_REQUIRE_INTEROP=1` (as CI sets), where that fails.
pub fn tool(name: &str) -> bool {
    let found = std::process::Command::new("sh")
        .args(["-c", &format!("command -v {name}")])
        .stdout(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !found {
        assert!(
            std::env::var("EXPRESSD_REQUIRE_INTEROP").as_deref() != Ok("1"),
            "{name} is required (EXPRESSD_REQUIRE_INTEROP=1) but not on the PATH"
        );
        skip(&format!("{name} is not installed"));
    }
    found
}

/// Daemon tests share the machine's two cores: one at a time within a test binary.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A small corpus's model and rig, and a neutral take, as files (made once per test binary).
pub struct StageAssets {
    _dir: tempfile::TempDir,
    /// The model file.
    pub model: PathBuf,
    /// The rig file.
    pub rig: PathBuf,
    /// A neutral take (C3D).
    pub take: PathBuf,
    /// Its first frame held for 4 s (C3D): a still face, whose neutral solve is constant.
    pub still: PathBuf,
    /// The neutral take itself.
    pub neutral: expressd::formats::Take,
    /// The rig's shape names.
    pub shapes: Vec<String>,
    /// The rig's marker labels.
    pub markers: Vec<String>,
}

impl StageAssets {
    /// The assets, made on first use.
    pub fn get() -> &'static StageAssets {
        static A: std::sync::OnceLock<StageAssets> = std::sync::OnceLock::new();
        A.get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let corpus = dir.path().join("corpus");
            expressd::performer::write_corpus_with(&corpus, 12, 13, false, false).unwrap();
            let model = expressd::analysis::analyze(&corpus, &Default::default())
                .unwrap()
                .model;
            let rig = expressd::rig::Rig::load(&corpus.join("rig.json")).unwrap();
            let m = dir.path().join("model.json");
            model.save(&m).unwrap();
            let take = corpus.join("neutral/utt003.c3d");
            let t = expressd::formats::read_c3d_file(&take).unwrap().take;
            let mut held = expressd::formats::Take::new(t.labels.clone(), t.rate_hz, 480);
            for k in 0..480 {
                held.frame_mut(k).copy_from_slice(t.frame(0));
            }
            let still = dir.path().join("still.c3d");
            expressd::formats::write_c3d_file(&still, &held).unwrap();
            StageAssets {
                still,
                neutral: t,
                model: m,
                rig: corpus.join("rig.json"),
                take,
                shapes: rig.shapes.clone(),
                markers: rig.markers.clone(),
                _dir: dir,
            }
        })
    }

    /// The index of a shape of the rig.
    pub fn shape(&self, name: &str) -> usize {
        self.shapes.iter().position(|s| s == name).unwrap()
    }
}

/// The real `expressd serve` process on a configuration file, its stderr read line by line.
pub struct Served {
    /// The process.
    pub child: std::process::Child,
    /// Where it takes marker frames (from its start line).
    pub input: std::net::SocketAddr,
    /// The configuration file.
    pub config: PathBuf,
    lines: std::sync::mpsc::Receiver<String>,
    /// Every stderr line so far.
    pub log: Vec<String>,
    cursor: usize,
    _dir: tempfile::TempDir,
}

/// The configuration `Served` starts from: sections to lines, extra lines appended per section.
pub fn stage_config(
    a: &StageAssets,
    osc_port: u16,
    status_s: f64,
    extra: &[(&str, &str)],
) -> String {
    let mut sections: Vec<(String, Vec<String>)> = vec![
        ("input".into(), vec!["bind = \"127.0.0.1:0\"".into()]),
        (
            "model".into(),
            vec![format!("path = {:?}", a.model.to_str().unwrap())],
        ),
        (
            "rig".into(),
            vec![format!("path = {:?}", a.rig.to_str().unwrap())],
        ),
        ("control".into(), vec!["listen = \"\"".into()]),
        (
            "output".into(),
            vec![format!("targets = [\"127.0.0.1:{osc_port}\"]")],
        ),
        (
            "log".into(),
            vec![format!("status_interval_s = {status_s:?}")],
        ),
    ];
    for (s, lines) in extra {
        let i = match sections.iter().position(|(n, _)| n == s) {
            Some(i) => i,
            None => {
                sections.push((s.to_string(), Vec::new()));
                sections.len() - 1
            }
        };
        sections[i].1.extend(lines.lines().map(|l| l.to_string()));
    }
    let mut text = String::new();
    for (s, lines) in sections {
        // A later line for the same key wins: drop the earlier one.
        let mut kept: Vec<String> = Vec::new();
        for l in lines {
            let key = l.split('=').next().unwrap_or("").trim().to_string();
            kept.retain(|k| k.split('=').next().unwrap_or("").trim() != key);
            kept.push(l);
        }
        text += &format!("[{s}]\n{}\n", kept.join("\n"));
    }
    text
}

impl Served {
    /// Starts the daemon on [`stage_config`] and waits for its start line.
    pub fn start(
        a: &StageAssets,
        osc: &std::net::UdpSocket,
        status_s: f64,
        extra: &[(&str, &str)],
    ) -> Served {
        let text = stage_config(a, osc.local_addr().unwrap().port(), status_s, extra);
        Served::start_text(&text, &[])
    }

    /// Starts the daemon on this configuration text, with these environment variables.
    pub fn start_text(text: &str, env: &[(&str, &str)]) -> Served {
        use std::io::BufRead;
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("expressd.toml");
        std::fs::write(&config, text).unwrap();
        let mut child = std::process::Command::new(bin())
            .args(["serve", "--config"])
            .arg(&config)
            // Each daemon keeps its actors' state in a folder of its own (a test that restarts
            // one names the folder in `env` or in the configuration).
            .env("STATE_DIRECTORY", dir.path().join("state"))
            .envs(env.iter().copied())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines() {
                let Ok(l) = l else { break };
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let mut s = Served {
            child,
            input: "0.0.0.0:0".parse().unwrap(),
            config,
            lines,
            log: Vec::new(),
            cursor: 0,
            _dir: dir,
        };
        let start = s
            .wait_line(
                |l| l.starts_with("expressd: listening"),
                std::time::Duration::from_secs(60),
            )
            .unwrap_or_else(|| panic!("no start line: {}", s.log.join("\n")));
        // "expressd: listening for mkf1 on 127.0.0.1:PORT, ..." (a Vicon TCP client listens
        // on no input port: "listening for vicon from server ...").
        if let Some(addr) = start
            .split_once(" on ")
            .and_then(|(_, r)| r.split([',', ' ']).next())
            .and_then(|a| a.parse().ok())
        {
            s.input = addr;
        }
        // Later waits see the lines from the start on.
        s.cursor = 0;
        s
    }

    /// The next stderr line (after the last one a wait returned, or the last drain) that
    /// `pred` accepts, within `within`.
    pub fn wait_line(
        &mut self,
        pred: impl Fn(&str) -> bool,
        within: std::time::Duration,
    ) -> Option<String> {
        let end = std::time::Instant::now() + within;
        loop {
            while self.cursor < self.log.len() {
                self.cursor += 1;
                if pred(&self.log[self.cursor - 1]) {
                    return Some(self.log[self.cursor - 1].clone());
                }
            }
            let left = end.checked_duration_since(std::time::Instant::now())?;
            match self.lines.recv_timeout(left) {
                Ok(l) => self.log.push(l),
                Err(_) => return None,
            }
        }
    }

    /// Reads the lines printed so far, without waiting: later waits see only newer ones.
    pub fn drain(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            self.log.push(l);
        }
        self.cursor = self.log.len();
    }

    /// Writes `text` as the daemon's configuration and reloads it ([`Served::hup`]).
    pub fn reload(&mut self, text: &str) -> String {
        std::fs::write(&self.config, text).unwrap();
        self.hup()
    }

    /// SIGHUP, and the reload's line (within 10 s; without one the test fails with the log).
    pub fn hup(&mut self) -> String {
        self.drain();
        self.signal("HUP");
        self.wait_line(
            |l| l.contains("reloaded"),
            std::time::Duration::from_secs(10),
        )
        .unwrap_or_else(|| panic!("SIGHUP: no reload said: {}", self.log.join("\n")))
    }

    /// Sends a signal to the daemon.
    pub fn signal(&self, sig: &str) {
        let ok = std::process::Command::new("kill")
            .args([&format!("-{sig}"), &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{sig}");
    }

    /// `expressd replay TAKE --loop` into the daemon, killed when dropped.
    pub fn replay_loop(&self, take: &std::path::Path) -> Kill {
        Kill(
            std::process::Command::new(bin())
                .arg("replay")
                .arg(take)
                .args(["--to", &self.input.to_string(), "--loop"])
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap(),
        )
    }

    /// How many times the daemon's thread `name` has gone to sleep and woken (its voluntary
    /// context switches).
    pub fn thread_wakes(&self, name: &str) -> u64 {
        let pid = self.child.id();
        for e in std::fs::read_dir(format!("/proc/{pid}/task"))
            .unwrap()
            .flatten()
        {
            let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
            if comm.trim() == name {
                let status = std::fs::read_to_string(e.path().join("status")).unwrap();
                return status
                    .lines()
                    .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
                    .and_then(|v| v.trim().parse().ok())
                    .unwrap();
            }
        }
        panic!("no thread {name}");
    }

    /// SIGTERM, the exit status checked, and the whole log.
    pub fn stop(mut self) -> String {
        self.signal("TERM");
        let status = self.child.wait().unwrap();
        while let Ok(l) = self.lines.recv_timeout(std::time::Duration::from_secs(5)) {
            self.log.push(l);
        }
        let log = self.log.join("\n");
        assert!(status.success(), "exit {status}: {log}");
        log
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The VMC frames (each frame's weights in order) received until `until`; a frame whose start
/// was missed is skipped.
pub fn collect_vmc(
    sock: &std::net::UdpSocket,
    until: std::time::Instant,
    shapes: usize,
) -> Vec<Vec<f32>> {
    sock.set_read_timeout(Some(std::time::Duration::from_millis(20)))
        .unwrap();
    let mut frames = Vec::new();
    let mut cur: Vec<f32> = Vec::new();
    let mut buf = vec![0u8; 65_536];
    while std::time::Instant::now() < until {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        for m in osc_messages(&buf[..n]) {
            match m.addr.as_str() {
                "/VMC/Ext/Blend/Val" => {
                    if let Some(rosc::OscType::Float(v)) = m.args.get(1) {
                        cur.push(*v);
                    }
                }
                "/VMC/Ext/Blend/Apply" => {
                    let w = std::mem::take(&mut cur);
                    if w.len() == shapes {
                        frames.push(w);
                    }
                }
                _ => {}
            }
        }
    }
    frames
}

/// A helper process (a sender, socat) that is killed and reaped when the test is done with it,
/// or when the test fails.
pub struct Kill(pub std::process::Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The `expressd` binary the black-box tests run: this build's, or `EXPRESSD_TEST_BIN` (to run
/// the same tests against another build, an earlier one say).
pub fn bin() -> PathBuf {
    std::env::var_os("EXPRESSD_TEST_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_expressd")))
}

/// Runs a command to its end, as `Command::output` does, but kills it and fails the test if it
/// is still running after `secs` (a daemon that should have refused to start).
/// `expressd ARGS` run in `dir`: its exit code, standard output and standard error.
pub fn run_in(dir: &std::path::Path, args: &[&str]) -> (Option<i32>, String, String) {
    let o = std::process::Command::new(bin())
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

pub fn output_within(cmd: &mut std::process::Command, secs: f64) -> std::process::Output {
    use std::process::Stdio;
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let id = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(std::time::Duration::from_secs_f64(secs)) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            let _ = std::process::Command::new("kill")
                .args(["-KILL", &id.to_string()])
                .status();
            panic!("still running after {secs} s: {cmd:?}");
        }
    }
}

/// `expressd replay TAKE --format vicon` on a port of its own: the server and its address.
pub fn vicon_server(take: &std::path::Path, extra: &[&str]) -> (Kill, String) {
    use std::io::BufRead;
    let mut server = Kill(
        std::process::Command::new(bin())
            .arg("replay")
            .arg(take)
            .args(["--format", "vicon", "--to", "127.0.0.1:0"])
            .args(extra)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut err = std::io::BufReader::new(server.0.stderr.take().unwrap());
    let mut line = String::new();
    err.read_line(&mut line).unwrap();
    // "expressd: serving T as Vicon DataStream subject "Face" on 127.0.0.1:PORT (waiting ...)"
    let at = line
        .split(" on ")
        .last()
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or_else(|| panic!("{line}"))
        .to_string();
    (server, at)
}

/// Says that (part of) a test was skipped, in one line the user sees: written to stderr
/// directly, which the test harness does not capture (`eprintln!` it would hide).
pub fn skip(why: &str) {
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr().lock(),
        "skipped: {why} (in {})",
        std::thread::current().name().unwrap_or("a test")
    );
}

/// Whether python3 can import these modules (comma-separated); its error output is kept out
/// of the test's. Without them the caller skips, saying so, unless `EXPRESSD_REQUIRE_INTEROP=1`
/// (as CI sets), where that fails.
pub fn python_has(modules: &str) -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var("EXPRESSD_REQUIRE_INTEROP").as_deref() != Ok("1"),
            "python module(s) {modules} are required (EXPRESSD_REQUIRE_INTEROP=1) but not importable"
        );
        skip(&format!(
            "python module {modules} missing (tools/interop.sh installs it)"
        ));
    }
    ok
}

/// The messages of one OSC datagram, bundles opened, in order.
pub fn osc_messages(d: &[u8]) -> Vec<rosc::OscMessage> {
    let (_, p) = rosc::decoder::decode_udp(d).expect("valid OSC");
    let mut stack = vec![p];
    let mut msgs = Vec::new();
    while let Some(p) = stack.pop() {
        match p {
            rosc::OscPacket::Bundle(b) => stack.extend(b.content.into_iter().rev()),
            rosc::OscPacket::Message(m) => msgs.push(m),
        }
    }
    msgs
}

/// A number in the daemon's stop line: `... 123 <what>,` (`what` is "frames in", "late", ...).
pub fn stopped_count(log: &str, what: &str) -> u64 {
    let line = log
        .lines()
        .find(|l| l.contains("expressd: stopped:"))
        .unwrap_or_else(|| panic!("no stop line: {log}"));
    let at = line
        .find(what)
        .unwrap_or_else(|| panic!("{what:?} not in {line}"));
    line[..at]
        .trim_end()
        .rsplit([' ', ':'])
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|_| panic!("{what:?} in {line}"))
}

/// One HTTP/1.1 request; (status, body).
pub fn http(
    to: std::net::SocketAddr,
    method: &str,
    path: &str,
    headers: &str,
    body: &str,
) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(to).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {to}\r\nConnection: close\r\nContent-Length: {}\r\nContent-Type: application/json\r\n{headers}\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let status = out.split(' ').nth(1).unwrap().parse().unwrap();
    let body = out
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

/// The monitor's address from its line ("monitor on http://ADDR/"), read already or to come.
pub fn monitor_addr(d: &mut Served) -> std::net::SocketAddr {
    let said = |l: &str| l.contains("monitor on http://");
    let l = match d.log.iter().find(|l| said(l)).cloned() {
        Some(l) => l,
        None => d
            .wait_line(said, std::time::Duration::from_secs(5))
            .unwrap_or_else(|| panic!("no monitor line: {}", d.log.join("\n"))),
    };
    l.split("http://")
        .nth(1)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// The control address from the start line ("OSC control on 127.0.0.1:PORT").
pub fn control_addr(d: &Served) -> std::net::SocketAddr {
    let l = d
        .log
        .iter()
        .find(|l| l.contains("OSC control on "))
        .unwrap_or_else(|| panic!("no control line: {}", d.log.join("\n")));
    l.split("OSC control on ")
        .nth(1)
        .and_then(|r| r.split([';', ',', ' ']).next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no control address in {l}"))
}

/// A socat pty pair linked at `dev` (the daemon's serial device) and `feed` (the test's end),
/// once both links exist.
pub fn pty_pair(dev: &std::path::Path, feed: &std::path::Path) -> Kill {
    let k = Kill(
        std::process::Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", dev.display()))
            .arg(format!("pty,raw,echo=0,link={}", feed.display()))
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let t0 = std::time::Instant::now();
    while !(dev.exists() && feed.exists()) {
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(5),
            "socat made no pty pair"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    k
}
