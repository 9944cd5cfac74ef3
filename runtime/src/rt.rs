//! Real-time setup of the calling thread: SCHED_FIFO priority, pinning to one CPU, and
//! locking the process's memory (no page faults on the hot path). Each part reports what was
//! applied or why not, so a run without the privileges still runs, with one clear warning.

use std::sync::OnceLock;

/// What to ask for; `None`/`false` leaves that part alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtRequest {
    /// SCHED_FIFO priority for this thread (Linux: 1..=99).
    pub fifo_priority: Option<u8>,
    /// The one CPU this thread may run on.
    pub cpu: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: process-wide, done at most once per process.
    pub lock_memory: bool,
}

/// Why one part of the setup was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RtError {
    /// The request did not ask for this part.
    #[error("not requested")]
    NotRequested,
    /// The kernel refused for lack of privilege or limit (EPERM, or ENOMEM from mlockall).
    #[error("{what} not permitted (errno {errno})")]
    NotPermitted {
        /// The part or call, e.g. "mlockall".
        what: &'static str,
        /// The OS error number.
        errno: i32,
    },
    /// The value asked for is out of range (a priority outside 1..=99, a CPU not present).
    #[error("{what}: invalid value (errno {errno})")]
    Invalid {
        /// The part or call.
        what: &'static str,
        /// The OS error number.
        errno: i32,
    },
    /// Any other failure of the call.
    #[error("{what} failed (errno {errno})")]
    Failed {
        /// The part or call.
        what: &'static str,
        /// The OS error number.
        errno: i32,
    },
}

/// What [`apply_to_current_thread`] did: per part, the value applied or why not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtOutcome {
    /// The SCHED_FIFO priority now in effect.
    pub fifo: Result<u8, RtError>,
    /// The CPU this thread is now pinned to.
    pub affinity: Result<usize, RtError>,
    /// Whether the process's memory is locked.
    pub mlockall: Result<(), RtError>,
}

const FIFO: &str = "SCHED_FIFO";
const AFFINITY: &str = "CPU affinity";
const MLOCKALL: &str = "mlockall";

/// Applies `req` to the calling thread. Never panics; anything not applied is in the outcome.
pub fn apply_to_current_thread(req: &RtRequest) -> RtOutcome {
    RtOutcome {
        fifo: req
            .fifo_priority
            .map_or(Err(RtError::NotRequested), set_fifo),
        affinity: req.cpu.map_or(Err(RtError::NotRequested), pin_to_cpu),
        mlockall: if req.lock_memory {
            lock_memory_once()
        } else {
            Err(RtError::NotRequested)
        },
    }
}

impl RtOutcome {
    /// One line naming what was requested but not applied, and how to permit it; `None`
    /// when everything requested was applied (or nothing was requested). Allocates: call it
    /// at start-up, not on a hot path.
    pub fn warning(&self) -> Option<String> {
        let mut parts = Vec::new();
        for err in [self.fifo.err(), self.affinity.err(), self.mlockall.err()]
            .into_iter()
            .flatten()
        {
            if let Some(part) = describe(err) {
                parts.push(part);
            }
        }
        if parts.is_empty() {
            None
        } else {
            Some(format!(
                "warning: real-time setup incomplete, timing will jitter more: {}",
                parts.join("; ")
            ))
        }
    }
}

fn describe(err: RtError) -> Option<String> {
    let hint = |what: &str| match what {
        FIFO => "run as root, or grant CAP_SYS_NICE, or raise `ulimit -r` (RLIMIT_RTPRIO)",
        MLOCKALL => "run as root, or grant CAP_IPC_LOCK, or raise `ulimit -l` (RLIMIT_MEMLOCK)",
        _ => "check the CPU is in this process's allowed set (taskset, cgroup cpuset)",
    };
    match err {
        RtError::NotRequested => None,
        RtError::NotPermitted { what, errno } => Some(format!(
            "{what} not permitted ({}): {}",
            errno_name(errno),
            hint(what)
        )),
        RtError::Invalid { what, errno } => Some(format!(
            "{what} value invalid ({}): {}",
            errno_name(errno),
            match what {
                FIFO => "priority must be 1..=99".to_owned(),
                AFFINITY => format!(
                    "the CPU must be in this process's allowed set ({} usable; see `taskset -p`)",
                    cpu_count()
                ),
                _ => hint(what).to_owned(),
            }
        )),
        RtError::Failed { what, errno } => Some(format!("{what} failed ({})", errno_name(errno))),
    }
}

fn errno_name(errno: i32) -> String {
    match errno {
        libc::EPERM => "EPERM".to_owned(),
        libc::EINVAL => "EINVAL".to_owned(),
        libc::ENOMEM => "ENOMEM".to_owned(),
        libc::EAGAIN => "EAGAIN".to_owned(),
        other => format!("errno {other}"),
    }
}

/// Sets this thread's nice value (SCHED_OTHER weight; Linux applies it per thread). The run
/// gives its expert threads a higher nice than the policy thread, so that on a busy
/// two-core machine the policy's latency — what decides whether chunks keep up — wins.
pub fn set_this_thread_nice(nice: i32) -> Result<(), RtError> {
    // SAFETY: gettid has no preconditions; setpriority on our own thread id.
    let rc = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if rc == 0 {
        Ok(())
    } else {
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        Err(RtError::NotPermitted {
            what: "setpriority",
            errno,
        })
    }
}

/// How many CPUs this process may use (its affinity mask and cgroup quota; at least 1).
/// Reads cgroup files (allocates): call it at start-up, not on a hot path.
pub fn cpu_count() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

