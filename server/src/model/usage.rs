//! Token usage as the provider reported it, and its cost.
//!
//! Costs are kept as integer picodollars (1e-12 USD) so that ledger totals are exact
//! sums of per-call costs, whatever order they are added in.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::profile::Prices;

/// Token counts of one call. `None`: the provider did not report it (unknown, not zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Usage {
    /// Prompt tokens, cached ones included.
    pub input_tokens: Option<u64>,
    /// The part of `input_tokens` served from the provider's prompt cache.
    pub cached_input_tokens: Option<u64>,
    pub output_tokens: Option<u64>,
}

impl Usage {
    /// Every figure known.
    pub fn is_complete(&self) -> bool {
        self.input_tokens.is_some() && self.output_tokens.is_some()
    }

    /// Input + output tokens, when both are known.
    pub fn total_tokens(&self) -> Option<u64> {
        Some(self.input_tokens?.saturating_add(self.output_tokens?))
    }

    /// Sums figure by figure; a figure unknown in either is unknown in the sum.
    pub fn add(&self, other: &Usage) -> Usage {
        fn add(a: Option<u64>, b: Option<u64>) -> Option<u64> {
            Some(a?.saturating_add(b?))
        }
        Usage {
            input_tokens: add(self.input_tokens, other.input_tokens),
            cached_input_tokens: add(self.cached_input_tokens, other.cached_input_tokens),
            output_tokens: add(self.output_tokens, other.output_tokens),
        }
    }

    pub fn zero() -> Usage {
        Usage {
            input_tokens: Some(0),
            cached_input_tokens: Some(0),
            output_tokens: Some(0),
        }
    }
}

fn u64_at(v: &Value, path: &[&str]) -> Option<u64> {
    let mut cur = v;
    for k in path {
        cur = cur.get(k)?;
    }
    cur.as_u64()
}

/// Reads usage from an OpenAI/vLLM/SGLang/Ollama-shaped body (`usage.prompt_tokens`,
/// `usage.completion_tokens`, `usage.prompt_tokens_details.cached_tokens`) or a
/// Gemini-shaped one (`usageMetadata.promptTokenCount`, `candidatesTokenCount`,
/// `cachedContentTokenCount`). Missing figures stay `None`.
pub fn parse_usage(body: &Value) -> Usage {
    if let Some(u) = body.get("usage").filter(|u| u.is_object()) {
        return Usage {
            input_tokens: u64_at(u, &["prompt_tokens"]),
            cached_input_tokens: u64_at(u, &["prompt_tokens_details", "cached_tokens"]),
            output_tokens: u64_at(u, &["completion_tokens"]),
        };
    }
    if let Some(u) = body.get("usageMetadata").filter(|u| u.is_object()) {
        return Usage {
            input_tokens: u64_at(u, &["promptTokenCount"]),
            cached_input_tokens: u64_at(u, &["cachedContentTokenCount"]),
            output_tokens: u64_at(u, &["candidatesTokenCount"]),
        };
    }
    Usage::default()
}

/// USD as integer picodollars.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Hash, Serialize, Deserialize,
)]
pub struct Cost(pub u64);

impl Cost {
    pub const ZERO: Cost = Cost(0);
    const PICO_PER_USD: f64 = 1e12;

    pub fn from_usd(usd: f64) -> Cost {
        if usd.is_finite() && usd > 0.0 {
            Cost((usd * Self::PICO_PER_USD).round() as u64)
        } else {
            Cost(0)
        }
    }

    pub fn usd(self) -> f64 {
        self.0 as f64 / Self::PICO_PER_USD
    }

    pub fn saturating_add(self, o: Cost) -> Cost {
        Cost(self.0.saturating_add(o.0))
    }
}

/// Prices per token in picodollars, rounded once from USD per million tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TokenPrices {
    pub input: u64,
    pub cached_input: u64,
    pub output: u64,
}

impl From<Prices> for TokenPrices {
    fn from(p: Prices) -> Self {
        // USD per 1e6 tokens → picodollars per token: × 1e12 / 1e6.
        let per_token = |usd_per_m: f64| Cost::from_usd(usd_per_m / 1e6).0;
        TokenPrices {
            input: per_token(p.input),
            cached_input: per_token(p.cached_input),
            output: per_token(p.output),
        }
    }
}

impl TokenPrices {
    /// Cost of a call with this usage: uncached input at the input price, cached input at
    /// the cached price, output at the output price. `None` when input or output is
    /// unknown; unknown cached tokens are billed at the full input price.
    pub fn cost(&self, u: &Usage) -> Option<Cost> {
        let input = u.input_tokens?;
        let output = u.output_tokens?;
        let cached = u.cached_input_tokens.unwrap_or(0).min(input);
        let pico = (input - cached)
            .saturating_mul(self.input)
            .saturating_add(cached.saturating_mul(self.cached_input))
            .saturating_add(output.saturating_mul(self.output));
        Some(Cost(pico))
    }

    /// Upper bound of a call's cost: every input token uncached.
    pub fn estimate(&self, input_tokens: u64, output_tokens: u64) -> Cost {
        Cost(
            input_tokens
                .saturating_mul(self.input)
                .saturating_add(output_tokens.saturating_mul(self.output)),
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn openai_with_cached_tokens() {
        let u = parse_usage(
            &json!({"usage": {"prompt_tokens": 2006, "completion_tokens": 300, "total_tokens": 2306, "prompt_tokens_details": {"cached_tokens": 1920}}}),
        );
        assert_eq!(
            u,
            Usage {
                input_tokens: Some(2006),
                cached_input_tokens: Some(1920),
                output_tokens: Some(300)
            }
        );
    }

    #[test]
    fn vllm_without_details_leaves_cached_unknown() {
        let u = parse_usage(
            &json!({"usage": {"prompt_tokens": 10, "completion_tokens": 5, "prompt_tokens_details": null}}),
        );
        assert_eq!(
            u,
            Usage {
                input_tokens: Some(10),
                cached_input_tokens: None,
                output_tokens: Some(5)
            }
        );
    }

    #[test]
    fn gemini_shape() {
        let u = parse_usage(
            &json!({"usageMetadata": {"promptTokenCount": 700, "candidatesTokenCount": 40, "cachedContentTokenCount": 512, "totalTokenCount": 740}}),
        );
        assert_eq!(
            u,
            Usage {
                input_tokens: Some(700),
                cached_input_tokens: Some(512),
                output_tokens: Some(40)
            }
        );
        let u = parse_usage(
            &json!({"usageMetadata": {"promptTokenCount": 7, "candidatesTokenCount": 4}}),
        );
        assert_eq!(u.cached_input_tokens, None);
    }

    #[test]
    fn absent_usage_is_unknown() {
        assert_eq!(parse_usage(&json!({"choices": []})), Usage::default());
        assert_eq!(parse_usage(&json!({"usage": null})), Usage::default());
    }

    #[test]
    fn cached_tokens_billed_at_cached_price() {
        let p = TokenPrices::from(Prices {
            input: 2.5,
            cached_input: 1.25,
            output: 10.0,
        });
        assert_eq!(p.input, 2_500_000);
        let u = Usage {
            input_tokens: Some(1000),
            cached_input_tokens: Some(400),
            output_tokens: Some(100),
        };
        // 600 × 2.5e-6 + 400 × 1.25e-6 + 100 × 1e-5 = 0.0015 + 0.0005 + 0.001 = 0.003
        assert_eq!(p.cost(&u), Some(Cost::from_usd(0.003)));
        assert_eq!(
            p.cost(&Usage {
                output_tokens: None,
                ..u
            }),
            None
        );
    }
}
