//! The daemon's configuration (`config/expressd.toml` documents every key and its default).
//! Unknown keys are errors, so a typo never silently falls back to a default.

use crate::error::{Error, Result};
use crate::rig::naming::Preset;
use serde::{Deserialize, Serialize};
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};

/// The wire format of the marker input (`input.format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InputFormat {
    /// MKF1 frames and MKD1 descriptions (SPEC section 7).
    Mkf1,
    /// OptiTrack NatNet frames of data.
    Natnet,
    /// Vicon DataStream, from a server (`input.server`) or its UDP re-send.
    Vicon,
    /// Live Link Face packets (Epic's iPhone app, SPEC section 10): ARKit weights and head
    /// angles, to which expression is added in weight space.
    Livelink,
}

impl std::fmt::Display for InputFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InputFormat::Mkf1 => "mkf1",
            InputFormat::Natnet => "natnet",
            InputFormat::Vicon => "vicon",
            InputFormat::Livelink => "livelink",
        })
    }
}

/// The OSC output's messages (`output.profile`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// VMC: `/VMC/Ext/Blend/Val` per shape, Apply last (SPEC section 7).
    Vmc,
    /// One message per frame with every weight.
    Compact,
    /// Live Link Face, the datagram Unreal's built-in receiver reads (SPEC section 10; not
    /// OSC; default port 11111).
    Livelink,
}

impl std::fmt::Display for Profile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Profile::Vmc => "vmc",
            Profile::Compact => "compact",
            Profile::Livelink => "livelink",
        })
    }
}

/// The incoming coordinates' up axis (`input.up_axis`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    /// Y up (Motive's default): turned to Z up.
    Y,
    /// Z up: as is.
    Z,
}

/// A value written as text, where `""` means none (the files say `labels = ""`).
mod text_or_none {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};
    pub fn deserialize<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
    where
        D: Deserializer<'de>,
        T: std::str::FromStr,
        T::Err: std::fmt::Display,
    {
        let s = String::deserialize(d)?;
        if s.is_empty() {
            return Ok(None);
        }
        s.parse()
            .map(Some)
            .map_err(|e| D::Error::custom(format!("{s:?}: {e}")))
    }
    pub fn serialize<S: Serializer, T: std::fmt::Display>(
        v: &Option<T>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        match v {
            Some(v) => s.collect_str(v),
            None => s.serialize_str(""),
        }
    }
}

/// A path, where `""` means none.
pub(crate) mod path_or_none {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::path::PathBuf;
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<PathBuf>, D::Error> {
        let s = String::deserialize(d)?;
        Ok((!s.is_empty()).then(|| PathBuf::from(s)))
    }
    pub fn serialize<S: Serializer>(v: &Option<PathBuf>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(
            &v.as_deref()
                .map_or(String::new(), |p| p.to_string_lossy().to_string()),
        )
    }
}

/// A number from 0, where `-1` means none (the files say `synth_cpu = -1`).
mod minus_one_none {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};
    pub fn deserialize<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
    where
        D: Deserializer<'de>,
        T: TryFrom<i64>,
    {
        match i64::deserialize(d)? {
            -1 => Ok(None),
            v => T::try_from(v)
                .map(Some)
                .map_err(|_| D::Error::custom(format!("{v}: use -1 (none) or a number from 0"))),
        }
    }
    pub fn serialize<S: Serializer, T: Copy + Into<i64>>(
        v: &Option<T>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        s.serialize_i64(v.map_or(-1, Into::into))
    }
}

/// The whole configuration.
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Marker input.
    pub input: Input,
    /// Resampling onto the synthesis grid.
    pub resample: Resample,
    /// The PIEES model.
    pub model: ModelCfg,
    /// The rig.
    pub rig: RigCfg,
    /// Expression defaults.
    pub expression: Expression,
    /// The serial fader.
    pub fader: Fader,
    /// OSC control input.
    pub control: Control,
    /// OSC output.
    pub output: Output,
    /// Logging.
    pub log: Log,
    /// How the synthesis thread asks the machine for steady timing.
    pub realtime: Realtime,
    /// MIDI faders and pads.
    pub midi: Midi,
    /// The monitor's HTTP server.
    pub monitor: MonitorCfg,
    /// Recording what is sent.
    pub record: RecordCfg,
    /// Where each actor's state (calibration, emotion, intensity, mix) is kept.
    pub state: StateCfg,
    /// The actors on the stage (`[[actor]]`, SPEC section 9); none = one actor `default` on
    /// the first stream, with the `[rig]`, `[model]` and `[expression]` settings.
    #[serde(rename = "actor")]
    pub actors: Vec<ActorCfg>,
}

