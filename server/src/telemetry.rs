//! Logs through `tracing`: pretty on a terminal, JSON on request; OTLP span export when
//! `OTEL_EXPORTER_OTLP_ENDPOINT` is set.
use crate::config::LogFormat;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

pub struct TelemetryGuard {
    #[cfg(feature = "otlp")]
    provider: Option<opentelemetry_sdk::trace::SdkTracerProvider>,
}

#[cfg(feature = "otlp")]
impl Drop for TelemetryGuard {
    fn drop(&mut self) {
        if let Some(p) = self.provider.take()
            && let Err(e) = p.shutdown()
        {
            eprintln!("OTLP exporter shutdown: {e}");
        }
    }
}

/// Logs, and spans over OTLP/gRPC when `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT` or
/// `OTEL_EXPORTER_OTLP_ENDPOINT` is set.
pub fn init(format: LogFormat) -> anyhow::Result<TelemetryGuard> {
    let endpoint = std::env::var("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT")
        .or_else(|_| std::env::var("OTEL_EXPORTER_OTLP_ENDPOINT"))
        .ok();
    init_with(format, endpoint)
}

/// As [`init`], exporting spans to `otlp_endpoint` (an OTLP/gRPC collector URL) if given.
pub fn init_with(
    format: LogFormat,
    otlp_endpoint: Option<String>,
) -> anyhow::Result<TelemetryGuard> {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let fmt = match format {
        LogFormat::Pretty => tracing_subscriber::fmt::layer().with_target(false).boxed(),
        LogFormat::Json => tracing_subscriber::fmt::layer()
            .json()
            .with_current_span(true)
            .boxed(),
    };
    #[cfg(not(feature = "otlp"))]
    if let Some(endpoint) = otlp_endpoint {
        anyhow::bail!(
            "OTLP endpoint {endpoint} set, but this build of lavira-server has no span export \
             (cargo feature `otlp`)"
        );
    }
    let registry = tracing_subscriber::registry().with(filter).with(fmt);
    #[cfg(feature = "otlp")]
    let (registry, provider) = {
        let (otel, provider) = otlp_layer(otlp_endpoint)?;
        (registry.with(otel), provider)
    };
    registry.try_init()?;
    Ok(TelemetryGuard {
        #[cfg(feature = "otlp")]
        provider,
    })
}

/// The span export layer and its provider (kept to flush at exit), when `endpoint` is set.
#[cfg(feature = "otlp")]
#[allow(clippy::type_complexity)]
fn otlp_layer<S>(
    endpoint: Option<String>,
) -> anyhow::Result<(
    Option<tracing_opentelemetry::OpenTelemetryLayer<S, opentelemetry_sdk::trace::Tracer>>,
    Option<opentelemetry_sdk::trace::SdkTracerProvider>,
)>
where
    S: tracing::Subscriber + for<'span> tracing_subscriber::registry::LookupSpan<'span>,
{
    let mut provider = None;
    let otel = if let Some(endpoint) = endpoint {
        use opentelemetry::trace::TracerProvider as _;
        use opentelemetry_otlp::WithExportConfig as _;
        let exporter = opentelemetry_otlp::SpanExporter::builder()
            .with_tonic()
            .with_endpoint(endpoint)
            .build()?;
        // The resource reads OTEL_SERVICE_NAME and OTEL_RESOURCE_ATTRIBUTES; without a
        // service name from either it is lavira-server.
        let mut resource = opentelemetry_sdk::Resource::builder();
        let named = std::env::var_os("OTEL_SERVICE_NAME").is_some()
            || std::env::var("OTEL_RESOURCE_ATTRIBUTES").is_ok_and(|a| {
                a.split(',')
                    .any(|kv| kv.trim().starts_with("service.name="))
            });
        if !named {
            resource = resource.with_service_name("lavira-server");
        }
        // Each replica its own instance id without configuring one: the host name, which
        // is the container's under compose, distinct for every `--scale`d copy.
        if let Some(id) = instance_id(
            std::env::var("OTEL_RESOURCE_ATTRIBUTES").ok().as_deref(),
            host_name(),
        ) {
            resource =
                resource.with_attribute(opentelemetry::KeyValue::new("service.instance.id", id));
        }
        let p = opentelemetry_sdk::trace::SdkTracerProvider::builder()
            .with_batch_exporter(exporter)
            .with_resource(resource.build())
            .build();
        let tracer = p.tracer("lavira-server");
        provider = Some(p);
        Some(tracing_opentelemetry::layer().with_tracer(tracer))
    } else {
        None
    };
    Ok((otel, provider))
}

/// The `service.instance.id` to add to the resource: `host`, unless `resource_attributes`
/// (`OTEL_RESOURCE_ATTRIBUTES`) names one itself.
pub fn instance_id(resource_attributes: Option<&str>, host: Option<String>) -> Option<String> {
    let named = resource_attributes.is_some_and(|a| {
        a.split(',')
            .any(|kv| kv.trim().starts_with("service.instance.id="))
    });
    if named {
        return None;
    }
    host.map(|h| h.trim().to_owned()).filter(|h| !h.is_empty())
}

/// This machine's (or container's) host name: `HOSTNAME`, which shells and container
/// engines set, else the kernel's.
pub fn host_name() -> Option<String> {
    std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.trim().is_empty())
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_instance_id_is_the_host_name_unless_the_environment_names_one() {
        let host = || Some("3f2c9a1b7d4e\n".to_owned());
        assert_eq!(instance_id(None, host()).as_deref(), Some("3f2c9a1b7d4e"));
        assert_eq!(
            instance_id(Some("deployment.environment=lab"), host()).as_deref(),
            Some("3f2c9a1b7d4e")
        );
        assert_eq!(
            instance_id(Some("a=b, service.instance.id=lavira-1"), host()),
            None
        );
        assert_eq!(instance_id(None, Some(" ".into())), None);
        assert!(host_name().is_some_and(|h| !h.is_empty()));
    }
}
