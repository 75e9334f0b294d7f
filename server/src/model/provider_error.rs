//! What a provider's error answer becomes. Tenants get a stable code and our request id;
//! the provider's body goes to the server log only, with anything key-like masked: OpenAI's
//! 401 and 429 bodies carry the tail of the operator's key and the organisation id.

/// A provider error as tenants see it: `provider_error: unauthorized (request 7f3a…)`.
/// The id is in the server's log line with the (masked) body.
pub fn describe(status: u16, request_id: &str) -> String {
    format!("provider_error: {} (request {request_id})", code(status))
}

/// A new id for one provider error, short enough to quote.
pub fn new_request_id() -> String {
    let mut id = uuid::Uuid::new_v4().simple().to_string();
    id.truncate(16);
    id
}

/// The stable code of an HTTP status from a provider.
pub fn code(status: u16) -> &'static str {
    match status {
        400 => "bad_request",
        401 => "unauthorized",
        402 => "payment_required",
        403 => "forbidden",
        404 => "not_found",
        408 => "timeout",
        409 => "conflict",
        413 => "too_large",
        422 => "unprocessable",
        429 => "rate_limited",
        500..=599 => "server_error",
        _ => "http_error",
    }
}

/// Runs this long of key-ish characters (letters, digits, `+/=_-*`) with a digit in them
/// are masked whatever they look like: keys, hex and base64 tokens.
const LONG_RUN: usize = 20;

/// `text` with key-like parts replaced by `***`: `sk-…`, `org-…` and similar prefixed ids,
/// the token after `Bearer`, already-masked key tails (`****abcd`), and any long run of
/// hex or base64 characters containing a digit.
pub fn mask_secrets(text: &str) -> String {
    const PREFIXES: [&str; 8] = ["sk-", "sk_", "pk-", "rk-", "org-", "org_", "proj_", "key-"];
    let mut out = String::with_capacity(text.len());
    let mut after_bearer = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if after_bearer && !c.is_whitespace() {
            // The credential, up to the next blank, dots and all (a JWT).
            let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
            out.push_str("***");
            rest = &rest[end..];
            after_bearer = false;
            continue;
        }
        if !is_token_char(c) {
            out.push(c);
            rest = &rest[c.len_utf8()..];
            if !c.is_whitespace() {
                after_bearer = false;
            }
            continue;
        }
        let end = rest
            .char_indices()
            .find(|&(_, c)| !is_token_char(c))
            .map_or(rest.len(), |(i, _)| i);
        let run = &rest[..end];
        rest = &rest[end..];
        let lower = run.to_ascii_lowercase();
        let prefixed = PREFIXES.iter().find(|p| lower.starts_with(*p));
        if let Some(p) = prefixed {
            out.push_str(&run[..p.len()]);
            out.push_str("***");
        } else if run.contains("**")
            || (run.len() >= LONG_RUN && run.chars().any(|c| c.is_ascii_digit()))
        {
            out.push_str("***");
        } else {
            out.push_str(run);
        }
        after_bearer = lower == "bearer";
    }
    out
}

fn is_token_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '*' | '+' | '/' | '=')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_like_parts_are_masked_and_prose_is_kept() {
        let body = r#"{"error": {"message": "Incorrect API key provided: sk-proj-********************Qx9z. You can find your API key at https://platform.openai.com/account/api-keys.", "type": "invalid_request_error", "code": "invalid_api_key"}, "organization": "org-AbC123dEf456"} Authorization: Bearer abc.def tok 0123456789abcdef0123456789abcdef aGVsbG8gd29ybGQgdGhpcyBpcyBiYXNlNjQ1="#;
        let masked = mask_secrets(body);
        for secret in [
            "Qx9z",
            "proj-",
            "AbC123dEf456",
            "abc.def",
            "0123456789abcdef",
            "aGVsbG8",
        ] {
            assert!(!masked.contains(secret), "{secret} in {masked}");
        }
        for kept in [
            "Incorrect API key provided: sk-***.",
            "org-***",
            "Bearer ***",
            "invalid_api_key",
            "platform.openai.com/account/api-keys",
        ] {
            assert!(masked.contains(kept), "{kept} not in {masked}");
        }
    }

    #[test]
    fn tenants_get_a_code_and_an_id() {
        let id = new_request_id();
        assert_eq!(id.len(), 16);
        assert_eq!(
            describe(401, "7f3a"),
            "provider_error: unauthorized (request 7f3a)"
        );
        assert_eq!(code(503), "server_error");
        assert_eq!(code(418), "http_error");
    }
}