/// `[[actor]]`: one actor on the stage.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActorCfg {
    /// ASCII letters, digits, '_' and '-': names the actor in OSC control, status and state.
    pub name: String,
    /// MKF1 stream id; none (-1) = the first stream heard (only one actor may say so).
    #[serde(with = "minus_one_none")]
    pub stream_id: Option<u32>,
    /// An input port of this actor's own (`"0.0.0.0:9001"`): every frame that comes to it is
    /// this actor's (of the stream or subject it names, else the first heard there), and it
    /// takes nothing from `input.bind`; none = `input.bind`, shared with the other actors.
    #[serde(with = "text_or_none")]
    pub bind: Option<SocketAddr>,
    /// Vicon subject whose markers are this actor's; none = any subject's.
    #[serde(with = "text_or_none")]
    pub vicon_subject: Option<String>,
    /// NatNet asset (the marker set, by its name in Motive) whose markers are this actor's, in
    /// the rig's marker order; none = the labeled markers (model 1, or `input.natnet_map`),
    /// which only one actor may take.
    #[serde(with = "text_or_none")]
    pub natnet_asset: Option<String>,
    /// Live Link Face subject (the name the iPhone app sends) that is this actor's; none = the
    /// first subject heard (only one actor may say so).
    #[serde(with = "text_or_none")]
    pub livelink_subject: Option<String>,
    /// Rig file; none = the `[rig]` one (built in when that is empty too).
    #[serde(with = "path_or_none")]
    pub rig: Option<PathBuf>,
    /// Model file; none = the `[model]` one (built in when that is empty too).
    #[serde(with = "path_or_none")]
    pub model: Option<PathBuf>,
    /// Emotion at start; "" = `expression.emotion`.
    pub expression: String,
    /// Intensity at start, 0..1; -1 = `expression.intensity`.
    pub intensity: f64,
    /// The serial fader name (`name=value` lines) that moves this actor's intensity; "" = none;
    /// "intensity" = the plain lines (`512`, `intensity=0.4`).
    pub fader: String,
    /// Calibration file (the neutral offset), read at start and written when it changes;
    /// none = kept in the actor's state file.
    #[serde(with = "path_or_none")]
    pub calibration: Option<PathBuf>,
    /// This actor's own outputs (`[[actor.output]]`, the keys of `[output]`); none = the shared
    /// `[output]` targets, which receive every actor.
    pub output: Vec<Output>,
    /// This actor's response (`[[actor.response]]`), before each output's own.
    pub response: Vec<super::response::ResponseRule>,
    /// This actor's smoothing (`[[actor.filter]]`), before each output's own.
    pub filter: Vec<super::response::FilterRule>,
}

impl Default for ActorCfg {
    fn default() -> Self {
        ActorCfg {
            name: String::new(),
            stream_id: None,
            bind: None,
            vicon_subject: None,
            natnet_asset: None,
            livelink_subject: None,
            rig: None,
            model: None,
            expression: String::new(),
            intensity: -1.0,
            fader: String::new(),
            calibration: None,
            output: Vec::new(),
            response: Vec::new(),
            filter: Vec::new(),
        }
    }
}

/// `[record]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecordCfg {
    /// Every output frame of each actor's first output, to this CSV file (with several actors,
    /// one file each, `-NAME` before the extension); none = not recorded.
    #[serde(with = "path_or_none")]
    pub weights: Option<PathBuf>,
    /// `csv` (time_s, timecode, actor, the names sent) or `livelinkface` (the CSV the Live
    /// Link Face app exports and Unreal imports).
    pub format: super::weights_record::WeightsFormat,
}

impl Default for RecordCfg {
    fn default() -> Self {
        RecordCfg {
            weights: None,
            format: super::weights_record::WeightsFormat::Csv,
        }
    }
}

/// `[state]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StateCfg {
    /// Keep each actor's state across restarts.
    pub keep: bool,
    /// Directory of the state files; none = `$STATE_DIRECTORY` (systemd), else
    /// `~/.local/state/expressd`.
    #[serde(with = "path_or_none")]
    pub dir: Option<PathBuf>,
}

impl Default for StateCfg {
    fn default() -> Self {
        StateCfg {
            keep: true,
            dir: None,
        }
    }
}

impl StateCfg {
    /// The directory state files go in (none when state is not kept, or no home is known).
    pub fn directory(&self) -> Option<PathBuf> {
        if !self.keep {
            return None;
        }
        if let Some(d) = &self.dir {
            return Some(d.clone());
        }
        if let Some(d) = std::env::var_os("STATE_DIRECTORY").filter(|d| !d.is_empty()) {
            // systemd may list several, separated by ':'.
            let d = d.to_string_lossy().to_string();
            return Some(PathBuf::from(d.split(':').next().unwrap_or(&d)));
        }
        std::env::var_os("HOME")
            .filter(|h| !h.is_empty())
            .map(|h| PathBuf::from(h).join(".local/state/expressd"))
    }
}

