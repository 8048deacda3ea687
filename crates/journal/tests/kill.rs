//! `kill -9` at random points while a process appends: after each restart the journal holds
//! every record that was acknowledged, none twice, none corrupt, and the sequence numbers go
//! on. The writer is this test binary itself, started again with `JOURNAL_WRITER_DIR` set
//! (so the real `Journal` runs in a real process that really dies).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mapdelta_journal::{read_records, FsyncPolicy, Journal, JournalConfig};

const WRITER_ENV: &str = "JOURNAL_WRITER_DIR";

fn config() -> JournalConfig {
    JournalConfig {
        fsync: FsyncPolicy::EveryRecord,
        // Small segments, so the kills also land around rotations.
        max_segment_bytes: 4096,
        max_segments: 1000,
    }
}

fn payload(seq: u64) -> Vec<u8> {
    // Varying lengths, so torn writes cut records of every size.
    let pad = "x".repeat((seq % 97) as usize);
    format!("{{\"seq\":{seq},\"pad\":\"{pad}\"}}").into_bytes()
}

/// The writer process: appends until killed, printing `ack N` (stderr) after each append
/// returned.
#[test]
fn writer_process() {
    let Some(dir) = std::env::var_os(WRITER_ENV) else {
        return; // Only runs when started by the test below.
    };
    let (mut journal, _) = Journal::open(Path::new(&dir), config()).expect("open");
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        let seq = journal.next_seq();
        let got = journal.append(&payload(seq)).expect("append");
        assert_eq!(got, seq);
        // On stderr: libtest writes its own lines to stdout.
        eprintln!("ack {seq}");
    }
}

/// A small deterministic generator for the kill delays.
fn next(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

#[test]
fn records_acknowledged_before_a_kill_9_survive_it() {
    if std::env::var_os(WRITER_ENV).is_some() {
        return;
    }
    let t = tempfile::tempdir().expect("tempdir");
    let exe = std::env::current_exe().expect("test binary");
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let mut acked_total: u64 = 0;
    let trials = 24;
    let started = Instant::now();
    for trial in 0..trials {
        let mut child = Command::new(&exe)
            .args([
                "--exact",
                "writer_process",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env(WRITER_ENV, t.path())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn the writer");
        let stdout = child.stderr.take().expect("stderr");
        let reader = std::thread::Builder::new()
            .name("writer-acks".into())
            .spawn(move || {
                // Only whole lines count: the kill can cut the last one short.
                let mut acks = Vec::new();
                let mut reader = BufReader::new(stdout);
                let mut line = Vec::new();
                while matches!(reader.read_until(b'\n', &mut line), Ok(n) if n > 0) {
                    let whole = line.last() == Some(&b'\n');
                    let text = String::from_utf8_lossy(&line);
                    if let (true, Some(n)) = (whole, text.trim_end().strip_prefix("ack ")) {
                        acks.push(n.parse::<u64>().expect("ack number"));
                    }
                    line.clear();
                }
                acks
            })
            .expect("spawn the ack reader");
        // Let it write for 30..330 ms (so it has appended something), then SIGKILL.
        std::thread::sleep(Duration::from_millis(30 + next(&mut rng) % 300));
        child.kill().expect("kill -9");
        let _ = child.wait();
        let acks = reader.join().expect("reader");
        assert!(
            acks.windows(2).all(|w| w[1] == w[0] + 1),
            "trial {trial}: acks in order"
        );
        if let Some(&first) = acks.first() {
            assert_eq!(
                first, acked_total,
                "trial {trial}: numbers continue after a restart"
            );
        }

        let records = read_records(t.path(), 0).expect("read");
        for (i, r) in records.iter().enumerate() {
            assert_eq!(r.seq, i as u64, "trial {trial}: no gap, no duplicate");
            assert_eq!(
                r.payload,
                payload(r.seq),
                "trial {trial}: record {} intact",
                r.seq
            );
        }
        let kept = records.len() as u64;
        let last_ack = acks.last().map_or(acked_total, |&a| a + 1);
        assert!(
            kept >= last_ack,
            "trial {trial}: {kept} records kept, {last_ack} acknowledged"
        );
        // Reopening cuts a torn tail and continues after the last whole record.
        let (j, rec) = Journal::open(t.path(), config()).expect("reopen");
        assert_eq!(j.next_seq(), kept, "trial {trial}: {rec:?}");
        assert!(rec.damaged.is_empty(), "trial {trial}: {rec:?}");
        acked_total = kept;
        drop(j);
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "the trials take too long"
        );
    }
    println!("{trials} kills, {acked_total} records kept and checked");
    assert!(acked_total > trials, "the writers appended: {acked_total}");
}