fn set_fifo(priority: u8) -> Result<u8, RtError> {
    // SAFETY: plain queries of constants for a valid policy.
    let (min, max) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if !(min..=max).contains(&i32::from(priority)) {
        return Err(RtError::Invalid {
            what: FIFO,
            errno: libc::EINVAL,
        });
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: `param` is a valid sched_param; pthread_self() is the calling, live thread.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    match rc {
        0 => Ok(priority),
        errno => Err(classify(FIFO, errno)),
    }
}

fn pin_to_cpu(cpu: usize) -> Result<usize, RtError> {
    // CPU_SET on an index past the set would be out of bounds: refuse it first.
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(RtError::Invalid {
            what: AFFINITY,
            errno: libc::EINVAL,
        });
    }
    // SAFETY: cpu_set_t is plain bits; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` is below CPU_SETSIZE (checked above), so CPU_SET stays inside `set`.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread
    // (Linux affinity is per thread).
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Ok(cpu)
    } else {
        Err(classify(AFFINITY, last_errno()))
    }
}

/// mlockall is process-wide: the first request does it, later ones get the same answer.
pub(crate) fn lock_memory_once() -> Result<(), RtError> {
    static LOCKED: OnceLock<Result<(), RtError>> = OnceLock::new();
    *LOCKED.get_or_init(|| {
        // SAFETY: mlockall takes only flags; it changes no memory we hold references to.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(())
        } else {
            Err(classify(MLOCKALL, last_errno()))
        }
    })
}

fn classify(what: &'static str, errno: i32) -> RtError {
    match errno {
        libc::EPERM => RtError::NotPermitted { what, errno },
        // mlockall: ENOMEM means RLIMIT_MEMLOCK is too small for the process.
        libc::ENOMEM if what == MLOCKALL => RtError::NotPermitted { what, errno },
        libc::EINVAL => RtError::Invalid { what, errno },
        _ => RtError::Failed { what, errno },
    }
}

fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calling thread's (policy, priority) as the kernel sees it.
    fn current_sched() -> (i32, i32) {
        let mut policy = 0;
        let mut param = libc::sched_param { sched_priority: 0 };
        // SAFETY: both out-pointers are valid; pthread_self() is the live calling thread.
        let rc =
            unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
        assert_eq!(rc, 0);
        (policy, param.sched_priority)
    }

    /// The CPUs the calling thread may run on.
    fn current_affinity() -> Vec<usize> {
        // SAFETY: all-zero is a valid empty cpu_set_t.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        // SAFETY: `set` is writable and of the size passed; pid 0 is the calling thread.
        let rc =
            unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
        assert_eq!(rc, 0);
        // SAFETY: every index is below CPU_SETSIZE.
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
            .collect()
    }

    #[test]
    fn nothing_requested_applies_nothing_and_warns_nothing() {
        let before = (current_sched(), current_affinity());
        let out = apply_to_current_thread(&RtRequest::default());
        assert_eq!(out.fifo, Err(RtError::NotRequested));
        assert_eq!(out.affinity, Err(RtError::NotRequested));
        assert_eq!(out.mlockall, Err(RtError::NotRequested));
        assert_eq!(out.warning(), None);
        assert_eq!((current_sched(), current_affinity()), before);
    }

    #[test]
    fn out_of_range_requests_are_typed_errors() {
        for priority in [0u8, 100, 200] {
            let out = std::thread::spawn(move || {
                let out = apply_to_current_thread(&RtRequest {
                    fifo_priority: Some(priority),
                    ..RtRequest::default()
                });
                assert_eq!(current_sched().0, libc::SCHED_OTHER, "nothing applied");
                out
            })
            .join()
            .unwrap();
            assert!(
                matches!(out.fifo, Err(RtError::Invalid { what: FIFO, .. })),
                "priority {priority}: {:?}",
                out.fifo
            );
            let warning = out.warning().unwrap();
            assert!(
                warning.contains("SCHED_FIFO") && warning.contains("1..=99"),
                "{warning}"
            );
        }
        for cpu in [libc::CPU_SETSIZE as usize, usize::MAX, cpu_count() + 64] {
            let out = apply_to_current_thread(&RtRequest {
                cpu: Some(cpu),
                ..RtRequest::default()
            });
            assert!(
                matches!(out.affinity, Err(RtError::Invalid { what: AFFINITY, .. })),
                "cpu {cpu}: {:?}",
                out.affinity
            );
            assert!(out.warning().unwrap().contains("CPU affinity"));
        }
    }

    #[test]
    fn fifo_and_affinity_in_a_spawned_thread_match_the_kernel() {
        let cpu = cpu_count() - 1;
        let (out, sched, affinity) = std::thread::spawn(move || {
            let out = apply_to_current_thread(&RtRequest {
                fifo_priority: Some(10),
                cpu: Some(cpu),
                lock_memory: false,
            });
            (out, current_sched(), current_affinity())
        })
        .join()
        .unwrap();
        match out.fifo {
            Ok(p) => assert_eq!(sched, (libc::SCHED_FIFO, i32::from(p))),
            Err(RtError::NotPermitted { what: FIFO, .. }) => {
                assert_eq!(sched.0, libc::SCHED_OTHER);
                assert!(out.warning().unwrap().contains("CAP_SYS_NICE"));
            }
            other => panic!("unexpected FIFO outcome {other:?}"),
        }
        // Pinning to a CPU in this process's set is allowed unprivileged; only a cpuset that
        // excludes the last CPU could refuse it.
        match out.affinity {
            Ok(c) => assert_eq!(affinity, vec![c]),
            Err(e) => assert!(matches!(e, RtError::Invalid { .. }), "{e:?}"),
        }
    }
}