/// `[input]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Input {
    /// UDP address to receive marker frames on.
    pub bind: SocketAddr,
    /// Wire format.
    pub format: InputFormat,
    /// Source addresses allowed to send (IP, or IP:port); empty = any.
    pub allow: Vec<String>,
    /// File of marker labels (one per line) in frame order; none = take them from MKD1.
    #[serde(with = "path_or_none")]
    pub labels: Option<PathBuf>,
    /// Stream id to follow; none (-1) = the first one heard.
    #[serde(with = "minus_one_none")]
    pub stream_id: Option<u32>,
    /// NatNet version of the frames until the server's info message says otherwise ("3.0").
    pub natnet_version: String,
    /// Where Motive takes commands ("192.168.0.106:1510"): the daemon asks it once for its
    /// server-info message (its NatNet version and the clock its frames' capture times count
    /// in); none = the frames' sender, port 1510.
    #[serde(with = "text_or_none")]
    pub natnet_server: Option<SocketAddr>,
    /// NatNet marker table: lines `model_id,marker_id,label`; empty = model 1, marker k is the
    /// rig's k-th marker (as `expressd replay --format natnet` sends).
    #[serde(with = "path_or_none")]
    pub natnet_map: Option<PathBuf>,
    /// Up axis of the incoming coordinates.
    pub up_axis: UpAxis,
    /// Multicast group to join (e.g. "239.255.42.99"); none = unicast.
    #[serde(with = "text_or_none")]
    pub multicast: Option<Ipv4Addr>,
    /// Interface address to join the group on.
    pub interface: Ipv4Addr,
    /// Vicon DataStream server (format "vicon"), e.g. "192.168.1.10:801"; none = listen
    /// passively on `bind` (and `multicast`) for the server's UDP re-send.
    #[serde(with = "text_or_none")]
    pub server: Option<String>,
    /// Vicon marker table: lines `subject,marker,label`; none = a marker whose name is a rig
    /// label is that marker.
    #[serde(with = "path_or_none")]
    pub vicon_map: Option<PathBuf>,
}

impl Default for Input {
    fn default() -> Self {
        Input {
            bind: SocketAddr::from(([127, 0, 0, 1], 9763)),
            format: InputFormat::Mkf1,
            allow: Vec::new(),
            labels: None,
            stream_id: None,
            natnet_version: "3.0".into(),
            natnet_server: None,
            natnet_map: None,
            up_axis: UpAxis::Z,
            multicast: None,
            interface: Ipv4Addr::UNSPECIFIED,
            server: Some("127.0.0.1:801".into()),
            vicon_map: None,
        }
    }
}

/// How the resampler's delay is chosen (`resample.delay`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum DelayMode {
    /// Always `delay_ms`.
    Fixed,
    /// The lateness of arrivals measured, plus one input period and a margin.
    Auto,
}

/// `[resample]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Resample {
    /// Synthesis rate, Hz (the paper's 120).
    pub rate_hz: f64,
    /// `fixed`: resample `delay_ms` behind capture time; `auto`: follow the measured
    /// lateness of arrivals within `[delay_min_ms, delay_max_ms]`.
    pub delay: DelayMode,
    /// Delay behind capture time, ms (absorbs network jitter), when `delay = "fixed"`.
    pub delay_ms: f64,
    /// The smallest delay `auto` settles on, ms.
    pub delay_min_ms: f64,
    /// The largest delay `auto` grows to, ms (and where it starts).
    pub delay_max_ms: f64,
    /// Longest marker gap bridged or held, ms.
    pub max_gap_ms: f64,
    /// A stalled stream is held this long, ms ...
    pub hold_ms: f64,
    /// ... then eased to neutral over this long, ms.
    pub ease_ms: f64,
}

impl Default for Resample {
    fn default() -> Self {
        Resample {
            rate_hz: 120.0,
            delay: DelayMode::Auto,
            delay_ms: 10.0,
            delay_min_ms: 2.0,
            delay_max_ms: 50.0,
            max_gap_ms: 100.0,
            hold_ms: 250.0,
            ease_ms: 500.0,
        }
    }
}

/// `[model]`
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelCfg {
    /// Model file; none = the built-in model (from the synthetic performer).
    #[serde(with = "path_or_none")]
    pub path: Option<PathBuf>,
}

/// `[rig]`
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RigCfg {
    /// Rig file; none = the built-in rig (the synthetic performer's).
    #[serde(with = "path_or_none")]
    pub path: Option<PathBuf>,
}

/// `[expression]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Expression {
    /// Emotion at start.
    pub emotion: String,
    /// Intensity at start, 0..1.
    pub intensity: f64,
    /// Seed of the patch samplers.
    pub seed: u64,
}

impl Default for Expression {
    fn default() -> Self {
        Expression {
            emotion: "happy".into(),
            intensity: 1.0,
            seed: 1,
        }
    }
}

/// `[fader]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Fader {
    /// Serial device (e.g. /dev/ttyACM0); none = no fader.
    #[serde(with = "path_or_none")]
    pub device: Option<PathBuf>,
    /// Baud rate.
    pub baud: u32,
    /// Raw value read as intensity 0.
    pub raw_min: f64,
    /// Raw value read as intensity 1.
    pub raw_max: f64,
    /// Changes smaller than this are ignored.
    pub deadband: f64,
}

