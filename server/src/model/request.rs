//! The provider-neutral chat request and its OpenAI chat-completions wire form.

use base64::Engine as _;
use bytes::Bytes;
use serde_json::{Value, json};

use super::profile::{Detail, ModelProfile, Provider, StructuredOutput};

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
            self.sampling.max_tokens = Some(profile.output_cap());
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
            // Strict only where the provider enforces it; Gemini gets its schema subset.
            (
                StructuredOutput::JsonSchema,
                ResponseFormat::JsonSchema {
                    name,
                    schema,
                    strict,
                },
            ) => ResponseFormat::JsonSchema {
                name,
                schema: match profile.provider {
                    Provider::Gemini => super::schema_rules::for_gemini(&schema),
                    _ => schema,
                },
                strict: strict && profile.provider.enforces_strict_schemas(),
            },
            (StructuredOutput::JsonSchema, f) => f,
        };
        self
    }

    /// The OpenAI chat-completions body (`POST {base_url}/chat/completions`) as a value
    /// (parsed back from [`ChatRequest::wire_body`], so both always agree).
    pub fn to_wire(&self, profile: &ModelProfile) -> Value {
        serde_json::from_slice(&self.wire_body(profile)).unwrap_or(Value::Null)
    }

    /// The JSON body as sent. Written straight into one buffer sized up front: images are
    /// base64-encoded in place, with no intermediate `Value` tree or string copies (the
    /// images are most of a body's megabytes).
    pub fn wire_body(&self, profile: &ModelProfile) -> Bytes {
        let images: usize = self
            .messages
            .iter()
            .flat_map(|m| &m.parts)
            .map(|p| match p {
                Part::Image(img) => img.bytes.len() / 3 * 4 + 160,
                Part::Text(t) => t.len() + 40,
            })
            .sum();
        let mut w = BodyWriter(Vec::with_capacity(images + 4096));
        w.raw("{\"model\":");
        w.string(&profile.model);
        w.raw(",\"messages\":[");
        for (i, m) in self.messages.iter().enumerate() {
            if i > 0 {
                w.raw(",");
            }
            w.raw("{\"role\":");
            w.string(m.role.as_str());
            w.raw(",\"content\":");
            match m.parts.as_slice() {
                // A single text part goes as a plain string: some servers (older vLLM,
                // Ollama) handle that better for system and assistant messages.
                [Part::Text(t)] => w.string(t),
                parts => {
                    w.raw("[");
                    for (j, p) in parts.iter().enumerate() {
                        if j > 0 {
                            w.raw(",");
                        }
                        match p {
                            Part::Text(t) => {
                                w.raw("{\"type\":\"text\",\"text\":");
                                w.string(t);
                                w.raw("}");
                            }
                            Part::Image(img) => {
                                let detail = img.detail.unwrap_or(profile.image_policy.detail);
                                w.raw("{\"type\":\"image_url\",\"image_url\":{\"url\":");
                                w.data_url(&img.mime, &img.bytes);
                                w.raw(",\"detail\":");
                                w.string(detail.as_str());
                                w.raw("}}");
                            }
                        }
                    }
                    w.raw("]");
                }
            }
            w.raw("}");
        }
        w.raw("]");
        let cap = self.sampling.max_tokens.unwrap_or(profile.output_cap());
        if profile.openai_reasoning() {
            // OpenAI's reasoning models refuse `max_tokens` and any temperature but 1.
            w.raw(",\"max_completion_tokens\":");
            w.value(&json!(cap));
        } else {
            w.raw(",\"temperature\":");
            w.value(&json!(
                self.sampling.temperature.unwrap_or(profile.temperature)
            ));
            w.raw(",\"max_tokens\":");
            w.value(&json!(cap));
        }
        if let Some(top_p) = self.sampling.top_p {
            w.raw(",\"top_p\":");
            w.value(&json!(top_p));
        }
        if let Some(seed) = self.sampling.seed {
            w.raw(",\"seed\":");
            w.value(&json!(seed));
        }
        match &self.response_format {
            ResponseFormat::Text => {}
            ResponseFormat::JsonObject => {
                w.raw(",\"response_format\":{\"type\":\"json_object\"}");
            }
            ResponseFormat::JsonSchema {
                name,
                schema,
                strict,
            } => {
                w.raw(",\"response_format\":");
                w.value(&json!({"type": "json_schema", "json_schema": {"name": name, "schema": schema, "strict": strict}}));
            }
        }
        if let Some(user) = &self.user {
            w.raw(",\"user\":");
            w.string(user);
        }
        w.raw("}");
        Bytes::from(w.0)
    }
}

/// Appends JSON to a byte buffer. Writing JSON into a `Vec` cannot fail, so serde's
/// (impossible) errors are dropped rather than threaded through.
struct BodyWriter(Vec<u8>);

