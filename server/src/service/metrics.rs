//! Service-level Prometheus metrics (the model layer registers its own into the same registry).
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, prometheus_client::encoding::EncodeLabelSet)]
pub struct RequestLabels {
    pub transport: &'static str,
    pub method: String,
    pub code: &'static str,
}

pub struct ServiceMetrics {
    pub episodes_created: Counter,
    pub requests: Family<RequestLabels, Counter>,
    pub observe_seconds: Histogram,
    pub decision_server_seconds: Histogram,
}

impl ServiceMetrics {
    pub fn register(registry: &mut Registry) -> Self {
        let m = Self {
            episodes_created: Counter::default(),
            requests: Family::default(),
            observe_seconds: Histogram::new([
                0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5, 1.0, 5.0,
            ]),
            decision_server_seconds: Histogram::new([
                0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1,
            ]),
        };
        registry.register(
            "lavira_episodes_created",
            "Episodes created",
            m.episodes_created.clone(),
        );
        registry.register(
            "lavira_requests",
            "API requests by transport, method and result code",
            m.requests.clone(),
        );
        registry.register(
            "lavira_observe_duration_seconds",
            "Server time per observation, model calls included",
            m.observe_seconds.clone(),
        );
        registry.register(
            "lavira_decision_server_duration_seconds",
            "Server time per decision, waits on model providers excluded",
            m.decision_server_seconds.clone(),
        );
        m
    }

    pub fn count(&self, transport: &'static str, method: &str, code: &'static str) {
        self.requests
            .get_or_create(&RequestLabels {
                transport,
                method: method.to_string(),
                code,
            })
            .inc();
    }
}
