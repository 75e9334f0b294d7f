//! Getting a JSON value out of whatever a model wrote.
//!
//! Models wrap JSON in prose and code fences and leave trailing commas even when asked
//! for a schema. Extraction tries, in order: the whole text, each fenced block, and each
//! balanced `{…}` / `[…]` span; each candidate is retried with trailing commas removed.

use serde_json::Value;

/// The placeholder a repair template uses for what was wrong.
pub const REPAIR_ERROR_PLACEHOLDER: &str = "{error}";

/// Finds the first JSON object or array in `text`.
pub fn extract_json(text: &str) -> Result<Value, String> {
    let mut candidates: Vec<&str> = vec![text.trim()];
    candidates.extend(fenced_blocks(text));
    candidates.extend(balanced_spans(text));
    for c in &candidates {
        if c.is_empty() {
            continue;
        }
        if let Ok(v) = serde_json::from_str::<Value>(c)
            && (v.is_object() || v.is_array())
        {
            return Ok(v);
        }
        let cleaned = strip_trailing_commas(c);
        if let Ok(v) = serde_json::from_str::<Value>(&cleaned)
            && (v.is_object() || v.is_array())
        {
            return Ok(v);
        }
    }
    if text.trim().is_empty() {
        Err("the answer was empty; expected a JSON object".to_owned())
    } else {
        Err("no JSON object found in the answer".to_owned())
    }
}

/// Extracts and validates. The error says what was wrong, for the repair message.
pub fn parse_structured<T>(
    text: &str,
    validator: &dyn Fn(&Value) -> Result<T, String>,
) -> Result<T, String> {
    let v = extract_json(text)?;
    validator(&v)
}

/// The repair message: the template with `{error}` replaced (appended when the template
/// has no placeholder, so the model is always told what was wrong).
pub fn repair_message(template: &str, error: &str) -> String {
    if template.contains(REPAIR_ERROR_PLACEHOLDER) {
        template.replace(REPAIR_ERROR_PLACEHOLDER, error)
    } else {
        format!("{}\n\n{error}", template.trim_end())
    }
}

/// Contents of ``` fenced blocks (with or without a language tag).
fn fenced_blocks(text: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(start) = rest.find("```") {
        let after = &rest[start + 3..];
        // Skip the info string (e.g. `json`) up to the end of the line.
        let body_start = after.find('\n').map(|i| i + 1).unwrap_or(0);
        let body = &after[body_start..];
        match body.find("```") {
            Some(end) => {
                out.push(body[..end].trim());
                rest = &body[end + 3..];
            }
            None => {
                // An unclosed fence (answer cut off): take the rest.
                out.push(body.trim());
                break;
            }
        }
    }
    out
}

/// Balanced `{…}` and `[…]` spans, scanning strings correctly, in order of appearance.
fn balanced_spans(text: &str) -> Vec<&str> {
    let bytes = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let open = bytes[i];
        if (open == b'{' || open == b'[')
            && let Some(end) = matching_close(bytes, i)
        {
            out.push(&text[i..=end]);
            i = end + 1;
            continue;
        }
        i += 1;
    }
    out
}

/// Index of the bracket closing the one at `start`, if any.
fn matching_close(bytes: &[u8], start: usize) -> Option<usize> {
    let mut depth: usize = 0;
    let mut in_str = false;
    let mut escaped = false;
    for (j, &b) in bytes.iter().enumerate().skip(start) {
        if in_str {
            match b {
                _ if escaped => escaped = false,
                b'\\' => escaped = true,
                b'"' => in_str = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_str = true,
            b'{' | b'[' => depth += 1,
            b'}' | b']' => {
                depth = depth.checked_sub(1)?;
                if depth == 0 {
                    return Some(j);
                }
            }
            _ => {}
        }
    }
    None
}

/// Removes commas that are followed (after whitespace) by `}` or `]`, outside strings.
fn strip_trailing_commas(s: &str) -> String {
    let chars: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut in_str = false;
    let mut escaped = false;
    for (i, &c) in chars.iter().enumerate() {
        if in_str {
            out.push(c);
            match c {
                _ if escaped => escaped = false,
                '\\' => escaped = true,
                '"' => in_str = false,
                _ => {}
            }
            continue;
        }
        if c == '"' {
            in_str = true;
        }
        if c == ',' {
            let next = chars.iter().skip(i + 1).find(|c| !c.is_whitespace());
            if matches!(next, Some('}') | Some(']')) {
                continue;
            }
        }
        out.push(c);
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn plain_json() {
        assert_eq!(extract_json(r#" {"a": 1} "#).unwrap(), json!({"a": 1}));
    }

    #[test]
    fn fenced_with_prose() {
        let t = "Sure! Here is the action:\n```json\n{\"action\": \"stop\"}\n```\nHope that helps.";
        assert_eq!(extract_json(t).unwrap(), json!({"action": "stop"}));
    }

    #[test]
    fn prose_around_braces_with_strings_containing_braces() {
        let t = r#"I think {"reason": "the door } is left", "bbox_2d": [1, 2, 3, 4]} is best"#;
        assert_eq!(
            extract_json(t).unwrap(),
            json!({"reason": "the door } is left", "bbox_2d": [1, 2, 3, 4]})
        );
    }

    #[test]
    fn trailing_commas() {
        let t = "```\n{\"a\": [1, 2,], \"b\": \"x,]\",}\n```";
        assert_eq!(extract_json(t).unwrap(), json!({"a": [1, 2], "b": "x,]"}));
    }

    #[test]
    fn garbage_is_an_error() {
        assert!(extract_json("I cannot help with that.").is_err());
        assert!(extract_json("").is_err());
        assert!(extract_json("{ unclosed").is_err());
    }

    #[test]
    fn validator_error_passes_through() {
        let v = |v: &Value| {
            v.get("action")
                .and_then(Value::as_str)
                .map(str::to_owned)
                .ok_or_else(|| "missing field `action`".to_owned())
        };
        assert_eq!(
            parse_structured("{\"x\":1}", &v).unwrap_err(),
            "missing field `action`"
        );
        assert_eq!(
            parse_structured("{\"action\":\"stop\"}", &v).unwrap(),
            "stop"
        );
    }

    #[test]
    fn repair_message_fills_placeholder() {
        assert_eq!(
            repair_message("Wrong: {error}. Again.", "bad"),
            "Wrong: bad. Again."
        );
        assert_eq!(repair_message("Fix it.", "bad"), "Fix it.\n\nbad");
    }
}