impl BodyWriter {
    fn raw(&mut self, s: &str) {
        self.0.extend_from_slice(s.as_bytes());
    }

    /// A JSON string, escaped.
    fn string(&mut self, s: &str) {
        let _ = serde_json::to_writer(&mut self.0, s);
    }

    fn value(&mut self, v: &Value) {
        let _ = serde_json::to_writer(&mut self.0, v);
    }

    /// `"data:<mime>;base64,<bytes>"`: the base64 alphabet needs no JSON escaping, so it
    /// is encoded directly into the buffer.
    fn data_url(&mut self, mime: &str, bytes: &[u8]) {
        self.string(&format!("data:{mime};base64,"));
        // Reopen the string: drop its closing quote.
        self.0.pop();
        let b64 = base64::engine::general_purpose::STANDARD;
        let start = self.0.len();
        let n = base64::encoded_len(bytes.len(), true).unwrap_or(0);
        self.0.resize(start + n, 0);
        if let Some(out) = self.0.get_mut(start..)
            && b64.encode_slice(bytes, out).is_err()
        {
            self.0.truncate(start);
        }
        self.0.push(b'"');
    }
}

/// The parts of a chat-completions response the layer uses.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatResponse {
    pub text: String,
    /// `model` of the response (may differ from the requested one, e.g. a dated snapshot).
    pub response_model: Option<String>,
    pub usage: super::usage::Usage,
    /// `choices[0].finish_reason` was `length`: the answer hit the output cap.
    pub truncated: bool,
}

/// Reads `choices[0].message.content` (a string, or an array of text parts) and usage.
pub fn parse_response(body: &Value) -> Result<ChatResponse, String> {
    let choice = body.get("choices").and_then(|c| c.get(0));
    let truncated = choice
        .and_then(|c| c.get("finish_reason"))
        .and_then(Value::as_str)
        == Some("length");
    let message = choice
        .and_then(|c| c.get("message"))
        .ok_or("response has no choices[0].message")?;
    let text = match message.get("content") {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Array(parts)) => parts
            .iter()
            .filter_map(|p| p.get("text").and_then(Value::as_str))
            .collect::<Vec<_>>()
            .join(""),
        // A thinking model that used its whole cap thinking may send no content at all.
        _ if truncated => String::new(),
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
        truncated,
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
    fn wire_body_escapes_text_and_carries_image_bytes_exactly() {
        let profile = ModelProfile::new("http://x/v1", "m\"odel");
        let jpeg: Vec<u8> = (0..=255u8).cycle().take(1000).collect();
        let req = ChatRequest {
            messages: vec![
                Message::text(Role::System, "say \"hi\"\n\tthen stop \\ é 🙂"),
                Message {
                    role: Role::User,
                    parts: vec![
                        Part::Text("line\u{1}".into()),
                        Part::Image(ImagePart {
                            bytes: Bytes::from(jpeg.clone()),
                            mime: "image/jpeg".into(),
                            width: 2,
                            height: 2,
                            detail: None,
                        }),
                    ],
                },
            ],
            sampling: Sampling {
                temperature: Some(0.25),
                max_tokens: Some(7),
                top_p: Some(0.5),
                seed: Some(3),
            },
            response_format: ResponseFormat::JsonObject,
            user: Some("ep\"1".into()),
            ..Default::default()
        };
        let body = req.wire_body(&profile);
        let w: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(w["model"], "m\"odel");
        assert_eq!(
            w["messages"][0]["content"],
            "say \"hi\"\n\tthen stop \\ é 🙂"
        );
        assert_eq!(w["messages"][1]["content"][0]["text"], "line\u{1}");
        let url = w["messages"][1]["content"][1]["image_url"]["url"]
            .as_str()
            .unwrap();
        let b64 = url.strip_prefix("data:image/jpeg;base64,").unwrap();
        assert_eq!(
            base64::engine::general_purpose::STANDARD
                .decode(b64)
                .unwrap(),
            jpeg
        );
        assert_eq!(w["temperature"], 0.25);
        assert_eq!(w["max_tokens"], 7);
        assert_eq!(w["top_p"], 0.5);
        assert_eq!(w["seed"], 3);
        assert_eq!(w["response_format"]["type"], "json_object");
        assert_eq!(w["user"], "ep\"1");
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
        let cut = parse_response(
            &json!({"choices": [{"finish_reason": "length", "message": {"content": null}}]}),
        )
        .unwrap();
        assert!(cut.truncated && cut.text.is_empty());
        let whole = parse_response(
            &json!({"choices": [{"finish_reason": "stop", "message": {"content": "{}"}}]}),
        )
        .unwrap();
        assert!(!whole.truncated);
    }
}
