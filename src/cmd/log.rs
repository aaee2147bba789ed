//! Standard error that never holds up the daemon. Every log line (the library's `tracing`
//! events, the closing lines) goes to a thread of its own, `expressd-log`, through a bounded
//! queue: a terminal paused with Ctrl-S, a pager not read, or a journald slow to take lines
//! would otherwise stop the runtime thread in its write, and with it the reading of every
//! actor's input and control (the synthesis went on, on held and then neutral frames). A line
//! that finds the queue full is dropped and counted, and the count is said on standard error as
//! soon as it takes lines again.

use crossbeam_channel::{bounded, Sender, TrySendError};
use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Lines held while standard error takes none: with status lines every 5 s, eight minutes of
/// a stage of ten actors, 25 s of one of 200 (about 400 KB; each line is its own allocation,
/// on the runtime's side, never the synthesis').
const QUEUE: usize = 1024;

/// What the thread is given: a line; how many lines were dropped here (where they would have
/// been); a request to say when everything before it is written.
enum Msg {
    Line(Vec<u8>),
    Dropped(u64),
    Flush(Sender<()>),
}

/// The sending side: the `tracing` writer and the closing lines.
#[derive(Clone)]
pub struct Log {
    tx: Sender<Msg>,
    /// Lines dropped and not yet said.
    dropped: Arc<AtomicU64>,
}

/// Starts the writer thread (on standard error).
pub fn start() -> Log {
    start_on(Box::new(std::io::stderr()))
}

fn start_on(mut out: Box<dyn Write + Send>) -> Log {
    let (tx, rx) = bounded::<Msg>(QUEUE);
    let spawned = std::thread::Builder::new()
        .name("expressd-log".into())
        .spawn(move || {
            for m in rx {
                let _ = match m {
                    Msg::Line(l) => out.write_all(&l),
                    Msg::Dropped(n) => writeln!(
                        out,
                        "expressd: {n} log line(s) dropped: standard error was not taking them (the daemon went on)"
                    ),
                    Msg::Flush(written) => {
                        let r = out.flush();
                        let _ = written.try_send(());
                        r
                    }
                };
            }
        });
    // No thread: its end of the queue is gone, and every line is dropped (and counted, where
    // nobody can read it: standard error was not there to start a writer on).
    let _ = spawned;
    Log {
        tx,
        dropped: Arc::new(AtomicU64::new(0)),
    }
}

impl Log {
    /// Queues `m` without waiting, after the count of lines dropped before it; with no room,
    /// counts it dropped.
    fn send(&self, m: Msg) {
        let n = self.dropped.swap(0, Ordering::Relaxed);
        if n > 0 {
            if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
                self.tx.try_send(Msg::Dropped(n))
            {
                self.dropped.fetch_add(n + 1, Ordering::Relaxed);
                return;
            }
        }
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = self.tx.try_send(m) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Queues `m`, waiting for room until `end`, after the count of lines dropped before it.
    fn put(&self, m: Msg, end: Instant) -> bool {
        let n = self.dropped.swap(0, Ordering::Relaxed);
        let left = || end.saturating_duration_since(Instant::now());
        if n > 0 && self.tx.send_timeout(Msg::Dropped(n), left()).is_err() {
            self.dropped.fetch_add(n, Ordering::Relaxed);
            return false;
        }
        self.tx.send_timeout(m, left()).is_ok()
    }

    /// Queues these last lines, then waits up to `within` for everything queued to be written
    /// (and the count of any lines dropped). Standard error still taking nothing by then:
    /// returns false, and the process may exit without them (a daemon asked to stop is not
    /// held up by its log).
    pub fn finish(&self, last: &[String], within: Duration) -> bool {
        let end = Instant::now() + within;
        for l in last {
            let mut b = l.as_bytes().to_vec();
            b.push(b'\n');
            if !self.put(Msg::Line(b), end) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        let (written_tx, written) = bounded::<()>(1);
        self.put(Msg::Flush(written_tx), end)
            && written
                .recv_timeout(end.saturating_duration_since(Instant::now()))
                .is_ok()
    }
}

impl Write for Log {
    /// The formatter writes each event as one buffer (a whole line).
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.send(Msg::Line(buf.to_vec()));
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Log {
    type Writer = Log;

    fn make_writer(&'a self) -> Log {
        self.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// Standard error that takes nothing until `open` is sent, then everything.
    struct Gate {
        /// Told when the first write has begun (and waits).
        entered: Sender<()>,
        open: crossbeam_channel::Receiver<()>,
        opened: bool,
        got: Arc<Mutex<Vec<u8>>>,
    }

    impl Write for Gate {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            if !self.opened {
                let _ = self.entered.send(());
                let _ = self.open.recv();
                self.opened = true;
            }
            self.got.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn lines_a_stuck_stderr_cannot_take_are_dropped_counted_and_said_once_it_takes_them() {
        let (open_tx, open) = bounded(1);
        let (entered, writing) = bounded(1);
        let got = Arc::new(Mutex::new(Vec::new()));
        let mut log = start_on(Box::new(Gate {
            entered,
            open,
            opened: false,
            got: Arc::clone(&got),
        }));
        // The thread holds the first line in its write; the queue then takes QUEUE more.
        let n = QUEUE + 500;
        log.write_all(b"line 0\n").unwrap();
        writing.recv().unwrap();
        let t0 = Instant::now();
        for k in 1..n {
            log.write_all(format!("line {k}\n").as_bytes()).unwrap();
        }
        // No line waited for the stuck write (a generous bound: a blocked write is forever).
        assert!(t0.elapsed() < Duration::from_secs(5));
        // Stuck: the closing lines cannot be written, and finish gives up when told.
        let t1 = Instant::now();
        assert!(!log.finish(&["last".into()], Duration::from_millis(100)));
        assert!(t1.elapsed() < Duration::from_secs(2));
        open_tx.send(()).unwrap();
        // Unstuck: a second finish writes its line and returns once everything is out.
        assert!(log.finish(&["after".into()], Duration::from_secs(10)));
        let text = String::from_utf8(got.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        // Every line that found room, in order, then the count of the rest, then the new one.
        let kept = lines.iter().filter(|l| l.starts_with("line ")).count();
        assert_eq!(kept, QUEUE + 1);
        for (k, l) in lines[..kept].iter().enumerate() {
            assert_eq!(*l, format!("line {k}"));
        }
        let dropped = n - kept + 1; // and "last", with no room
        assert_eq!(
            lines[kept],
            format!(
                "expressd: {dropped} log line(s) dropped: standard error was not taking them (the daemon went on)"
            )
        );
        assert_eq!(&lines[kept + 1..], ["after"]);
        // After that, a line goes straight through, with no count before it.
        log.write_all(b"one more\n").unwrap();
        assert!(log.finish(&[], Duration::from_secs(10)));
        assert!(String::from_utf8(got.lock().unwrap().clone())
            .unwrap()
            .ends_with("after\none more\n"));
    }
}
