//! Stored messages written before the proto cleanup of issue #16, rewritten to the current
//! `lavira.v1` form by a schema migration (`sqlite.rs`).
//!
//! The store keeps messages as protobuf bytes: a decision (`decisions.decision`), the
//! answer to an observation (`observations.response`, a decision inside) and the episode's
//! configuration (`episodes.config`). Three changes do not decode as the new form:
//! `Decision.action` and `StageUsage.stage` were strings (fields 6 and 1, now reserved; the
//! enums took new numbers), and the configuration's `model_user` was the label of that name
//! (now field 13: without it a re-loaded episode would send another `user` to the models).
//! `StageUsage.cost_usd` became optional with its number kept: an old 0 reads as unknown,
//! except on a cache hit, which is known to cost nothing.
//!
//! Each rewrite decodes the bytes twice: as the new message (the old fields are unknown to
//! it and skipped) and as the old fields alone, then merges them.
use lavira_proto::v1 as pb;
use prost::Message;

/// The fields of an old `Decision` that the new one cannot read.
#[derive(Clone, PartialEq, prost::Message)]
struct OldDecision {
    #[prost(string, tag = "6")]
    action: String,
    #[prost(message, repeated, tag = "18")]
    usage: Vec<OldStageUsage>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct OldStageUsage {
    #[prost(string, tag = "1")]
    stage: String,
}

/// The old `ObserveResponse`'s decision, as bytes to rewrite.
#[derive(Clone, PartialEq, prost::Message)]
struct OldObserveResponse {
    #[prost(bytes = "vec", optional, tag = "2")]
    decision: Option<Vec<u8>>,
}

fn action(old: &str) -> pb::DecisionAction {
    match old {
        "navigate" => pb::DecisionAction::Navigate,
        "backtrack" => pb::DecisionAction::Backtrack,
        "stop" => pb::DecisionAction::Stop,
        _ => pb::DecisionAction::Unspecified,
    }
}

fn stage(old: &str) -> pb::Stage {
    match old {
        "language_action" => pb::Stage::LanguageAction,
        "vision_action" => pb::Stage::VisionAction,
        _ => pb::Stage::Unspecified,
    }
}

fn upgrade_decision_message(bytes: &[u8]) -> Result<pb::Decision, prost::DecodeError> {
    let mut d = pb::Decision::decode(bytes)?;
    let old = OldDecision::decode(bytes)?;
    if d.action == 0 {
        d.action = action(&old.action).into();
    }
    for (u, o) in d.usage.iter_mut().zip(&old.usage) {
        if u.stage == 0 {
            u.stage = stage(&o.stage).into();
        }
        if u.cache_hit && u.cost_usd.is_none() {
            u.cost_usd = Some(0.0);
        }
    }
    Ok(d)
}

/// An old `decisions.decision` in the current form.
pub fn upgrade_decision(bytes: &[u8]) -> Result<Vec<u8>, prost::DecodeError> {
    Ok(upgrade_decision_message(bytes)?.encode_to_vec())
}

/// An old `observations.response` in the current form.
pub fn upgrade_response(bytes: &[u8]) -> Result<Vec<u8>, prost::DecodeError> {
    let mut r = pb::ObserveResponse::decode(bytes)?;
    if let Some(d) = OldObserveResponse::decode(bytes)?.decision {
        r.decision = Some(upgrade_decision_message(&d)?);
    }
    Ok(r.encode_to_vec())
}

/// An old `episodes.config` in the current form: the label `model_user` becomes the field
/// (the label stays, as the client's own).
pub fn upgrade_config(bytes: &[u8]) -> Result<Vec<u8>, prost::DecodeError> {
    let mut c = pb::CreateEpisodeRequest::decode(bytes)?;
    if c.model_user.is_none() {
        c.model_user = c.labels.get("model_user").cloned();
    }
    Ok(c.encode_to_vec())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;

    /// The old wire form's tail of a `Decision`: field 6 and the usage entries as bytes.
    #[derive(Clone, PartialEq, prost::Message)]
    struct OldDecisionTail {
        #[prost(string, tag = "6")]
        action: String,
        #[prost(bytes = "vec", repeated, tag = "18")]
        usage: Vec<Vec<u8>>,
    }

    /// A decision as the previous version encoded it: `action` a string, each usage entry
    /// with its stage as a string and `cost_usd` 0 left out.
    pub(crate) fn old_decision(index: u32, action: &str, usage: &[(&str, bool, f64)]) -> Vec<u8> {
        let mut bytes = pb::Decision {
            index,
            time_unix_s: 1.5e9,
            direction: if action == "navigate" {
                "front".into()
            } else {
                String::new()
            },
            ..Default::default()
        }
        .encode_to_vec();
        let usage = usage
            .iter()
            .map(|&(stage, cache_hit, cost)| {
                let mut u = pb::StageUsage {
                    profile: "p".into(),
                    cache_hit,
                    cost_usd: (cost != 0.0).then_some(cost),
                    attempts: 1,
                    ..Default::default()
                }
                .encode_to_vec();
                u.extend(
                    OldStageUsage {
                        stage: stage.into(),
                    }
                    .encode_to_vec(),
                );
                u
            })
            .collect();
        bytes.extend(
            OldDecisionTail {
                action: action.into(),
                usage,
            }
            .encode_to_vec(),
        );
        bytes
    }

    /// An observation's answer as the previous version encoded it, carrying `decision`.
    pub(crate) fn old_response(step: u32, decision: Vec<u8>) -> Vec<u8> {
        let mut bytes = pb::ObserveResponse {
            step,
            ..Default::default()
        }
        .encode_to_vec();
        bytes.extend(
            OldObserveResponse {
                decision: Some(decision),
            }
            .encode_to_vec(),
        );
        bytes
    }

    #[test]
    fn an_old_decision_reads_with_enums_and_an_honest_cost() {
        let old = old_decision(
            2,
            "navigate",
            &[
                ("language_action", false, 0.25),
                ("vision_action", true, 0.0),
                ("vision_action", false, 0.0),
            ],
        );
        let d = pb::Decision::decode(upgrade_decision(&old).unwrap().as_slice()).unwrap();
        assert_eq!(d.index, 2);
        assert_eq!(d.time_unix_s, 1.5e9);
        assert_eq!(d.direction, "front");
        assert_eq!(d.action(), pb::DecisionAction::Navigate);
        let stages: Vec<_> = d.usage.iter().map(|u| u.stage()).collect();
        assert_eq!(
            stages,
            [
                pb::Stage::LanguageAction,
                pb::Stage::VisionAction,
                pb::Stage::VisionAction
            ]
        );
        let costs: Vec<_> = d.usage.iter().map(|u| u.cost_usd).collect();
        // Reported cost kept; a hit costs nothing; an old 0 otherwise is unknown.
        assert_eq!(costs, [Some(0.25), Some(0.0), None]);
        assert!(d.usage.iter().all(|u| u.profile == "p" && u.attempts == 1));
    }

    #[test]
    fn an_old_response_carries_its_decision_upgraded() {
        let old = old_response(5, old_decision(0, "backtrack", &[]));
        let r = pb::ObserveResponse::decode(upgrade_response(&old).unwrap().as_slice()).unwrap();
        assert_eq!(r.step, 5);
        let d = r.decision.unwrap();
        assert_eq!(d.action(), pb::DecisionAction::Backtrack);
        // Without a decision the answer is unchanged.
        let plain = pb::ObserveResponse {
            step: 3,
            ..Default::default()
        }
        .encode_to_vec();
        assert_eq!(upgrade_response(&plain).unwrap(), plain);
    }

    #[test]
    fn the_model_user_label_becomes_the_field() {
        let old = pb::CreateEpisodeRequest {
            instruction: "go".into(),
            labels: [("model_user".to_string(), "eval-7".to_string())].into(),
            ..Default::default()
        };
        let c = pb::CreateEpisodeRequest::decode(
            upgrade_config(&old.encode_to_vec()).unwrap().as_slice(),
        )
        .unwrap();
        assert_eq!(c.model_user.as_deref(), Some("eval-7"));
        assert_eq!(
            c.labels.get("model_user").map(String::as_str),
            Some("eval-7")
        );
        let none = pb::CreateEpisodeRequest::decode(
            upgrade_config(&pb::CreateEpisodeRequest::default().encode_to_vec())
                .unwrap()
                .as_slice(),
        )
        .unwrap();
        assert_eq!(none.model_user, None);
    }
}