/// `[monitor]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorCfg {
    /// HTTP address of the monitor (`/api/status`, `/metrics`, `/api/control`); none = off.
    #[serde(with = "text_or_none")]
    pub listen: Option<SocketAddr>,
    /// Bearer token every request needs; required when `listen` is not a loopback address.
    #[serde(with = "text_or_none")]
    pub token: Option<String>,
}

impl Default for MonitorCfg {
    fn default() -> Self {
        MonitorCfg {
            listen: Some(SocketAddr::from(([127, 0, 0, 1], 39580))),
            token: None,
        }
    }
}

/// `[midi]`
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Midi {
    /// Linux raw MIDI device (`/dev/snd/midiC1D0`); none = no MIDI.
    #[serde(with = "path_or_none")]
    pub device: Option<PathBuf>,
    /// Mapping file (`cc 1 7 = intensity`, `note 1 36 = expression happy`, ...); none = control
    /// change 7 on any channel is the intensity.
    #[serde(with = "path_or_none")]
    pub map: Option<PathBuf>,
}

impl Default for Fader {
    fn default() -> Self {
        Fader {
            device: None,
            baud: 115_200,
            raw_min: 0.0,
            raw_max: 1023.0,
            deadband: 0.005,
        }
    }
}

/// `[control]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Control {
    /// UDP address for OSC control; none = no OSC control.
    #[serde(with = "text_or_none")]
    pub listen: Option<SocketAddr>,
    /// Senders whose control is taken (IP, or IP:port; `"*"` = any); empty = any on a loopback
    /// `listen`, and refused at start on any other address (say `["*"]` to mean it).
    pub allow: Vec<String>,
}

impl Default for Control {
    fn default() -> Self {
        Control {
            listen: Some(SocketAddr::from(([127, 0, 0, 1], 39541))),
            allow: Vec::new(),
        }
    }
}

/// `[output]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Output {
    /// OSC destinations.
    pub targets: Vec<SocketAddr>,
    /// The messages sent.
    pub profile: Profile,
    /// Output rate, Hz: 120, 60 or 30.
    pub rate_hz: f64,
    /// Shape names.
    pub naming: Preset,
    /// Rename table (lines `shape,name`); none = no renames.
    #[serde(with = "path_or_none")]
    pub rename: Option<PathBuf>,
    /// Bundle each frame's messages (split so no datagram exceeds `max_datagram`).
    pub bundle: bool,
    /// Largest datagram sent, bytes.
    pub max_datagram: usize,
    /// Send the head pose (`/VMC/Ext/Bone/Pos` Head).
    pub head_pose: bool,
    /// Also send the head pose as the model's root (`/VMC/Ext/Root/Pos root`), for receivers
    /// that move a head-only model by its root.
    pub root_pose: bool,
    /// Names sent (SPEC section 14): a preset, or a table that renames, drops and merges;
    /// none = `naming` and `rename`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub names: Option<super::response::Located<super::response::Names>>,
    /// Per-shape response (`[[output.response]]`).
    pub response: Vec<super::response::ResponseRule>,
    /// Smoothing per shape group (`[[output.filter]]`).
    pub filter: Vec<super::response::FilterRule>,
}

impl Output {
    /// It sends every `step`th tick of synthesis at `synthesis_hz` (which `--check` has seen
    /// it divides).
    pub fn step(&self, synthesis_hz: f64) -> u64 {
        (synthesis_hz / self.rate_hz).round().max(1.0) as u64
    }
}

impl Default for Output {
    fn default() -> Self {
        Output {
            targets: vec![SocketAddr::from(([127, 0, 0, 1], 39539))],
            profile: Profile::Vmc,
            rate_hz: 60.0,
            naming: Preset::Arkit,
            rename: None,
            bundle: true,
            max_datagram: 1472,
            head_pose: true,
            root_pose: false,
            names: None,
            response: Vec::new(),
            filter: Vec::new(),
        }
    }
}

/// `[log]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Log {
    /// Seconds between status lines (0 = none).
    pub status_interval_s: f64,
}

impl Default for Log {
    fn default() -> Self {
        Log {
            status_interval_s: 5.0,
        }
    }
}

/// `[realtime]`
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Realtime {
    /// Hold the kernel's PM QoS request `/dev/cpu_dma_latency` at this many microseconds while
    /// the daemon runs, keeping processors out of idle states slower to leave (-1 = leave the
    /// system's setting alone).
    #[serde(with = "minus_one_none")]
    pub cpu_dma_latency_us: Option<u32>,
    /// Pin the synthesis thread to this processor (none, -1 = wherever the scheduler puts it).
    #[serde(with = "minus_one_none")]
    pub synth_cpu: Option<u32>,
    /// How the synthesis thread waits between ticks: "sleep" (the default), or "spin" (while
    /// frames arrive it polls the clock, so its processor never idles; costs that processor's
    /// whole time during a performance; only with `synth_cpu` set, for an isolated processor).
    pub wait: super::pipeline::Wait,
    /// Synthesis threads; the actors are dealt out over them in turn (1 holds one actor
    /// with a wide margin; see BENCHMARKS.md for how many actors a thread holds).
    pub threads: usize,
}

