//! MIDI faders and pads (SPEC section 13): Linux raw MIDI (`/dev/snd/midiC1D0`, a character
//! device read byte by byte, so no ALSA library is needed), control change and note messages
//! with running status, system real-time bytes (clock, active sensing) and SysEx skipped;
//! a mapping file says what each control moves; soft takeover keeps a fader from jumping a
//! value another control surface set; an unplugged device is held and reopened with backoff,
//! as the serial fader is. It talks to the synthesis threads through the same bounded
//! control channel as OSC control.

use super::actors::{ActorView, Roster};
use super::control::{self, Controls};
use super::osc::Control;
use super::stats::Stats;
use crate::error::ParseError;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A channel message that can move something.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// Control change: channel (1-16), controller, value (0-127).
    Cc(u8, u8, u8),
    /// Note on with a velocity above 0: channel, note, velocity.
    NoteOn(u8, u8, u8),
    /// Note off (or note on at velocity 0): channel, note.
    NoteOff(u8, u8),
}

/// A MIDI byte-stream parser: running status, real-time bytes anywhere, SysEx and system
/// common messages skipped.
#[derive(Debug, Clone, Default)]
pub struct Parser {
    status: Option<u8>,
    data: [u8; 2],
    have: usize,
    sysex: bool,
    /// Data bytes of a system common message still to skip.
    skip: usize,
    /// Data bytes that belonged to no message (no status yet), so were dropped.
    pub stray: u64,
}

impl Parser {
    /// A parser that has seen nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes one byte; a complete channel message that moves something comes out.
    pub fn push(&mut self, b: u8) -> Option<Event> {
        match b {
            // Real-time (clock, start, stop, active sensing, reset): anywhere, changes nothing.
            0xF8..=0xFF => None,
            0xF0 => {
                self.sysex = true;
                self.status = None;
                None
            }
            0xF7 => {
                self.sysex = false;
                None
            }
            0xF1..=0xF6 => {
                // System common: cancels running status; its data bytes are skipped.
                self.sysex = false;
                self.status = None;
                self.skip = match b {
                    0xF1 | 0xF3 => 1,
                    0xF2 => 2,
                    _ => 0,
                };
                None
            }
            0x80..=0xEF => {
                self.sysex = false;
                self.skip = 0;
                self.status = Some(b);
                self.have = 0;
                None
            }
            _ => {
                if self.sysex {
                    return None;
                }
                if self.skip > 0 {
                    self.skip -= 1;
                    return None;
                }
                let Some(s) = self.status else {
                    self.stray += 1;
                    return None;
                };
                self.data[self.have] = b;
                self.have += 1;
                let needed = if matches!(s >> 4, 0xC | 0xD) { 1 } else { 2 };
                if self.have < needed {
                    return None;
                }
                self.have = 0;
                let ch = (s & 0x0F) + 1;
                let [d1, d2] = self.data;
                match s >> 4 {
                    0x8 => Some(Event::NoteOff(ch, d1)),
                    0x9 if d2 == 0 => Some(Event::NoteOff(ch, d1)),
                    0x9 => Some(Event::NoteOn(ch, d1, d2)),
                    0xB => Some(Event::Cc(ch, d1, d2)),
                    _ => None,
                }
            }
        }
    }
}

/// What a mapped control moves.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    /// Every actor's current emotion's intensity.
    Intensity,
    /// One actor's intensity.
    Actor(String),
    /// One emotion's intensity, every actor.
    Mix(String),
    /// Switch every actor to this emotion (a note).
    Expression(String),
    /// Take every actor's current pose as neutral (a note).
    Calibrate,
}

/// One mapping line.
#[derive(Debug, Clone, PartialEq)]
pub struct Mapping {
    /// A note rather than a control change.
    pub note: bool,
    /// Channel 1-16; none = any.
    pub channel: Option<u8>,
    /// Controller or note number.
    pub number: u8,
    /// What it moves.
    pub target: Target,
    /// Line in the map file (0 = built in).
    pub line: usize,
}

/// The mapping without a file: control change 7 (channel volume, what a fader usually
/// sends) on any channel is the intensity.
pub fn default_map() -> Vec<Mapping> {
    vec![Mapping {
        note: false,
        channel: None,
        number: 7,
        target: Target::Intensity,
        line: 0,
    }]
}

