//! Giving freed heap memory back to the operating system once a burst of load is over.
//!
//! glibc's allocator keeps the pages of freed blocks (request buffers, batch tensors) in its
//! per-thread arenas, so the resident set stays at its peak long after an overload. A lane
//! calls [`release_free_memory`] once every lane has been idle for [`IDLE_TRIM`] following work
//! (src/scheduler/queue.rs); under steady load the queue never idles that long and it is not
//! called. On other platforms it does nothing.
//!
//! `malloc_trim` gives back the free pages inside every arena, but it shrinks only the main
//! arena from its top: a thread arena's free top chunk stays resident until a `free` finds it
//! above the trim threshold, which glibc raises to twice the largest freed mmap'd block (ONNX
//! Runtime's batch tensors). So the server keeps all threads on the main arena
//! ([`use_one_arena`]), and the idle trim returns everything free. Measured with
//! `tests/overload.rs` (docs/RELIABILITY.md, "Overload"): the anonymous RSS after the load,
//! against before it, was +0.4 to +0.7 MiB in 4 runs, against −4.9 to +19.7 MiB in 8 runs with
//! glibc's default of 8 arenas per core (two levels, about 20 MiB apart, by whether a thread
//! arena held a large free top).
use std::time::Duration;

/// How long a lane waits with an empty queue, after serving, before it trims the heap.
pub const IDLE_TRIM: Duration = Duration::from_millis(200);

/// Returns the free pages of every malloc arena to the OS (`malloc_trim(0)`); true when glibc
/// reports that memory was released.
pub fn release_free_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: malloc_trim takes no pointers and only walks the allocator's own arenas
        // under their locks; it is safe to call from any thread at any time.
        unsafe { libc::malloc_trim(0) != 0 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Puts every thread on the main malloc arena (`mallopt(M_ARENA_MAX, 1)`), unless the
/// environment sets glibc's own `MALLOC_ARENA_MAX` or `GLIBC_TUNABLES`, which then win. Call
/// it before any thread starts. Returns whether it was applied.
pub fn use_one_arena() -> bool {
    if std::env::var_os("MALLOC_ARENA_MAX").is_some() || std::env::var_os("GLIBC_TUNABLES").is_some() {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt takes no pointers; it only sets a parameter of the allocator.
        unsafe { libc::mallopt(libc::M_ARENA_MAX, 1) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn trimming_after_freeing_is_harmless_and_repeatable() {
        let blocks: Vec<Vec<u8>> = (0..64).map(|i| vec![i as u8; 1 << 16]).collect();
        assert_eq!(blocks.iter().map(|b| usize::from(b[0])).sum::<usize>(), (0..64).sum::<usize>());
        drop(blocks);
        super::release_free_memory();
        super::release_free_memory();
        let again = vec![7u8; 1 << 20];
        assert!(again.iter().all(|&b| b == 7));
    }
}