impl Default for Realtime {
    fn default() -> Self {
        Realtime {
            cpu_dma_latency_us: None,
            synth_cpu: None,
            wait: super::pipeline::Wait::Sleep,
            threads: 1,
        }
    }
}

impl Config {
    /// Parses TOML text; `source` names it in errors.
    pub fn parse(text: &str, source: &Path) -> Result<Config> {
        let c: Config = toml::from_str(text).map_err(|e| {
            let place = e.span().map(|s| {
                let before = &text[..s.start.min(text.len())];
                let line = before.matches('\n').count() + 1;
                match key_at(text, before.len()) {
                    Some(k) => format!("line {line} ({k})"),
                    None => format!("line {line}"),
                }
            });
            Error::input(source, place.unwrap_or_default(), e.message().to_string())
        })?;
        let mut c = c;
        c.default_livelink_targets(text);
        c.locate(text);
        c.validate()
            .map_err(|(place, what)| Error::input(source, place, what))?;
        Ok(c)
    }

    /// Sets the lines of the values whose errors show only once the rig is loaded.
    fn locate(&mut self, text: &str) {
        fn rules(
            r: &mut [super::response::ResponseRule],
            f: &mut [super::response::FilterRule],
            text: &str,
        ) {
            r.iter_mut().for_each(|r| r.shapes.locate(text));
            for f in f.iter_mut() {
                f.shapes.locate(text);
                f.min_cutoff_hz.locate(text);
                f.beta.locate(text);
                f.d_cutoff_hz.locate(text);
            }
        }
        fn output(o: &mut Output, text: &str) {
            if let Some(n) = &mut o.names {
                n.locate_all(text);
            }
            rules(&mut o.response, &mut o.filter, text);
        }
        output(&mut self.output, text);
        for a in self.actors.iter_mut() {
            rules(&mut a.response, &mut a.filter, text);
            a.output.iter_mut().for_each(|o| output(o, text));
        }
    }

    /// An output with `profile = "livelink"` and no `targets` written sends to Live Link Face's
    /// port on this machine (the OSC default, port 39539, is for VMC); Live Link Face input with
    /// no `bind` written listens on that port.
    fn default_livelink_targets(&mut self, text: &str) {
        let Ok(table) = text.parse::<toml::Table>() else {
            return;
        };
        let has_targets = |t: Option<&toml::Value>| t.and_then(|t| t.get("targets")).is_some();
        let local = vec![SocketAddr::from((
            [127, 0, 0, 1],
            crate::live::livelink::PORT,
        ))];
        // Live Link Face input listens where Epic's app sends: port 11111, on every interface
        // (the phone is never on this machine).
        if self.input.format == InputFormat::Livelink
            && table.get("input").and_then(|t| t.get("bind")).is_none()
        {
            self.input.bind = SocketAddr::from(([0, 0, 0, 0], crate::live::livelink::PORT));
        }
        if self.output.profile == Profile::Livelink && !has_targets(table.get("output")) {
            self.output.targets = local.clone();
        }
        let actors = table.get("actor").and_then(|a| a.as_array());
        for (i, a) in self.actors.iter_mut().enumerate() {
            let outs = actors
                .and_then(|v| v.get(i))
                .and_then(|a| a.get("output"))
                .and_then(|o| o.as_array());
            for (j, o) in a.output.iter_mut().enumerate() {
                if o.profile == Profile::Livelink && !has_targets(outs.and_then(|v| v.get(j))) {
                    o.targets = local.clone();
                }
            }
        }
    }

