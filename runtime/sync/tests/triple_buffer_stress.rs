//! Two real threads hammering one triple buffer: a million publishes of a payload whose 32
//! elements all carry the sequence number, written element by element in place. The reader
//! must never see a torn payload or a sequence number going back, and must end on the last.
#![cfg(not(loom))]

use std::thread;

use midmoe_sync::triple_buffer;

const PUBLISHES: u64 = 1_000_000;

#[test]
fn no_tearing_no_going_back_last_value_seen() {
    let (mut w, mut r) = triple_buffer(&[0u64; 32]);
    let writer = thread::spawn(move || {
        for seq in 1..=PUBLISHES {
            for x in w.input().iter_mut() {
                *x = seq;
            }
            w.publish();
        }
    });
    let mut seen = 0;
    let mut updates = 0u64;
    let mut writer = Some(writer);
    loop {
        if !r.update() {
            match writer.take_if(|w| w.is_finished()) {
                // Joined: every publish happens-before this point, so one more update
                // must take the last value if it was not taken yet.
                Some(done) => {
                    done.join().unwrap();
                    if !r.update() {
                        break;
                    }
                }
                None if writer.is_none() => break,
                // The writer may be descheduled on a busy machine: let it run.
                None => {
                    thread::yield_now();
                    continue;
                }
            }
        }
        updates += 1;
        let value = r.output();
        let seq = value[0];
        assert!(
            value.iter().all(|&x| x == seq),
            "torn payload at {seq}: {value:?}"
        );
        assert!(seq > seen, "went back from {seen} to {seq}");
        seen = seq;
    }
    assert_eq!(seen, PUBLISHES, "the final value was seen");
    assert!(updates >= 1);
}
