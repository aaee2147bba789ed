//! What the daemon may ask of the machine for steady tick costs (`[realtime]` in
//! `config/expressd.toml`): a PM QoS latency request that keeps processors out of idle states
//! that are slow to leave and empty the caches, and pinning the synthesis thread to one
//! processor. Both are set once at start, never per tick.

use std::io::Write;

/// The kernel's system-wide PM QoS CPU latency request file.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

/// A held PM QoS request: the kernel keeps it while the file stays open and drops it when
/// this is dropped (or the process exits, however it exits).
#[derive(Debug)]
pub struct LatencyRequest {
    _file: std::fs::File,
}

/// Asks the kernel to keep every processor's wake-up latency at or under `us` microseconds
/// (0: processors poll instead of sleeping) for as long as the returned request lives.
pub fn hold_cpu_latency(us: i32) -> Result<LatencyRequest, String> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(CPU_DMA_LATENCY)
        .map_err(|e| format!("cannot open {CPU_DMA_LATENCY}: {e}"))?;
    // The request is the value as a native 32-bit integer, written once.
    f.write_all(&us.to_ne_bytes())
        .map_err(|e| format!("cannot write {CPU_DMA_LATENCY}: {e}"))?;
    Ok(LatencyRequest { _file: f })
}

/// The system's current CPU latency limit, microseconds (the smallest request held), if the
/// file can be read.
pub fn current_cpu_latency() -> Option<i32> {
    let b = std::fs::read(CPU_DMA_LATENCY).ok()?;
    // Reading gives the value as a native 32-bit integer (some kernels: as hex text).
    if b.len() == 4 {
        Some(i32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
    } else {
        i32::from_str_radix(std::str::from_utf8(&b).ok()?.trim(), 16).ok()
    }
}

/// Makes the calling thread's sleeps end as close to their deadlines as the timer allows: by
/// default Linux may let a sleep run up to 50 us long, to group wake-ups (the thread's timer
/// slack); a thread on a 120 Hz deadline should not. Returns whether the kernel took it.
pub fn tight_timer_slack() -> bool {
    // SAFETY: PR_SET_TIMERSLACK takes its value as the second argument and reads no memory
    // (1 ns is the smallest; 0 would mean "back to the default").
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) == 0 }
}

/// Sleeps until `deadline` with one absolute sleep on the monotonic clock (`Instant`'s clock on
/// Linux), so a tick's deadline does not move with the time spent before the call. Woken by a
/// signal, it sleeps again to the same instant.
pub fn sleep_until(deadline: std::time::Instant) {
    let left = deadline.saturating_duration_since(std::time::Instant::now());
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer to a local.
    if unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) } != 0 {
        std::thread::sleep(left);
        return;
    }
    let ns = ts.tv_nsec as u64 + left.subsec_nanos() as u64;
    ts.tv_sec += left.as_secs() as libc::time_t + (ns / 1_000_000_000) as libc::time_t;
    ts.tv_nsec = (ns % 1_000_000_000) as _;
    loop {
        // SAFETY: clock_nanosleep reads one timespec through a valid pointer to a local and,
        // with TIMER_ABSTIME, writes nothing.
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if r != libc::EINTR {
            break;
        }
    }
}

/// Pins the calling thread to processor `cpu`.
pub fn pin_current_thread(cpu: usize) -> Result<(), String> {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(format!("processor {cpu} is beyond the system's limit"));
    }
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET write inside it (cpu is checked above);
    // sched_setaffinity reads it through a pointer to this local.
    let r = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if r == 0 {
        Ok(())
    } else {
        Err(format!(
            "cannot pin the synthesis thread to processor {cpu}: {}",
            std::io::Error::last_os_error()
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timer_slack_is_set_for_the_calling_thread_only() {
        // SAFETY: PR_GET_TIMERSLACK reads no memory and returns the value.
        let get = || unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, 0, 0, 0, 0) };
        let default = get();
        let tight = std::thread::spawn(move || (tight_timer_slack(), get()))
            .join()
            .unwrap();
        assert_eq!(tight, (true, 1));
        assert_eq!(get(), default, "other threads keep theirs");
    }

    #[test]
    fn pinning_to_a_processor_this_thread_may_use_works_and_a_missing_one_is_refused() {
        std::thread::spawn(|| {
            // SAFETY: sched_getcpu has no arguments.
            let cpu = unsafe { libc::sched_getcpu() };
            assert!(cpu >= 0);
            pin_current_thread(cpu as usize).unwrap();
            let status = std::fs::read_to_string("/proc/thread-self/status").unwrap();
            let allowed = status
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .unwrap()
                .trim()
                .to_string();
            assert_eq!(allowed, cpu.to_string());
            let e = pin_current_thread(5000).unwrap_err();
            assert!(e.contains("beyond"), "{e}");
        })
        .join()
        .unwrap();
    }
}
