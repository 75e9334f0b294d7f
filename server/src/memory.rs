//! Giving freed memory back to the system.
//!
//! glibc keeps what a thread freed in that thread's arena, so a server that ended a
//! thousand episodes kept most of their pages resident (measured: 549 MiB after ending
//! 1000 episodes that had taken it from 60 to 689 MiB). `malloc_trim` hands free pages of
//! every arena back; the server calls it shortly after episodes leave memory. It also
//! caps the arenas at two: with one per thread that touched the heap (the blocking pool
//! runs dozens), each keeps its own fragments (measured: 165 MiB after the same 1000
//! episodes ended, against 93 MiB with two arenas; the same RSS with all active).
//!
//! The one module besides `robot_action/fmm/avx512.rs` allowed `unsafe`: std has no safe
//! wrapper for these two glibc calls, and mimalloc as the global allocator (safe to
//! declare) kept far more resident under `lavira load` (300 episodes, debug build:
//! 356 MiB after the warm-up against 81, 603 MiB still after all ended against 80).
#![allow(unsafe_code)]

/// Returns free heap pages to the system (glibc); a no-op elsewhere.
pub fn release_free_pages() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own free lists under its locks; it
    // takes no pointers from us and is safe to call from any thread at any time.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Limits the allocator's arenas (glibc). Called once at start-up, before the runtime's
/// threads exist; a no-op elsewhere.
pub fn limit_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter (under the allocator's own lock);
    // M_ARENA_MAX takes any positive value.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}
