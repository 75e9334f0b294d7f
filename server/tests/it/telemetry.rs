//! Spans leave the server over OTLP/gRPC: a real OTLP trace receiver (the collector's own
//! protocol, from `opentelemetry-proto`) on 127.0.0.1:0 gets the model-call spans of a
//! decision with their GenAI attributes, tenant and episode.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use crate::support;

use lavira_server::config::LogFormat;
use lavira_server::server::RunningServer;
use opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::{
    TraceService, TraceServiceServer,
};
use opentelemetry_proto::tonic::collector::trace::v1::{
    ExportTraceServiceRequest, ExportTraceServiceResponse,
};
use opentelemetry_proto::tonic::common::v1::any_value::Value;
use opentelemetry_proto::tonic::trace::v1::Span;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Clone, Default)]
struct Receiver {
    spans: Arc<Mutex<Vec<Span>>>,
    /// `service.name` of each export's resource.
    services: Arc<Mutex<Vec<String>>>,
}

#[tonic::async_trait]
impl TraceService for Receiver {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut spans = self.spans.lock().unwrap();
        for rs in request.into_inner().resource_spans {
            let service = rs
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find_map(
                    |kv| match kv.value.as_ref().and_then(|v| v.value.as_ref()) {
                        Some(Value::StringValue(s)) if kv.key == "service.name" => Some(s.clone()),
                        _ => None,
                    },
                );
            self.services
                .lock()
                .unwrap()
                .push(service.unwrap_or_default());
            for ss in rs.scope_spans {
                spans.extend(ss.spans);
            }
        }
        Ok(tonic::Response::new(ExportTraceServiceResponse {
            partial_success: None,
        }))
    }
}

fn attributes(span: &Span) -> HashMap<String, String> {
    span.attributes
        .iter()
        .map(|kv| {
            let v = match kv.value.as_ref().and_then(|v| v.value.as_ref()) {
                Some(Value::StringValue(s)) => s.clone(),
                Some(Value::IntValue(i)) => i.to_string(),
                Some(Value::DoubleValue(d)) => d.to_string(),
                Some(Value::BoolValue(b)) => b.to_string(),
                other => format!("{other:?}"),
            };
            (kv.key.clone(), v)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_call_spans_reach_an_otlp_receiver() {
    let receiver = Receiver::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let otlp = listener.local_addr().unwrap();
    let service = TraceServiceServer::new(receiver.clone());
    tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(service)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await
    });
    let guard =
        lavira_server::telemetry::init_with(LogFormat::Json, Some(format!("http://{otlp}")))
            .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(support::stub_settings(dir.path(), &support::model_stub()))
        .await
        .unwrap();
    let mut c = support::dev_client(server.grpc_addr).await;
    let ep = support::episode_with_one_decision(&mut c).await;
    server.shutdown().await;
    // Flushing the batch exporter blocks: off the async workers.
    tokio::task::spawn_blocking(move || drop(guard))
        .await
        .unwrap();

    let deadline = Instant::now() + Duration::from_secs(10);
    let calls = loop {
        let calls: Vec<HashMap<String, String>> = receiver
            .spans
            .lock()
            .unwrap()
            .iter()
            .map(attributes)
            .filter(|a| a.get("gen_ai.operation.name").map(String::as_str) == Some("chat"))
            // The subscriber is the process's: other tests' model calls are exported too.
            .filter(|a| a.get("lavira.episode") == Some(&ep.id))
            .collect();
        if calls.len() >= 2 || Instant::now() > deadline {
            break calls;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(calls.len(), 2, "one span per stage: {calls:?}");
    let mut stages: Vec<&str> = calls.iter().map(|a| a["lavira.stage"].as_str()).collect();
    stages.sort();
    assert_eq!(stages, ["language_action", "vision_action"]);
    for a in &calls {
        assert_eq!(a["gen_ai.request.model"], "stub-model", "{a:?}");
        assert_eq!(a["gen_ai.usage.input_tokens"], "10", "{a:?}");
        assert_eq!(a["gen_ai.usage.output_tokens"], "5", "{a:?}");
        assert_eq!(a["lavira.tenant"], "dev", "{a:?}");
        assert!(
            a["lavira.profile"] == "stub" && a["lavira.cache_hit"] == "false",
            "{a:?}"
        );
    }
    // The service is named lavira-server unless the environment names it.
    let expected = std::env::var("OTEL_SERVICE_NAME").unwrap_or_else(|_| "lavira-server".into());
    let services = receiver.services.lock().unwrap().clone();
    assert!(!services.is_empty());
    assert!(services.iter().all(|s| *s == expected), "{services:?}");
}
