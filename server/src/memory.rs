//! The process's allocator: mimalloc, because it gives freed memory back on its own.
//!
//! With glibc's allocator, what a thread freed stays in that thread's arena, so a server
//! that ended a thousand episodes kept most of their pages resident (measured: 549 MiB
//! after ending 1000 episodes that had taken it from 60 to 689 MiB); the service then
//! capped the arenas at two and called `malloc_trim` after episodes left, both through
//! `unsafe` FFI. mimalloc purges the pages it frees itself, a short delay after they
//! empty, and needs no call from us; being the `#[global_allocator]`, it serves every
//! binary that links this library (the server, its tests, `lavira demo`). Figures under
//! `lavira load`: README "Memory".

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
