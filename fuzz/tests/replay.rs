//! The seed corpus (fuzz/seed_corpus.sh fills fuzz/corpus/ from tests/data) replayed through
//! every fuzz target: every file through every target, not only its own format's, since a
//! reader must survive any bytes. Fails on a panic that escapes a reader. The test command
//! (scripts/test) makes the corpus and runs this on a stable toolchain.

use std::path::PathBuf;

#[test]
fn every_seed_through_every_target_without_a_panic() {
    let corpus = std::env::var_os("FLYSCAN_FUZZ_CORPUS").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("corpus"),
        PathBuf::from,
    );
    assert!(
        corpus.is_dir(),
        "no seed corpus at {}: run fuzz/seed_corpus.sh first",
        corpus.display()
    );
    let started = std::time::Instant::now();
    let replay = flyscan_fuzz::replay(flyscan_fuzz::TARGETS, std::slice::from_ref(&corpus))
        .unwrap_or_else(|e| panic!("read {}: {e}", corpus.display()));
    assert!(
        replay.files >= 50,
        "only {} seeds in {}",
        replay.files,
        corpus.display()
    );
    let report: Vec<String> = replay
        .crashes
        .iter()
        .map(|c| format!("{} on {}: {}", c.target, c.input.display(), c.message))
        .collect();
    assert!(report.is_empty(), "panics:\n{}", report.join("\n"));
    eprintln!(
        "{} seeds x {} targets = {} runs in {:.1} s, no panic",
        replay.files,
        flyscan_fuzz::TARGETS.len(),
        replay.runs,
        started.elapsed().as_secs_f64()
    );
}
