//! A full disk while a checkpoint is written: the training fails with an error naming the
//! file, the previous checkpoint stays complete, and resuming once there is room ends
//! bit-identical to an uninterrupted run. The disk fills by a file-size limit
//! (RLIMIT_FSIZE, with SIGXFSZ ignored, so a write past it fails with EFBIG as a full disk's
//! fails with ENOSPC); its own test binary, as the limit holds for the whole process.

mod common;
use common::{micro_recipe, rendered_orientations, train_stopped_in_epoch};
use simgap::train;

fn limit_file_size(bytes: u64) {
    let limit = libc::rlimit { rlim_cur: bytes as libc::rlim_t, rlim_max: libc::RLIM_INFINITY };
    // SAFETY: plain libc calls on this process's own limits and signal disposition.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &limit), 0);
    }
}

#[test]
fn a_full_disk_during_a_checkpoint_leaves_the_previous_one_and_resumes_bit_for_bit() {
    let data = rendered_orientations(8, 32);
    let r = micro_recipe(&data, 32, 4);
    let (straight, full) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train::train(&r, straight.path(), false, |_, _, _| {}, |_| {}).unwrap();
    // Two epochs with room (stopped in the third), then no room for a weights file.
    train_stopped_in_epoch(&r, full.path(), 3);
    let weights = std::fs::metadata(full.path().join("checkpoint/weights.safetensors")).unwrap().len();
    limit_file_size(weights / 2);
    let e = train::train(&r, full.path(), true, |_, _, _| {}, |_| {}).unwrap_err().to_string();
    limit_file_size(u64::MAX);
    assert!(e.contains(".safetensors") && (e.contains("too large") || e.contains("No space")), "the error names the file and the cause: {e}");
    let state: train::State = serde_json::from_str(&std::fs::read_to_string(full.path().join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!(state.epoch, 2, "the previous checkpoint is still the last");
    train::train(&r, full.path(), true, |_, _, _| {}, |_| {}).unwrap();
    let bytes = |p: &std::path::Path| std::fs::read(p).unwrap();
    assert!(bytes(&straight.path().join("last.safetensors")) == bytes(&full.path().join("last.safetensors")), "resumed weights must be bit-identical");
}
