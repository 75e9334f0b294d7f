//! The provider-neutral chat request and its OpenAI chat-completions wire form.

use base64::Engine as _;
use bytes::Bytes;
use serde_json::{Map, Value, json};

use super::profile::{Detail, ModelProfile, StructuredOutput};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    System,
    User,
    Assistant,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        }
    }
}

/// An encoded image (JPEG/PNG bytes) with its declared size.
#[derive(Debug, Clone, PartialEq)]
pub struct ImagePart {
    pub bytes: Bytes,
    /// e.g. `image/jpeg`.
    pub mime: String,
    pub width: u32,
    pub height: u32,
    /// `None` → the profile's `image_policy.detail`.
    pub detail: Option<Detail>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    Text(String),
    Image(ImagePart),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub role: Role,
    pub parts: Vec<Part>,
}

impl Message {
    pub fn text(role: Role, text: impl Into<String>) -> Self {
        Message {
            role,
            parts: vec![Part::Text(text.into())],
        }
    }
}

/// Sampling parameters; `None` → the profile's value (temperature, max_tokens) or the
/// provider's default (top_p, seed).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Sampling {
    pub temperature: Option<f64>,
    pub max_tokens: Option<u32>,
    pub top_p: Option<f64>,
    pub seed: Option<u64>,
}

/// What shape of answer is asked for.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum ResponseFormat {
    #[default]
    Text,
    /// Any JSON object.
    JsonObject,
    /// A JSON schema; `name` is the stage name when the façade sends it.
    JsonSchema {
        name: String,
        schema: Value,
        strict: bool,
    },
}

/// A chat-completions request, before profile defaults are applied.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ChatRequest {
    pub messages: Vec<Message>,
    pub sampling: Sampling,
    pub response_format: ResponseFormat,
    /// Sent as OpenAI's `user`; the façade sets it to the episode id (the simulator's
    /// oracle model identifies the episode from it).
    pub user: Option<String>,
    /// Version of the prompt template that produced `messages`; part of the cache key.
    pub prompt_version: String,
}

impl ChatRequest {
    /// Applies the profile's defaults and structured-output support, so that what is
    /// hashed for the cache is exactly what is sent.
    pub fn resolve(mut self, profile: &ModelProfile) -> ChatRequest {
        if self.sampling.temperature.is_none() {
            self.sampling.temperature = Some(profile.temperature);
        }
        if self.sampling.max_tokens.is_none() {
            self.sampling.max_tokens = Some(profile.max_tokens);
        }
        for m in &mut self.messages {
            for p in &mut m.parts {
                if let Part::Image(img) = p
                    && img.detail.is_none()
                {
                    img.detail = Some(profile.image_policy.detail);
                }
            }
        }
        self.response_format = match (profile.structured_output, self.response_format) {
            (_, ResponseFormat::Text) => ResponseFormat::Text,
            (StructuredOutput::None, _) => ResponseFormat::Text,
            (StructuredOutput::JsonObject, _) => ResponseFormat::JsonObject,
            (StructuredOutput::JsonSchema, f) => f,
        };
        self
    }

    /// The OpenAI chat-completions body (`POST {base_url}/chat/completions`).
    pub fn to_wire(&self, profile: &ModelProfile) -> Value {
        let b64 = base64::engine::general_purpose::STANDARD;
        let messages: Vec<Value> = self
            .messages
            .iter()
            .map(|m| {
                // A single text part goes as a plain string: some servers (older vLLM,
                // Ollama) handle that better for system and assistant messages.
                let content = match m.parts.as_slice() {
                    [Part::Text(t)] => Value::String(t.clone()),
                    parts => Value::Array(
                        parts
                            .iter()
                            .map(|p| match p {
                                Part::Text(t) => json!({"type": "text", "text": t}),
                                Part::Image(img) => {
                                    let detail = img.detail.unwrap_or(profile.image_policy.detail);
                                    json!({
                                        "type": "image_url",
                                        "image_url": {
                                            "url": format!("data:{};base64,{}", img.mime, b64.encode(&img.bytes)),
                                            "detail": detail.as_str(),
                                        }
                                    })
                                }
                            })
                            .collect(),
                    ),
                };
                json!({"role": m.role.as_str(), "content": content})
            })
            .collect();
        let mut body = Map::new();
        body.insert("model".into(), Value::String(profile.model.clone()));
        body.insert("messages".into(), Value::Array(messages));
        body.insert(
            "temperature".into(),
            json!(self.sampling.temperature.unwrap_or(profile.temperature)),
        );
        body.insert(
            "max_tokens".into(),
            json!(self.sampling.max_tokens.unwrap_or(profile.max_tokens)),
        );
        if let Some(top_p) = self.sampling.top_p {
            body.insert("top_p".into(), json!(top_p));
        }
        if let Some(seed) = self.sampling.seed {
            body.insert("seed".into(), json!(seed));
        }
        match &self.response_format {
            ResponseFormat::Text => {}
            ResponseFormat::JsonObject => {
                body.insert("response_format".into(), json!({"type": "json_object"}));
            }
            ResponseFormat::JsonSchema {
                name,
                schema,
                strict,
            } => {
                body.insert(
                    "response_format".into(),
                    json!({"type": "json_schema", "json_schema": {"name": name, "schema": schema, "strict": strict}}),
                );
            }
        }
        if let Some(user) = &self.user {
            body.insert("user".into(), Value::String(user.clone()));
        }
        Value::Object(body)
    }
}

