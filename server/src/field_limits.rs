//! The size limits of the API's strings and repeated fields, in one place, and the checks
//! that name the field. Each limit is documented next to its field in `navigation.proto`.
//!
//! Every field a tenant can fill has a bound, so one request cannot make the server hold,
//! store or later list more than these allow; and no error message echoes more than
//! [`ECHO_CHARS`] characters of what the tenant sent (a 10 KB id echoed whole outgrows a
//! client's metadata limit and turns NOT_FOUND into RESOURCE_EXHAUSTED).
use crate::error::ServiceError;

/// `CreateEpisodeRequest.instruction`: RxR instructions in Hindi or Telugu exceed 4 KiB.
pub const MAX_INSTRUCTION_BYTES: usize = 16 * 1024;
/// `CameraRig.views` and `ObserveRequest.views`.
pub const MAX_VIEWS: usize = 16;
/// `CameraView.name` and `ViewImages.name`.
pub const MAX_VIEW_NAME_BYTES: usize = 32;
/// `CameraRig.directions`: each of front/left/right/back at most once.
pub const MAX_DIRECTIONS: usize = 4;
/// `StageProfiles.*`: profile names from the server's configuration.
pub const MAX_PROFILE_NAME_BYTES: usize = 64;
/// `GroundTruth.reference_path`: dense RxR paths have hundreds of points.
pub const MAX_REFERENCE_PATH_POINTS: usize = 10_000;
/// `CreateEpisodeRequest.labels`.
pub const MAX_LABELS: usize = 64;
pub const MAX_LABEL_KEY_BYTES: usize = 128;
pub const MAX_LABEL_VALUE_BYTES: usize = 1024;
/// `CreateEpisodeRequest.model_user`: what a label value allowed when it was the label
/// `model_user`.
pub const MAX_MODEL_USER_BYTES: usize = 1024;
/// `EpisodeLimits.max_decisions` and `max_steps`: they bound the trace and the stored
/// observations, which are returned whole.
pub const MAX_DECISIONS: u32 = 1_000;
pub const MAX_STEPS: u32 = 100_000;
/// Episode ids (the server issues 32 hex digits) and tenant ids.
pub const MAX_ID_BYTES: usize = 64;
/// `ListEpisodesRequest.page_token`.
pub const MAX_PAGE_TOKEN_BYTES: usize = 32;
/// The encoded size a `ListEpisodesResponse` page stops at (it always holds at least one
/// episode): well under the 4 MiB clients accept by default.
pub const MAX_LIST_RESPONSE_BYTES: usize = 1024 * 1024;
/// The most characters of a tenant's string any error message repeats.
pub const ECHO_CHARS: usize = 64;

/// `s` for an error message: at most [`ECHO_CHARS`] characters, marked when cut.
pub fn echo(s: &str) -> String {
    match s.char_indices().nth(ECHO_CHARS) {
        Some((at, _)) => format!("{}… ({} bytes)", &s[..at], s.len()),
        None => s.to_string(),
    }
}

/// A number for an error message, short: exponent form outside 1e-4..1e9 (`1e300`, not
/// three hundred digits), the shortest exact decimal inside.
pub fn number(v: f64) -> String {
    let a = v.abs();
    if a.is_finite() && a != 0.0 && !(1e-4..1e9).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Refuses a string longer than `max` bytes.
pub fn check_bytes(field: &str, s: &str, max: usize) -> Result<(), ServiceError> {
    if s.len() > max {
        return Err(ServiceError::invalid(
            field,
            format!("is {} bytes; at most {max}", s.len()),
        ));
    }
    Ok(())
}

/// Refuses more than `max` entries.
pub fn check_count(field: &str, n: usize, max: usize) -> Result<(), ServiceError> {
    if n > max {
        return Err(ServiceError::invalid(
            field,
            format!("has {n} entries; at most {max}"),
        ));
    }
    Ok(())
}

/// An episode id from a request: required and no longer than any id the server issues.
pub fn check_episode_id(field: &str, id: &str) -> Result<(), ServiceError> {
    if id.is_empty() {
        return Err(ServiceError::invalid(field, "is required"));
    }
    check_bytes(field, id, MAX_ID_BYTES)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn echoes_are_cut_on_a_character_boundary() {
        assert_eq!(echo("front"), "front");
        let long = "é".repeat(10_000);
        let e = echo(&long);
        assert!(e.chars().count() < ECHO_CHARS + 20, "{e}");
        assert!(e.ends_with("(20000 bytes)"), "{e}");
    }

    #[test]
    fn checks_name_the_field() {
        let err = check_bytes("instruction", &"x".repeat(10), 4).unwrap_err();
        assert_eq!(err.field(), Some("instruction"));
        let err = check_count("labels", 65, MAX_LABELS).unwrap_err();
        assert_eq!(err.field(), Some("labels"));
        assert_eq!(
            check_episode_id("id", &"a".repeat(10_240))
                .unwrap_err()
                .field(),
            Some("id")
        );
        check_episode_id("id", "0123456789abcdef0123456789abcdef").unwrap();
    }
}
