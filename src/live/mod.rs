//! The live daemon (SPEC sections 7 and 8): marker frames in over UDP, resampled to 120 Hz,
//! expression added on a real-time synthesis thread, blend-shape weights out over OSC.
//!
//! - [`mkf1`]: the MKF1/MKD1 wire format; [`natnet`]: OptiTrack NatNet frames; [`vicon`]:
//!   Vicon DataStream packets;
//! - [`resample`]: any input rate onto the synthesis grid;
//! - [`pipeline`]: the synthesis thread and its contract;
//! - [`osc`]: VMC and compact OSC output, OSC control; [`fader`]: the serial fader;
//! - [`config`]: the configuration file, `config/expressd.toml`;
//! - [`daemon`]: `expressd serve`; [`replay`]: `expressd replay`; [`demo`]: `expressd demo`;
//!   [`record`]: `expressd record`; [`realtime`]: idle-state and processor requests;
//! - [`builtin`]: the built-in model and rig.

pub mod builtin;
pub mod config;
pub mod daemon;
pub mod demo;
pub mod fader;
pub mod mkf1;
pub mod natnet;
pub mod osc;
pub mod pipeline;
pub mod realtime;
pub mod record;
pub mod replay;
pub mod resample;
pub mod stats;
pub mod vicon;
pub mod vicon_server;
