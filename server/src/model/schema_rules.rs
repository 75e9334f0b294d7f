//! The JSON-schema subsets providers enforce, and the one adaptation between them.
//!
//! OpenAI's strict structured outputs take a subset of JSON Schema: every object lists all
//! its properties in `required` and sets `additionalProperties: false`, and only some
//! keywords are known (openai.com, "Structured Outputs", supported schemas). Gemini's
//! `responseSchema` is an OpenAPI 3.0 subset: one `type` per node, no
//! `additionalProperties`, and `propertyOrdering` to fix the order keys are written in
//! (ai.google.dev, "Structured output"). The stages write schemas valid under OpenAI's
//! rules; [`for_gemini`] turns one into Gemini's form.
use serde_json::{Map, Value};

/// Keywords OpenAI's strict mode accepts.
const OPENAI_KEYWORDS: &[&str] = &[
    "type",
    "properties",
    "required",
    "additionalProperties",
    "items",
    "enum",
    "const",
    "anyOf",
    "description",
    "minItems",
    "maxItems",
    "minimum",
    "maximum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "multipleOf",
    "pattern",
    "format",
];

/// Keywords of Gemini's schema subset.
const GEMINI_KEYWORDS: &[&str] = &[
    "type",
    "format",
    "description",
    "nullable",
    "enum",
    "maxItems",
    "minItems",
    "properties",
    "required",
    "propertyOrdering",
    "items",
    "anyOf",
    "minimum",
    "maximum",
];

/// What makes `schema` unusable under OpenAI's strict mode (empty: it is valid).
pub fn openai_strict_violations(schema: &Value) -> Vec<String> {
    let mut out = Vec::new();
    if schema.get("type").and_then(Value::as_str) != Some("object") {
        out.push("the root must be an object".into());
    }
    walk(schema, "$", &mut out, &|node, path, out| {
        check_keywords(node, path, OPENAI_KEYWORDS, out);
        if node.get("type").and_then(Value::as_str) == Some("object") {
            if node.get("additionalProperties") != Some(&Value::Bool(false)) {
                out.push(format!("{path}: additionalProperties must be false"));
            }
            let keys = property_keys(node);
            let required = string_list(node.get("required"));
            if keys != required {
                out.push(format!(
                    "{path}: required must list every property in order ({keys:?} vs {required:?})"
                ));
            }
        }
    });
    out
}

/// What makes `schema` fall outside Gemini's subset (empty: it is valid).
pub fn gemini_violations(schema: &Value) -> Vec<String> {
    let mut out = Vec::new();
    walk(schema, "$", &mut out, &|node, path, out| {
        check_keywords(node, path, GEMINI_KEYWORDS, out);
        if node.get("type").is_some_and(|t| !t.is_string()) {
            out.push(format!("{path}: type must be a single string"));
        }
        if node.get("type").and_then(Value::as_str) == Some("object")
            && property_keys(node) != string_list(node.get("propertyOrdering"))
        {
            out.push(format!("{path}: propertyOrdering must list the properties"));
        }
    });
    out
}

/// `schema` in Gemini's form: `additionalProperties` dropped, `propertyOrdering` set to the
/// properties' order (so reasoning is still written before the answer).
pub fn for_gemini(schema: &Value) -> Value {
    match schema {
        Value::Object(m) => {
            let mut out = Map::new();
            for (k, v) in m {
                match k.as_str() {
                    "additionalProperties" => {}
                    "properties" => {
                        let props = v
                            .as_object()
                            .map(|p| {
                                p.iter()
                                    .map(|(name, s)| (name.clone(), for_gemini(s)))
                                    .collect::<Map<_, _>>()
                            })
                            .unwrap_or_default();
                        out.insert(k.clone(), Value::Object(props));
                    }
                    "items" => {
                        out.insert(k.clone(), for_gemini(v));
                    }
                    _ => {
                        out.insert(k.clone(), v.clone());
                    }
                }
            }
            if out.get("type").and_then(Value::as_str) == Some("object") {
                let order: Vec<Value> =
                    property_keys(schema).into_iter().map(Value::from).collect();
                out.insert("propertyOrdering".into(), Value::Array(order));
            }
            Value::Object(out)
        }
        other => other.clone(),
    }
}

type Check<'a> = dyn Fn(&Value, &str, &mut Vec<String>) + 'a;

/// Visits every schema node (the root, properties, items).
fn walk(node: &Value, path: &str, out: &mut Vec<String>, check: &Check<'_>) {
    check(node, path, out);
    if let Some(props) = node.get("properties").and_then(Value::as_object) {
        for (k, v) in props {
            walk(v, &format!("{path}.{k}"), out, check);
        }
    }
    if let Some(items) = node.get("items") {
        walk(items, &format!("{path}[]"), out, check);
    }
}

fn check_keywords(node: &Value, path: &str, allowed: &[&str], out: &mut Vec<String>) {
    if let Some(m) = node.as_object() {
        for k in m.keys() {
            if !allowed.contains(&k.as_str()) {
                out.push(format!("{path}: keyword {k:?} is not supported"));
            }
        }
    }
}

fn property_keys(node: &Value) -> Vec<String> {
    node.get("properties")
        .and_then(Value::as_object)
        .map(|p| p.keys().cloned().collect())
        .unwrap_or_default()
}

fn string_list(v: Option<&Value>) -> Vec<String> {
    v.and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(Value::as_str)
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn every_stage_schema_is_strict_for_openai_and_adapts_to_gemini() {
        let dirs: Vec<String> = ["front", "left", "right", "back"]
            .map(String::from)
            .to_vec();
        let mut schemas = Vec::new();
        for ids in [&[][..], &[0, 2, 5][..]] {
            for stop in [true, false] {
                schemas.push(crate::language_action::schema(&dirs, ids, stop));
            }
        }
        for point in [false, true] {
            for reason_first in [false, true] {
                schemas.push(crate::vision_action::schema(point, reason_first));
            }
        }
        for s in &schemas {
            assert_eq!(openai_strict_violations(s), Vec::<String>::new(), "{s}");
            let g = for_gemini(s);
            assert_eq!(gemini_violations(&g), Vec::<String>::new(), "{g}");
            assert_eq!(g["propertyOrdering"], json!(property_keys(s)));
        }
    }

    #[test]
    fn the_rules_catch_what_providers_refuse() {
        // The planner schema as it was: optional fields, not listed in `required`.
        let old = json!({
            "type": "object",
            "properties": {"action": {"type": "string"}, "waypoint_id": {"type": "integer"}},
            "required": ["action"],
            "additionalProperties": false
        });
        assert_eq!(openai_strict_violations(&old).len(), 1);
        let open =
            json!({"type": "object", "properties": {"a": {"type": "string"}}, "required": ["a"]});
        assert!(openai_strict_violations(&open)[0].contains("additionalProperties"));
        let nullable = json!({"type": ["string", "null"]});
        assert!(
            gemini_violations(&nullable)
                .iter()
                .any(|v| v.contains("single string"))
        );
        assert!(!gemini_violations(&open).is_empty(), "no propertyOrdering");
    }
}
