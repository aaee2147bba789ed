//! The live daemon (SPEC sections 7 and 8): marker frames in over UDP, resampled to 120 Hz,
//! expression added on a real-time synthesis thread, blend-shape weights out over OSC.
//!
//! - [`mkf1`]: the MKF1/MKD1 wire format; [`reject`]: why an input datagram was refused; [`natnet`]: OptiTrack NatNet frames; [`vicon`]:
//!   Vicon DataStream packets;
//! - `resample`: any input rate onto the synthesis grid;
//! - [`pipeline`]: the synthesis thread and its contract;
//! - [`osc`]: VMC and compact OSC output, OSC control; [`fader`]: the serial fader;
//! - [`config`]: the configuration file, `config/expressd.toml`;
//! - [`daemon`]: `expressd serve`, put together from its input (`ingest`), control and
//!   reloads (`control`), OSC sender (`sender`) and status line (`status`); [`replay`]: `expressd replay`; [`demo`]: `expressd demo`;
//!   [`record`]: `expressd record`; [`realtime`]: idle-state and processor requests;
//! - [`builtin`]: the built-in model and rig.

mod actors;
pub mod builtin;
pub mod config;
mod control;
pub mod daemon;
pub mod demo;
pub mod fader;
mod ingest;
pub mod livelink;
pub mod midi;
pub mod mkf1;
mod monitor;
pub mod natnet;
pub mod osc;
pub mod pipeline;
pub mod realtime;
pub mod record;
pub mod reject;
pub mod replay;
mod resample;
pub mod response;
mod sender;
mod sequence;
pub mod stats;
mod status;
mod surface;
pub mod vicon;
pub mod vicon_server;
pub mod weights_record;

/// Receive buffer asked for on the input socket: about 2 s of a 102-marker stream at 1,200
/// frames/s, so a busy machine that delays the ingest task does not lose frames in the kernel.
const INPUT_SOCKET_BUFFER: usize = 4 << 20;

/// Asks for a larger receive buffer; returns what the kernel granted (bytes of payload room).
fn grow_receive_buffer(sock: &impl std::os::fd::AsRawFd, bytes: usize) -> usize {
    let fd = sock.as_raw_fd();
    let want = bytes as libc::c_int;
    // SAFETY: setsockopt/getsockopt on a socket this process owns, with pointers to locals of
    // the option's size.
    unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&want as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
        let mut got: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        if libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&mut got as *mut libc::c_int).cast(),
            &mut len,
        ) != 0
        {
            return 0;
        }
        // Linux reports twice what it grants to payload (the rest is bookkeeping).
        got.max(0) as usize / 2
    }
}

/// Gives an input socket (the daemon's, the recorder's) the larger receive buffer, and says
/// once, with the fix, when the system caps it.
pub(crate) fn grow_input_buffer(sock: &impl std::os::fd::AsRawFd) {
    let granted = grow_receive_buffer(sock, INPUT_SOCKET_BUFFER);
    if granted < INPUT_SOCKET_BUFFER / 4 {
        tracing::warn!(
            "the input socket buffers {} KB (net.core.rmem_max); for streams of more than about 1,000 frames/s raise it, e.g. sysctl -w net.core.rmem_max={}",
            granted / 1024,
            INPUT_SOCKET_BUFFER
        );
    }
}
