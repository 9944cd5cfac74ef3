//! mlockall(MCL_FUTURE) changes the whole process, so it gets a test binary of its own: the
//! other tests never run with locked memory.

use runtime::rt::{RtError, RtRequest, apply_to_current_thread};

fn locked_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmLck:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

#[test]
fn memory_lock_is_applied_or_explained_and_done_once() {
    let req = RtRequest {
        lock_memory: true,
        ..RtRequest::default()
    };
    let first = apply_to_current_thread(&req);
    let second = apply_to_current_thread(&req);
    assert_eq!(first.mlockall, second.mlockall, "process-wide: one answer");
    match first.mlockall {
        Ok(()) => {
            assert_eq!(first.warning(), None);
            let kb = locked_kb().expect("VmLck in /proc/self/status");
            assert!(kb > 0, "mlockall reported success but VmLck is 0");
        }
        Err(RtError::NotPermitted { what, .. }) => {
            assert_eq!(what, "mlockall");
            assert!(first.warning().unwrap().contains("ulimit -l"));
            assert_eq!(locked_kb().unwrap_or(0), 0);
        }
        Err(other) => panic!("unexpected mlockall outcome {other:?}"),
    }
}
