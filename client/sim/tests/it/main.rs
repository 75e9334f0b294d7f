//! The integration tests of `lavira-sim`, one binary (one link) for all of them.

mod oracle_closed_loop;
mod oracle_http;
