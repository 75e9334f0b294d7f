//! Giving freed memory back to the system.
//!
//! The server binary's allocator is jemalloc (`#[global_allocator]` in `main.rs`). glibc
//! kept what a thread freed in that thread's arena, so a server that ended a thousand
//! episodes kept most of their pages resident until it called `malloc_trim`, an `unsafe`
//! FFI call. jemalloc purges unused dirty pages by itself after `dirty_decay_ms`, set to
//! one second at build time (`JEMALLOC_SYS_WITH_MALLOC_CONF` in `.cargo/config.toml`), and
//! its background threads, started here through `tikv-jemalloc-ctl`'s safe API, do it while
//! no allocation happens as well, so an idle server shrinks too.
//!
//! Measured with `lavira load --episodes 1000 --observations 1 --concurrency 8 --warmup 200`
//! (release build, the 2-core machine): jemalloc 68 MiB after the warm-up, 546 MiB with
//! 1000 episodes active, 86 MiB 1.5 s after all ended (73 MiB after 20 s); glibc with two
//! arenas and `malloc_trim` 83 / 672 / 96 (95) MiB. mimalloc, tried before, kept far more
//! (debug build, 300 episodes: 603 MiB after all ended against glibc's 80).

/// Starts jemalloc's background purging threads; a server without them still purges, but
/// only when it allocates. Called once at start-up by the binary.
#[cfg(feature = "jemalloc")]
pub fn start_background_purge() -> Result<(), tikv_jemalloc_ctl::Error> {
    tikv_jemalloc_ctl::background_thread::write(true)
}