    /// Reads a configuration file.
    pub fn load(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::read(path, e))?;
        Self::parse(&text, path)
    }

    /// Checks values; `(key, what is wrong)`.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let err = |k: &str, w: String| Err((k.to_string(), w));
        if let (InputFormat::Vicon, Some(server)) = (self.input.format, &self.input.server) {
            if std::net::ToSocketAddrs::to_socket_addrs(server).is_err() {
                return err("input.server", format!("{server:?} is not host:port"));
            }
        }
        if parse_version(&self.input.natnet_version).is_none() {
            return err(
                "input.natnet_version",
                format!(
                    "{:?} is not a version like \"3.0\"",
                    self.input.natnet_version
                ),
            );
        }
        if let Some(g) = self.input.multicast {
            if !g.is_multicast() {
                return err(
                    "input.multicast",
                    format!("{g} is not an IPv4 multicast group"),
                );
            }
        }
        for a in &self.control.allow {
            if a != "*"
                && a.parse::<std::net::IpAddr>().is_err()
                && a.parse::<SocketAddr>().is_err()
            {
                return err(
                    "control.allow",
                    format!("{a:?} is not an IP address, address:port or \"*\""),
                );
            }
        }
        if let (Some(l), None) = (self.monitor.listen, &self.monitor.token) {
            if !l.ip().is_loopback() {
                return err(
                    "monitor.token",
                    format!("the monitor listens on {l}, which other machines reach: set a token (clients send it as a bearer token) or listen on 127.0.0.1"),
                );
            }
        }
        if let Some(l) = self.control.listen {
            if !l.ip().is_loopback() && self.control.allow.is_empty() {
                return err(
                    "control.allow",
                    format!("OSC control listens on {l}, which other machines reach: list the senders allowed (a tablet's IP) or say allow = [\"*\"] to take control from anyone"),
                );
            }
        }
        for a in &self.input.allow {
            if a.parse::<std::net::IpAddr>().is_err() && a.parse::<SocketAddr>().is_err() {
                return err(
                    "input.allow",
                    format!("{a:?} is not an IP address or address:port"),
                );
            }
        }
        let r = &self.resample;
        if r.rate_hz.is_nan() || r.rate_hz <= 0.0 || r.rate_hz > 1000.0 {
            return err(
                "resample.rate_hz",
                format!("{} is not a sensible rate", r.rate_hz),
            );
        }
        for (k, v) in [
            ("resample.delay_ms", r.delay_ms),
            ("resample.delay_min_ms", r.delay_min_ms),
            ("resample.delay_max_ms", r.delay_max_ms),
            ("resample.max_gap_ms", r.max_gap_ms),
            ("resample.hold_ms", r.hold_ms),
            ("resample.ease_ms", r.ease_ms),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return err(k, format!("{v} must be zero or more"));
            }
        }
        if r.delay_min_ms > r.delay_max_ms || r.delay_max_ms > 150.0 {
            return err(
                "resample.delay_max_ms",
                format!(
                    "{} must be at least delay_min_ms ({}) and at most 150",
                    r.delay_max_ms, r.delay_min_ms
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.expression.intensity) {
            return err(
                "expression.intensity",
                format!("{} is outside 0..1", self.expression.intensity),
            );
        }
        let o = &self.output;
        if o.targets.is_empty() {
            return err("output.targets", "no targets".into());
        }
        // A target that is this daemon's own input (or an actor's own port) would feed its
        // output back in.
        let binds: Vec<(String, SocketAddr)> =
            std::iter::once(("input.bind".to_string(), self.input.bind))
                .chain(
                    self.actors
                        .iter()
                        .enumerate()
                        .filter_map(|(i, a)| a.bind.map(|b| (format!("actor[{i}].bind"), b))),
                )
                .collect();
        let own = |t: &SocketAddr| {
            binds.iter().find(|(_, bind)| {
                t.port() == bind.port()
                    && t.port() != 0
                    && (t.ip() == bind.ip() || (bind.ip().is_unspecified() && t.ip().is_loopback()))
            })
        };
        let outputs = std::iter::once(("output".to_string(), o)).chain(
            self.actors.iter().enumerate().flat_map(|(i, a)| {
                a.output
                    .iter()
                    .enumerate()
                    .map(move |(j, o)| (format!("actor[{i}].output[{j}]"), o))
            }),
        );
        for (key, out) in outputs {
            if let Some((t, (which, bind))) =
                out.targets.iter().find_map(|t| own(t).map(|b| (t, b)))
            {
                return err(
                    &format!("{key}.targets"),
                    format!("{t} is this daemon's own input ({which} {bind}): its frames would come back in; send to another port"),
                );
            }
        }
        let step = r.rate_hz / o.rate_hz;
        if o.rate_hz.is_nan()
            || o.rate_hz <= 0.0
            || (step - step.round()).abs() > 1e-9
            || step < 1.0
        {
            return err(
                "output.rate_hz",
                format!("{} must divide the synthesis rate {}", o.rate_hz, r.rate_hz),
            );
        }
        if o.max_datagram < 64 {
            return err(
                "output.max_datagram",
                format!("{} is too small for one message", o.max_datagram),
            );
        }
        if self.fader.device.is_some()
            && self.fader.raw_max.partial_cmp(&self.fader.raw_min)
                != Some(std::cmp::Ordering::Greater)
        {
            return err("fader.raw_max", "must be above fader.raw_min".into());
        }
        let rt = &self.realtime;
        if rt.cpu_dma_latency_us.is_some_and(|us| us > i32::MAX as u32) {
            return err(
                "realtime.cpu_dma_latency_us",
                "use -1 (leave alone) or microseconds from 0 up to 2^31".into(),
            );
        }
        if rt.wait == super::pipeline::Wait::Spin && rt.synth_cpu.is_none() {
            return err(
                "realtime.wait",
                "\"spin\" keeps a processor busy all the time frames flow: it is for an isolated processor, so set realtime.synth_cpu to one (else use \"sleep\")".into(),
            );
        }
        if rt.synth_cpu.is_some_and(|c| c >= 1024) {
            return err(
                "realtime.synth_cpu",
                "use -1 (any) or a processor number from 0 to 1023".into(),
            );
        }
        if rt.threads == 0 || rt.threads > 64 {
            return err(
                "realtime.threads",
                format!("{} is not a number of threads from 1 to 64", rt.threads),
            );
        }
        self.validate_actors()
    }

    /// Checks the `[[actor]]` tables: names, streams claimed once, values in range.
    fn validate_actors(&self) -> std::result::Result<(), (String, String)> {
        let err = |k: String, w: String| Err((k, w));
        if self.actors.len() > super::pipeline::MAX_ACTORS {
            return err(
                "actor".into(),
                format!(
                    "{} actors; one daemon holds at most {}",
                    self.actors.len(),
                    super::pipeline::MAX_ACTORS
                ),
            );
        }
        let mut names = std::collections::HashSet::new();
        let mut streams = std::collections::HashMap::new();
        let mut subjects = std::collections::HashMap::new();
        let mut first = None;
        for (i, a) in self.actors.iter().enumerate() {
            let k = |key: &str| format!("actor[{i}].{key}");
            if !valid_name(&a.name) {
                return err(
                    k("name"),
                    format!(
                        "{:?}: an actor's name is 1 to 64 ASCII letters, digits, '_' or '-'",
                        a.name
                    ),
                );
            }
            if !names.insert(a.name.as_str()) {
                return err(k("name"), format!("two actors are named {:?}", a.name));
            }
            if a.intensity != -1.0 && !(0.0..=1.0).contains(&a.intensity) {
                return err(
                    k("intensity"),
                    format!(
                        "{} is outside 0..1 (or -1 for expression.intensity)",
                        a.intensity
                    ),
                );
            }
            if let Some(b) = a.bind {
                if self.input.format == InputFormat::Vicon && self.input.server.is_some() {
                    return err(
                        k("bind"),
                        format!("{b}: with input.server the frames come over the Vicon server's connection, not to a port; give the actor a vicon_subject"),
                    );
                }
                let same = |x: SocketAddr| {
                    x.port() == b.port()
                        && b.port() != 0
                        && (x.ip() == b.ip() || x.ip().is_unspecified() || b.ip().is_unspecified())
                };
                if same(self.input.bind) {
                    return err(
                        k("bind"),
                        format!("{b} is input.bind's port: give the actor a port of its own"),
                    );
                }
                if let Some(other) = self.actors[..i].iter().find(|o| o.bind.is_some_and(same)) {
                    return err(
                        k("bind"),
                        format!(
                            "actors {:?} and {:?} both listen on {b}",
                            other.name, a.name
                        ),
                    );
                }
            }
            // An actor alone on its own port: what it claims there is no other actor's.
            let shared = if a.bind.is_some() {
                None
            } else {
                Some(self.input.format)
            };
            match shared {
                None => {}
                Some(InputFormat::Mkf1) => match a.stream_id {
                    Some(id) => {
                        if let Some(other) = streams.insert(id, a.name.as_str()) {
                            return err(
                                k("stream_id"),
                                format!("actors {other:?} and {:?} both claim stream {id}", a.name),
                            );
                        }
                    }
                    None => {
                        if let Some(other) = first.replace(a.name.as_str()) {
                            return err(
                                k("stream_id"),
                                format!("actors {other:?} and {:?} both take the first stream heard (stream_id = -1): give each its stream_id", a.name),
                            );
                        }
                    }
                },
                // Each subject or asset name claimed once; "none" (every subject, the labeled
                // markers, the first subject heard) is a claim too.
                Some(format) => {
                    let (key, name, what, none) = match format {
                        InputFormat::Vicon => (
                            "vicon_subject",
                            &a.vicon_subject,
                            "subject",
                            "take every subject's markers",
                        ),
                        InputFormat::Natnet => (
                            "natnet_asset",
                            &a.natnet_asset,
                            "asset",
                            "take the labeled markers",
                        ),
                        _ => (
                            "livelink_subject",
                            &a.livelink_subject,
                            "subject",
                            "take the first subject heard",
                        ),
                    };
                    let s = name.clone().unwrap_or_default();
                    if let Some(other) = subjects.insert(s.clone(), a.name.as_str()) {
                        return err(
                            k(key),
                            if s.is_empty() {
                                format!(
                                    "actors {other:?} and {:?} both {none}: give each its {key}",
                                    a.name
                                )
                            } else {
                                format!("actors {other:?} and {:?} both claim {what} {s:?}", a.name)
                            },
                        );
                    }
                }
            }
            for (j, o) in a.output.iter().enumerate() {
                if o.targets.is_empty() {
                    return err(
                        format!("actor[{i}].output[{j}].targets"),
                        "no targets".into(),
                    );
                }
            }
        }
        Ok(())
    }

    /// The actors the configuration means: its `[[actor]]` tables with every empty key filled
    /// from the shared sections, or, without any, the one actor `default`.
    pub fn actors(&self) -> Vec<ActorCfg> {
        let fill = |a: &ActorCfg| {
            let mut a = a.clone();
            if a.rig.is_none() {
                a.rig = self.rig.path.clone();
            }
            if a.model.is_none() {
                a.model = self.model.path.clone();
            }
            if a.expression.is_empty() {
                a.expression = self.expression.emotion.clone();
            }
            if a.intensity == -1.0 {
                a.intensity = self.expression.intensity;
            }
            a
        };
        if self.actors.is_empty() {
            return vec![fill(&ActorCfg {
                name: "default".into(),
                stream_id: self.input.stream_id,
                fader: "intensity".into(),
                ..ActorCfg::default()
            })];
        }
        self.actors.iter().map(fill).collect()
    }

    /// Paths the configuration names, for `serve --check`.
    pub fn files(&self) -> Vec<(String, PathBuf)> {
        let mut v = Vec::new();
        for (i, a) in self.actors.iter().enumerate() {
            for (k, p) in [("rig", &a.rig), ("model", &a.model)] {
                if let Some(p) = p {
                    v.push((format!("actor[{i}].{k} ({})", a.name), p.clone()));
                }
            }
            for (j, o) in a.output.iter().enumerate() {
                if let Some(p) = &o.rename {
                    v.push((
                        format!("actor[{i}].output[{j}].rename ({})", a.name),
                        p.clone(),
                    ));
                }
            }
        }
        for (k, p) in [
            ("model.path", &self.model.path),
            ("rig.path", &self.rig.path),
            ("input.labels", &self.input.labels),
            ("output.rename", &self.output.rename),
            ("midi.map", &self.midi.map),
            ("input.natnet_map", &self.input.natnet_map),
            ("input.vicon_map", &self.input.vicon_map),
        ] {
            if let Some(p) = p {
                v.push((k.to_string(), p.clone()));
            }
        }
        v
    }
}

