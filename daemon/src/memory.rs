//! Returning freed heap to the OS between cycles.
//!
//! Each cycle registers on short-lived threads, and glibc's malloc gives
//! threads arenas of their own whose freed pages it keeps: the soak
//! benchmark measured the daemon's RSS growing by 3.7 MiB per 1000 cycles
//! while heaptrack saw no leak (61 KiB still allocated at exit, a peak
//! heap of 12 MiB), and with one arena (`MALLOC_ARENA_MAX=1`) RSS stayed
//! flat. `malloc_trim` hands every arena's free pages back.

/// Releases the heap's free pages to the OS (glibc); a no-op elsewhere.
pub fn release_free_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[allow(unsafe_code)]
    // SAFETY: malloc_trim has no preconditions; it only walks malloc's own
    // free lists under malloc's locks, and may be called from any thread.
    unsafe {
        nix::libc::malloc_trim(0);
    }
}
