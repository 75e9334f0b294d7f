//! Snapshots of both rendered prompts, so every prompt change shows in review.
#![allow(clippy::unwrap_used)]

use lavira_server::language_action::{
    self, BacktrackMode, HistoryEntry, HistoryMode, LanguageInput, PromptPart, Waypoint,
};
use lavira_server::prompts::PromptSet;
use lavira_server::vision_action::{self, BoxConvention, VisionInput};
use std::f64::consts::{FRAC_PI_2, PI};

/// Renders messages as text, images as `<image NAME>`.
fn show(messages: &[language_action::PromptMessage<&str>]) -> String {
    let mut out = String::new();
    for m in messages {
        out.push_str(if m.system {
            "=== system\n"
        } else {
            "=== user\n"
        });
        for p in &m.parts {
            match p {
                PromptPart::Text(t) => out.push_str(t),
                PromptPart::Image(name) => out.push_str(&format!("<image {name}>")),
            }
            out.push('\n');
        }
    }
    out
}

#[test]
fn language_action_prompt() {
    let prompts = PromptSet::builtin();
    let waypoints = vec![
        Waypoint {
            id: 0,
            x: 0.0,
            y: 0.0,
            description: "start".into(),
        },
        Waypoint {
            id: 1,
            x: 2.5,
            y: -1.25,
            description: "decision 1 position".into(),
        },
    ];
    let input = LanguageInput {
        instruction: "Leave the kitchen through the door on your right and stop at the red armchair.",
        views: ["front", "left", "right", "back"]
            .iter()
            .map(|n| (n.to_string(), *n))
            .collect(),
        headings: vec![0.0, FRAC_PI_2, -FRAC_PI_2, PI],
        history: vec![HistoryEntry {
            index: 0,
            step: 0,
            pose: (0.0, 0.0, 0.0),
            action: "navigate right -> the kitchen door".into(),
            observation_text: "the kitchen door".into(),
            image: Some("history-0"),
        }],
        waypoints: &waypoints,
        history_mode: HistoryMode::ImagesAndActions,
        backtrack: BacktrackMode::Any,
        tried_here: vec![("front".into(), "blocked 0.5 m ahead".into())],
    };
    let rendered = language_action::render(&prompts, &input).unwrap();
    insta::assert_snapshot!(show(&rendered));
}

#[test]
fn vision_action_prompt() {
    let prompts = PromptSet::builtin();
    let visited = vec!["the kitchen door".to_string()];
    let input = VisionInput {
        instruction: "Leave the kitchen through the door on your right and stop at the red armchair.",
        progress: "Left the kitchen; the armchair is next.",
        direction: "left",
        heading: FRAC_PI_2,
        image: "left",
        sent_size: (640, 480),
        visited_targets: &visited,
        convention: BoxConvention::Normalized1000Xyxy,
        want_point: false,
    };
    let rendered = vision_action::render(&prompts, &input).unwrap();
    insta::assert_snapshot!(show(&rendered));
}
