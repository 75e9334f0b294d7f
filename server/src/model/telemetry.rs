//! Tracing spans (OpenTelemetry GenAI names) and Prometheus metrics of model calls.

use std::sync::atomic::AtomicU64;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use tracing::Span;
use tracing::field::Empty;

use super::usage::{Cost, Usage};

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TokenLabels {
    tenant: String,
    profile: String,
    stage: String,
    r#type: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CostLabels {
    tenant: String,
    profile: String,
    stage: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    profile: String,
    stage: String,
    outcome: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabels {
    profile: String,
    stage: String,
}

fn duration_histogram() -> Histogram {
    // 5 ms … ~82 s.
    Histogram::new(exponential_buckets(0.005, 2.0, 15))
}

/// The model layer's metrics. Registered into the caller's registry (which serves
/// `/metrics`); counters get the `_total` suffix from the encoder.
#[derive(Clone)]
pub struct Metrics {
    tokens: Family<TokenLabels, Counter>,
    cost: Family<CostLabels, Counter<f64, AtomicU64>>,
    requests: Family<RequestLabels, Counter>,
    duration: Family<StageLabels, Histogram, fn() -> Histogram>,
    cache_hits: Family<StageLabels, Counter>,
    cache_misses: Family<StageLabels, Counter>,
}

/// Who a call was for.
pub struct CallLabels<'a> {
    pub tenant: &'a str,
    pub profile: &'a str,
    pub stage: &'a str,
}

impl Metrics {
    pub fn register(registry: &mut Registry) -> Metrics {
        let m = Metrics {
            tokens: Family::default(),
            cost: Family::default(),
            requests: Family::default(),
            duration: Family::new_with_constructor(duration_histogram),
            cache_hits: Family::default(),
            cache_misses: Family::default(),
        };
        registry.register(
            "lavira_model_tokens",
            "Tokens reported by model providers, by type (input, cached_input, output)",
            m.tokens.clone(),
        );
        registry.register(
            "lavira_model_cost_usd",
            "Cost of model calls in USD from the profile's prices",
            m.cost.clone(),
        );
        registry.register(
            "lavira_model_requests",
            "Model calls by outcome (cache hits included)",
            m.requests.clone(),
        );
        registry.register(
            "lavira_model_request_duration_seconds",
            "Latency of model calls, retries included",
            m.duration.clone(),
        );
        registry.register(
            "lavira_model_cache_hits",
            "Model calls answered from the cache",
            m.cache_hits.clone(),
        );
        registry.register(
            "lavira_model_cache_misses",
            "Model calls the cache could not answer",
            m.cache_misses.clone(),
        );
        m
    }

    pub fn record_usage(&self, l: &CallLabels<'_>, usage: &Usage, cost: Option<Cost>) {
        for (ty, v) in [
            ("input", usage.input_tokens),
            ("cached_input", usage.cached_input_tokens),
            ("output", usage.output_tokens),
        ] {
            if let Some(v) = v {
                self.tokens
                    .get_or_create(&TokenLabels {
                        tenant: l.tenant.to_owned(),
                        profile: l.profile.to_owned(),
                        stage: l.stage.to_owned(),
                        r#type: ty,
                    })
                    .inc_by(v);
            }
        }
        if let Some(c) = cost {
            self.cost
                .get_or_create(&CostLabels {
                    tenant: l.tenant.to_owned(),
                    profile: l.profile.to_owned(),
                    stage: l.stage.to_owned(),
                })
                .inc_by(c.usd());
        }
    }

    pub fn record_request(&self, l: &CallLabels<'_>, outcome: &'static str, latency: Duration) {
        self.requests
            .get_or_create(&RequestLabels {
                profile: l.profile.to_owned(),
                stage: l.stage.to_owned(),
                outcome,
            })
            .inc();
        self.duration
            .get_or_create(&StageLabels {
                profile: l.profile.to_owned(),
                stage: l.stage.to_owned(),
            })
            .observe(latency.as_secs_f64());
    }

    pub fn record_cache(&self, l: &CallLabels<'_>, hit: bool) {
        let labels = StageLabels {
            profile: l.profile.to_owned(),
            stage: l.stage.to_owned(),
        };
        if hit {
            self.cache_hits.get_or_create(&labels).inc();
        } else {
            self.cache_misses.get_or_create(&labels).inc();
        }
    }
}

/// The span of one model call: `chat {model}` (as `otel.name`; tracing span names are
/// static) with the GenAI attributes, filled in by [`record_call`].
pub fn call_span(
    model: &str,
    provider: &str,
    stage: &str,
    tenant: &str,
    episode: &str,
    profile: &str,
) -> Span {
    tracing::info_span!(
        "chat",
        otel.name = %format!("chat {model}"),
        otel.kind = "client",
        gen_ai.operation.name = "chat",
        gen_ai.provider.name = provider,
        gen_ai.request.model = model,
        gen_ai.response.model = Empty,
        gen_ai.usage.input_tokens = Empty,
        gen_ai.usage.cache_read.input_tokens = Empty,
        gen_ai.usage.output_tokens = Empty,
        lavira.cost_usd = Empty,
        lavira.cache_hit = Empty,
        lavira.stage = stage,
        lavira.tenant = tenant,
        lavira.episode = episode,
        lavira.profile = profile,
        lavira.attempts = Empty,
        error.type = Empty,
    )
}