/// Parses a map file: lines `cc CH NUM = intensity | ACTOR | mix EMOTION` and
/// `note CH NUM = expression EMOTION | calibrate` (CH 1-16 or `*`, NUM 0-127; blank lines and
/// `#` comments skipped).
pub fn parse_map(text: &str) -> Result<Vec<Mapping>, ParseError> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let l = raw.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        let place = format!("line {}", i + 1);
        let bad = |what: String| ParseError::new(place.clone(), what);
        let (lhs, rhs) = l.split_once('=').ok_or_else(|| {
            bad(format!(
                "expected `cc CH NUM = TARGET` or `note CH NUM = TARGET`; found {l:?}"
            ))
        })?;
        let w: Vec<&str> = lhs.split_whitespace().collect();
        let [kind, ch, num] = w[..] else {
            return Err(bad(format!(
                "expected `cc CH NUM` or `note CH NUM` before '='; found {:?}",
                lhs.trim()
            )));
        };
        let note = match kind {
            "cc" => false,
            "note" => true,
            k => return Err(bad(format!("{k:?} is neither cc nor note"))),
        };
        let channel = match ch {
            "*" => None,
            c => Some(
                c.parse::<u8>()
                    .ok()
                    .filter(|c| (1..=16).contains(c))
                    .ok_or_else(|| bad(format!("channel {c:?} is not 1-16 or *")))?,
            ),
        };
        let number = num
            .parse::<u8>()
            .ok()
            .filter(|n| *n <= 127)
            .ok_or_else(|| bad(format!("{num:?} is not a number 0-127")))?;
        let t: Vec<&str> = rhs.split_whitespace().collect();
        let target = match (note, &t[..]) {
            (false, ["intensity"]) => Target::Intensity,
            (false, ["mix", e]) => Target::Mix(e.to_string()),
            (false, [a])
                if super::config::valid_name(a)
                    && !matches!(*a, "mix" | "expression" | "calibrate") =>
            {
                Target::Actor(a.to_string())
            }
            (true, ["expression", e]) => Target::Expression(e.to_string()),
            (true, ["calibrate"]) => Target::Calibrate,
            (false, _) => {
                return Err(bad(format!(
                "a control change moves `intensity`, an actor's name or `mix EMOTION`; found {:?}",
                rhs.trim()
            )))
            }
            (true, _) => {
                return Err(bad(format!(
                    "a note means `expression EMOTION` or `calibrate`; found {:?}",
                    rhs.trim()
                )))
            }
        };
        out.push(Mapping {
            note,
            channel,
            number,
            target,
            line: i + 1,
        });
    }
    Ok(out)
}

/// Checks a mapping against the stage: every actor and emotion it names exists.
pub(crate) fn check_map(map: &[Mapping], roster: &[Arc<ActorView>]) -> Result<(), String> {
    for m in map {
        let at = if m.line == 0 {
            String::new()
        } else {
            format!("line {}: ", m.line)
        };
        match &m.target {
            Target::Actor(a) if !roster.iter().any(|v| v.name() == a) => {
                let names: Vec<&str> = roster.iter().map(|v| v.name()).collect();
                return Err(format!(
                    "{at}{a:?} is no actor on the stage (it has {})",
                    names.join(", ")
                ));
            }
            Target::Mix(e) | Target::Expression(e)
                if !roster.iter().any(|v| v.emotions.iter().any(|x| x == e)) =>
            {
                return Err(format!("{at}{e:?} is no emotion of any actor's model"));
            }
            _ => {}
        }
    }
    Ok(())
}

/// Soft takeover of one fader: after another control surface moved the value, the fader acts
/// again only once it reaches (crosses) that value, so the value never jumps.
#[derive(Debug, Clone, Default)]
pub struct Takeover {
    engaged: bool,
    started: bool,
    last_fader: Option<f32>,
    /// The values this fader set last (and the value before its first): the synthesis thread
    /// publishes a value a tick after it takes it, so any of these may still be read back.
    mine: [Option<f32>; 8],
    next: usize,
}

impl Takeover {
    fn remember(&mut self, v: f32) {
        self.mine[self.next % self.mine.len()] = Some(v);
        self.next += 1;
    }