/// Whether `s` can name an actor: 1 to 64 ASCII letters, digits, '_' or '-'.
pub fn valid_name(s: &str) -> bool {
    (1..=64).contains(&s.len())
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// Parses "3.0" or "4.1" into a NatNet version.
pub fn parse_version(s: &str) -> Option<crate::live::natnet::Version> {
    let (a, b) = s.trim().split_once('.')?;
    Some(crate::live::natnet::Version(
        a.parse().ok()?,
        b.parse().ok()?,
    ))
}

/// The dotted key (`section.key`) of the `key = value` line holding byte `at` of a TOML text.
fn key_at(text: &str, at: usize) -> Option<String> {
    let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = text[start..].lines().next()?;
    let key = line.split_once('=')?.0.trim();
    let section = text[..start]
        .lines()
        .rev()
        .find_map(|l| {
            let l = l.trim();
            l.strip_prefix('[')?
                .strip_suffix(']')
                .map(|s| s.trim_matches(['[', ']']))
        })
        .unwrap_or("");
    Some(if section.is_empty() {
        key.to_string()
    } else {
        format!("{section}.{key}")
    })
}

/// Whether SIGHUP applies a key (`section.key`, as [`Config::changed_keys`] names it) to a
/// running daemon: the expression, the shared targets, the default actor's rig and model, and
/// the `[[actor]]` tables; every other key is read at start.
pub fn live_key(k: &str) -> bool {
    matches!(
        k,
        "expression.emotion"
            | "expression.intensity"
            | "output.targets"
            | "output.profile"
            | "output.rate_hz"
            | "output.naming"
            | "output.rename"
            | "output.bundle"
            | "output.max_datagram"
            | "output.head_pose"
            | "output.root_pose"
            | "output.names"
            | "output.response"
            | "output.filter"
            | "rig.path"
            | "model.path"
            | "actor"
    )
}

impl Config {
    /// The dotted keys whose values differ between two configurations (`section.key`).
    pub fn changed_keys(&self, other: &Config) -> Vec<String> {
        let (Ok(a), Ok(b)) = (toml::Value::try_from(self), toml::Value::try_from(other)) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        if let (Some(a), Some(b)) = (a.as_table(), b.as_table()) {
            for (section, av) in a {
                let bv = b.get(section);
                match (av.as_table(), bv.and_then(|v| v.as_table())) {
                    (Some(at), Some(bt)) => {
                        for (k, v) in at {
                            if bt.get(k) != Some(v) {
                                out.push(format!("{section}.{k}"));
                            }
                        }
                    }
                    _ if Some(av) != bv => out.push(section.clone()),
                    _ => {}
                }
            }
        }
        out
    }
}