/// Fills in the outcome of a call on its span.
pub fn record_call(
    span: &Span,
    response_model: Option<&str>,
    usage: &Usage,
    cost: Option<Cost>,
    cache_hit: bool,
    attempts: u32,
) {
    if let Some(m) = response_model {
        span.record("gen_ai.response.model", m);
    }
    if let Some(v) = usage.input_tokens {
        span.record("gen_ai.usage.input_tokens", v);
    }
    if let Some(v) = usage.cached_input_tokens {
        span.record("gen_ai.usage.cache_read.input_tokens", v);
    }
    if let Some(v) = usage.output_tokens {
        span.record("gen_ai.usage.output_tokens", v);
    }
    if let Some(c) = cost {
        span.record("lavira.cost_usd", c.usd());
    }
    span.record("lavira.cache_hit", cache_hit);
    span.record("lavira.attempts", attempts);
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    /// Collects every span field as text.
    struct Capture(std::sync::Arc<std::sync::Mutex<Vec<(String, String)>>>);

    struct Fields<'a>(&'a mut Vec<(String, String)>);

    impl tracing::field::Visit for Fields<'_> {
        fn record_debug(&mut self, f: &tracing::field::Field, v: &dyn std::fmt::Debug) {
            self.0.push((f.name().to_owned(), format!("{v:?}")));
        }
        fn record_str(&mut self, f: &tracing::field::Field, v: &str) {
            self.0.push((f.name().to_owned(), v.to_owned()));
        }
    }

    impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Capture {
        fn on_new_span(
            &self,
            attrs: &tracing::span::Attributes<'_>,
            _: &tracing::span::Id,
            _: tracing_subscriber::layer::Context<'_, S>,
        ) {
            let mut g = self.0.lock().unwrap();
            g.push(("span.name".to_owned(), attrs.metadata().name().to_owned()));
            attrs.record(&mut Fields(&mut g));
        }
        fn on_record(
            &self,
            _: &tracing::span::Id,
            values: &tracing::span::Record<'_>,
            _: tracing_subscriber::layer::Context<'_, S>,
        ) {
            values.record(&mut Fields(&mut self.0.lock().unwrap()));
        }
    }

    #[test]
    fn span_carries_gen_ai_attributes() {
        use tracing_subscriber::layer::SubscriberExt;
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let subscriber = tracing_subscriber::registry().with(Capture(seen.clone()));
        tracing::subscriber::with_default(subscriber, || {
            let span = call_span(
                "gpt-4o",
                "openai",
                "language_action",
                "t1",
                "ep-9",
                "openai-gpt-4o",
            );
            record_call(
                &span,
                Some("gpt-4o-2024-08-06"),
                &Usage {
                    input_tokens: Some(1200),
                    cached_input_tokens: Some(1024),
                    output_tokens: Some(80),
                },
                Some(Cost::from_usd(0.0025)),
                false,
                1,
            );
        });
        let seen = seen.lock().unwrap().clone();
        let get = |k: &str| {
            seen.iter()
                .find(|(n, _)| n == k)
                .map(|(_, v)| v.clone())
                .unwrap_or_else(|| panic!("no field {k} in {seen:?}"))
        };
        assert_eq!(get("otel.name"), "chat gpt-4o");
        assert_eq!(get("gen_ai.operation.name"), "chat");
        assert_eq!(get("gen_ai.provider.name"), "openai");
        assert_eq!(get("gen_ai.request.model"), "gpt-4o");
        assert_eq!(get("gen_ai.response.model"), "gpt-4o-2024-08-06");
        assert_eq!(get("gen_ai.usage.input_tokens"), "1200");
        assert_eq!(get("gen_ai.usage.cache_read.input_tokens"), "1024");
        assert_eq!(get("gen_ai.usage.output_tokens"), "80");
        assert_eq!(get("lavira.cost_usd"), "0.0025");
        assert_eq!(get("lavira.cache_hit"), "false");
        assert_eq!(get("lavira.stage"), "language_action");
        assert_eq!(get("lavira.tenant"), "t1");
        assert_eq!(get("lavira.episode"), "ep-9");
    }

    #[test]
    fn metric_names_as_exported() {
        let mut reg = Registry::default();
        let m = Metrics::register(&mut reg);
        let l = CallLabels {
            tenant: "t",
            profile: "p",
            stage: "vision_action",
        };
        m.record_usage(
            &l,
            &Usage {
                input_tokens: Some(10),
                cached_input_tokens: None,
                output_tokens: Some(2),
            },
            Some(Cost::from_usd(0.5)),
        );
        m.record_request(&l, "ok", Duration::from_millis(30));
        m.record_cache(&l, true);
        m.record_cache(&l, false);
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &reg).unwrap();
        for needle in [
            "lavira_model_tokens_total{tenant=\"t\",profile=\"p\",stage=\"vision_action\",type=\"input\"} 10",
            "type=\"output\"} 2",
            "lavira_model_cost_usd_total{tenant=\"t\",profile=\"p\",stage=\"vision_action\"} 0.5",
            "lavira_model_requests_total{profile=\"p\",stage=\"vision_action\",outcome=\"ok\"} 1",
            "lavira_model_request_duration_seconds_count{profile=\"p\",stage=\"vision_action\"} 1",
            "lavira_model_cache_hits_total{profile=\"p\",stage=\"vision_action\"} 1",
            "lavira_model_cache_misses_total{profile=\"p\",stage=\"vision_action\"} 1",
        ] {
            assert!(out.contains(needle), "missing {needle} in\n{out}");
        }
        assert!(
            !out.contains("type=\"cached_input\""),
            "unreported figures are not counted as zero"
        );
    }
}
