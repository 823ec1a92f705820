//! glibc's allocator, tuned for a server that runs the same model calls
//! over and over from a few threads.
//!
//! - glibc serves each allocation above its mmap threshold (128 KiB, rising
//!   to at most 32 MiB as such blocks are freed) with a fresh mapping, and
//!   returns heap tops above 128 KiB to the kernel: every activation of a
//!   model call then costs page faults and zeroing again (a `small` prefix
//!   allocates tensors of 4 to 10 MiB per op). Blocks up to 256 MiB stay on
//!   the heap, and the heap is trimmed only past 1 GiB of free top, so each
//!   request reuses the last one's memory.
//! - Every thread that allocates gets an arena of its own, up to 8 per core,
//!   and each keeps what it freed: with sessions ingested on the blocking
//!   pool's threads, resident memory crept up for minutes (the 5-minute
//!   soak: +9 MiB in its first 2 minutes with the default, +3.5 MiB with
//!   two arenas, then flat). Arenas are capped at one per core.
//!
//! A user's own `GLIBC_TUNABLES` wins: nothing is changed when it is set.

/// Applies the settings above (once is enough; later calls change nothing).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn tune() {
    if std::env::var_os("GLIBC_TUNABLES").is_some() {
        return;
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let arenas = i32::try_from(cores.max(2)).unwrap_or(i32::MAX);
    // SAFETY: mallopt only sets allocator parameters, under the allocator's
    // own lock; arenas that exist already stay, new ones are capped.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_ARENA_MAX, arenas);
    }
}

/// Other allocators keep their defaults.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn tune() {}