/// The parts of a chat-completions response the layer uses.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatResponse {
    pub text: String,
    /// `model` of the response (may differ from the requested one, e.g. a dated snapshot).
    pub response_model: Option<String>,
    pub usage: super::usage::Usage,
}

/// Reads `choices[0].message.content` (a string, or an array of text parts) and usage.
pub fn parse_response(body: &Value) -> Result<ChatResponse, String> {
    let message = body
        .get("choices")
        .and_then(|c| c.get(0))
        .and_then(|c| c.get("message"))
        .ok_or("response has no choices[0].message")?;
    let text = match message.get("content") {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Array(parts)) => parts
            .iter()
            .filter_map(|p| p.get("text").and_then(Value::as_str))
            .collect::<Vec<_>>()
            .join(""),
        _ => {
            // Some reasoning servers put the answer in `reasoning_content` only when
            // content is null; surface that rather than failing outright.
            match message.get("reasoning_content").and_then(Value::as_str) {
                Some(s) => s.to_owned(),
                None => return Err("response choices[0].message.content is missing".into()),
            }
        }
    };
    Ok(ChatResponse {
        text,
        response_model: body.get("model").and_then(Value::as_str).map(str::to_owned),
        usage: super::usage::parse_usage(body),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn wire_body_has_images_user_and_schema() {
        let mut profile = ModelProfile::new("http://x/v1", "m");
        profile.image_policy.detail = Detail::Low;
        let req = ChatRequest {
            messages: vec![Message {
                role: Role::User,
                parts: vec![
                    Part::Text("go".into()),
                    Part::Image(ImagePart {
                        bytes: Bytes::from_static(b"\xff\xd8abc"),
                        mime: "image/jpeg".into(),
                        width: 2,
                        height: 2,
                        detail: None,
                    }),
                ],
            }],
            response_format: ResponseFormat::JsonSchema {
                name: "vision_action".into(),
                schema: json!({"type": "object"}),
                strict: true,
            },
            user: Some("ep-1".into()),
            ..Default::default()
        }
        .resolve(&profile);
        let w = req.to_wire(&profile);
        assert_eq!(w["model"], "m");
        assert_eq!(w["user"], "ep-1");
        assert_eq!(w["response_format"]["json_schema"]["name"], "vision_action");
        let img = &w["messages"][0]["content"][1]["image_url"];
        assert_eq!(img["url"], "data:image/jpeg;base64,/9hhYmM=");
        assert_eq!(img["detail"], "low");
        assert_eq!(w["max_tokens"], 1024);
    }

    #[test]
    fn structured_output_follows_profile_support() {
        let mut profile = ModelProfile::new("http://x/v1", "m");
        let req = ChatRequest {
            response_format: ResponseFormat::JsonSchema {
                name: "s".into(),
                schema: json!({}),
                strict: true,
            },
            ..Default::default()
        };
        profile.structured_output = StructuredOutput::None;
        assert!(
            req.clone()
                .resolve(&profile)
                .to_wire(&profile)
                .get("response_format")
                .is_none()
        );
        profile.structured_output = StructuredOutput::JsonObject;
        assert_eq!(
            req.resolve(&profile).to_wire(&profile)["response_format"]["type"],
            "json_object"
        );
    }

    #[test]
    fn parses_content_string_and_parts() {
        let r = parse_response(
            &json!({"model": "m-2024", "choices": [{"message": {"content": "hi"}}]}),
        )
        .unwrap();
        assert_eq!(r.text, "hi");
        assert_eq!(r.response_model.as_deref(), Some("m-2024"));
        let r = parse_response(&json!({"choices": [{"message": {"content": [{"type": "text", "text": "a"}, {"type": "text", "text": "b"}]}}]})).unwrap();
        assert_eq!(r.text, "ab");
        assert!(parse_response(&json!({"choices": []})).is_err());
    }
}