    /// The fader moved to `v`; the target's value is now `current`. Whether it acts.
    pub fn feed(&mut self, v: f32, current: Option<f32>) -> bool {
        const NEAR: f32 = 0.5 / 127.0;
        if !self.started {
            // The first message after start acts at once.
            self.started = true;
            self.engaged = true;
            if let Some(c) = current {
                self.remember(c);
            }
        } else if let Some(cur) = current {
            let mine = self.mine.iter().flatten().any(|m| (m - cur).abs() <= NEAR);
            if !mine {
                self.engaged = false;
            }
        }
        if !self.engaged {
            let cur = current.unwrap_or(v);
            let crossed = self
                .last_fader
                .is_some_and(|p| (p - cur) * (v - cur) <= 0.0);
            if crossed || (v - cur).abs() <= NEAR {
                self.engaged = true;
                // What others set is now the fader's to move.
                self.mine = Default::default();
                self.remember(cur);
            }
        }
        self.last_fader = Some(v);
        if self.engaged {
            self.remember(v);
        }
        self.engaged
    }
}

/// The value a target has now (the first actor it reaches), as the synthesis thread last
/// published it.
fn current(roster: &[Arc<ActorView>], t: &Target) -> Option<f32> {
    let value = |v: &ActorView, emotion: Option<usize>| {
        let (e, mix) = v.stats.mix(v.emotions.len());
        mix.get(emotion.unwrap_or(e)).copied()
    };
    match t {
        Target::Intensity => roster.first().and_then(|v| value(v, None)),
        Target::Actor(a) => roster
            .iter()
            .find(|v| v.name() == a)
            .and_then(|v| value(v, None)),
        Target::Mix(e) => roster.iter().find_map(|v| {
            let k = v.emotions.iter().position(|x| x == e)?;
            value(v, Some(k))
        }),
        _ => None,
    }
}

/// Settings of the MIDI thread.
#[derive(Debug, Clone)]
pub struct MidiConfig {
    /// The raw MIDI device (or a FIFO or pty standing in for one).
    pub device: String,
    /// What each control moves.
    pub map: Vec<Mapping>,
}

