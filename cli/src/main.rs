//! `owas`: the command line of the owas library (replay, train, eval, the ROS 2 node,
//! benchmarks), with its terminal progress bars and PNG plots.

mod bench;
mod cmd;
mod logging;
mod plot;
mod progress;

use clap::Parser;

/// Keeps freed tensor buffers in the heap for reuse, for the commands that train. A training
/// step allocates and frees maps of several MB hundreds of times; with glibc's defaults the
/// largest are mmap'd and unmapped each time and the heap's free top is trimmed, so the pages
/// are faulted in again at every step (measured: about a fifth of a step). Long-running
/// commands (the node) keep the defaults, so their memory can shrink, and so does any process
/// whose environment already tunes malloc.
fn tune_allocator(cmd: &cmd::Command) {
    let trains = matches!(cmd, cmd::Command::Train(_) | cmd::Command::Bench(_));
    let user_tuned = std::env::vars_os().any(|(k, _)| {
        let k = k.to_string_lossy();
        k.starts_with("MALLOC_") || k == "GLIBC_TUNABLES"
    });
    if !trains || user_tuned {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters and takes the allocator's own locks.
    unsafe {
        // Large blocks come from the heap instead of fresh mappings (thread arenas still map
        // blocks over their 64 MiB heap size), and the free top of the heap is kept.
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
    }
}

fn main() -> std::process::ExitCode {
    logging::init();
    let cli = cmd::Cli::parse();
    tune_allocator(&cli.command);
    match cmd::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