/// Reads the device until `stop`, reopening it with backoff while it is unplugged.
pub(crate) fn run(
    cfg: MidiConfig,
    roster: tokio::sync::watch::Receiver<Roster>,
    controls: Controls,
    stats: Arc<Stats>,
    stop: Arc<AtomicBool>,
) {
    use std::os::unix::fs::OpenOptionsExt;
    let mut device = super::surface::Device::new(
        "midi",
        &cfg.device,
        "the last values",
        &stats.midi_state,
        &stop,
    );
    let mut takeover: Vec<Takeover> = vec![Takeover::default(); cfg.map.len()];
    let mut said = super::reject::Once::new();
    let open = || {
        std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
            .open(&cfg.device)
    };
    while let Some(mut dev) = device.open(open, "") {
        let mut parser = Parser::new();
        let mut stray_seen = 0;
        let mut buf = [0u8; 256];
        loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let mut pfd = libc::pollfd {
                fd: std::os::fd::AsRawFd::as_raw_fd(&dev),
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd for the duration of the call.
            let r = unsafe { libc::poll(&mut pfd, 1, 100) };
            if r == 0
                || (r < 0
                    && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted)
            {
                continue;
            }
            let got = std::io::Read::read(&mut dev, &mut buf);
            let n = match got {
                Ok(0) => {
                    device.unplugged("end of stream");
                    break;
                }
                Ok(n) => n,
                Err(e)
                    if e.kind() == std::io::ErrorKind::WouldBlock
                        || e.kind() == std::io::ErrorKind::Interrupted =>
                {
                    continue
                }
                Err(e) => {
                    device.unplugged(e);
                    break;
                }
            };
            for &b in &buf[..n] {
                let Some(ev) = parser.push(b) else { continue };
                let r = roster.borrow().clone();
                let hit = cfg.map.iter().enumerate().find(|(_, m)| {
                    let (note, ch, num) = match ev {
                        Event::Cc(c, n, _) => (false, c, n),
                        Event::NoteOn(c, n, _) | Event::NoteOff(c, n) => (true, c, n),
                    };
                    m.note == note && m.number == num && m.channel.is_none_or(|c| c == ch)
                });
                let Some((k, m)) = hit else {
                    if !matches!(ev, Event::NoteOff(..)) {
                        stats.midi_ignored.fetch_add(1, Ordering::Relaxed);
                    }
                    continue;
                };
                let what = match (&m.target, ev) {
                    (_, Event::NoteOff(..)) => None,
                    (Target::Expression(e), Event::NoteOn(..)) => {
                        Some((None, Control::Expression(e.clone())))
                    }
                    (Target::Calibrate, Event::NoteOn(..)) => Some((None, Control::Calibrate)),
                    (t, Event::Cc(_, _, value)) => {
                        let v = value as f32 / 127.0;
                        if !takeover[k].feed(v, current(&r, t)) {
                            None
                        } else {
                            match t {
                                Target::Intensity => Some((None, Control::Intensity(v))),
                                Target::Actor(a) => Some((Some(a.as_str()), Control::Intensity(v))),
                                Target::Mix(e) => Some((None, Control::Mix(e.clone(), v))),
                                _ => None,
                            }
                        }
                    }
                    _ => None,
                };
                let Some((actor, c)) = what else { continue };
                if let Err(e) = control::apply(&r, &controls, actor, &c) {
                    stats.midi_ignored.fetch_add(1, Ordering::Relaxed);
                    said.say(k, || {
                        format!(
                            "midi {}: map line {}: {e} (counted; said once)",
                            cfg.device, m.line
                        )
                    });
                } else {
                    stats.midi_ok.fetch_add(1, Ordering::Relaxed);
                }
            }
            if parser.stray > stray_seen {
                stats
                    .midi_stray
                    .fetch_add(parser.stray - stray_seen, Ordering::Relaxed);
                stray_seen = parser.stray;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn events(bytes: &[u8]) -> Vec<Event> {
        let mut p = Parser::new();
        bytes.iter().filter_map(|&b| p.push(b)).collect()
    }

    #[test]
    fn running_status_real_time_and_sysex() {
        // CC 7 on channel 1, then two more by running status, a clock byte in the middle of one.
        assert_eq!(
            events(&[0xB0, 7, 10, 7, 0xF8, 20, 7, 127]),
            [
                Event::Cc(1, 7, 10),
                Event::Cc(1, 7, 20),
                Event::Cc(1, 7, 127)
            ]
        );
        // SysEx in between cancels running status; its data bytes are skipped.
        assert_eq!(
            events(&[
                0xB2, 1, 5, 0xF0, 0x7E, 1, 2, 3, 0xF7, 1, 9, 0x92, 36, 100, 36, 0, 0x82, 40, 0
            ]),
            [
                Event::Cc(3, 1, 5),
                Event::NoteOn(3, 36, 100),
                Event::NoteOff(3, 36),
                Event::NoteOff(3, 40)
            ]
        );
        // Program change takes one data byte; song position (system common) two, skipped.
        assert_eq!(
            events(&[0xC0, 5, 6, 0xF2, 1, 2, 0xB0, 7, 64]),
            [Event::Cc(1, 7, 64)]
        );
        let mut p = Parser::new();
        for b in [1u8, 2, 3] {
            assert_eq!(p.push(b), None);
        }
        assert_eq!(p.stray, 3);
    }

    #[test]
    fn maps_parse_and_name_their_lines() {
        let m = parse_map("# faders\ncc 1 7 = intensity\ncc * 8 = ana\ncc 2 9 = mix happy  # the smile\nnote 10 36 = expression sad\nnote 10 37 = calibrate\n").unwrap();
        assert_eq!(m.len(), 5);
        assert_eq!(
            (m[1].channel, m[1].target.clone()),
            (None, Target::Actor("ana".into()))
        );
        assert_eq!(m[2].target, Target::Mix("happy".into()));
        assert_eq!((m[3].note, m[3].line), (true, 5));
        for (bad, what) in [
            ("cc 17 7 = intensity", "line 1: channel \"17\""),
            ("cc 1 128 = intensity", "\"128\" is not a number"),
            ("knob 1 7 = intensity", "neither cc nor note"),
            ("note 1 36 = intensity", "a note means"),
            ("cc 1 7 = mix", "a control change moves"),
            ("cc 1 7", "expected"),
        ] {
            let e = parse_map(bad).unwrap_err().to_string();
            assert!(e.contains(what), "{bad}: {e}");
        }
    }

    #[test]
    fn soft_takeover_waits_for_the_fader_to_reach_the_value() {
        let mut t = Takeover::default();
        // First message acts; values read back a tick late are the fader's own.
        assert!(t.feed(0.2, Some(0.5)));
        assert!(t.feed(0.25, Some(0.5)));
        assert!(t.feed(0.3, Some(0.2)));
        // OSC moved it to 0.8: the fader at 0.3 -> 0.4 -> 0.7 does nothing; crossing 0.8 acts.
        assert!(!t.feed(0.4, Some(0.8)));
        assert!(!t.feed(0.7, Some(0.8)));
        assert!(t.feed(0.85, Some(0.8)));
        assert!(t.feed(0.9, Some(0.85)));
    }
}
