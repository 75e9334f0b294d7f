# The server with an OpenTelemetry collector receiving its spans over OTLP/gRPC.
#   docker compose -f docker/compose.yaml up --build
services:
  lavira:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      LAVIRA_CONFIG: /etc/lavira/config.toml
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317
      OTEL_SERVICE_NAME: lavira-server
      LAVIRA_TENANT_KEY: ${LAVIRA_TENANT_KEY:?set LAVIRA_TENANT_KEY to the API key of tenant "lab"}
      OPENAI_API_KEY: ${OPENAI_API_KEY:-}
    volumes:
      - ./config.toml:/etc/lavira/config.toml:ro
      - lavira-data:/var/lib/lavira/data
    ports:
      - "50051:50051"
      - "8080:8080"
      # Metrics carry every tenant's spend: published on the host's loopback only.
      - "127.0.0.1:9090:9090"
    depends_on:
      - otel-collector
    healthcheck:
      test: ["CMD", "/usr/local/bin/lavira-server", "health", "--http-addr", "127.0.0.1:8080"]
      interval: 30s

  otel-collector:
    image: otel/opentelemetry-collector-contrib:0.115.0
    command: ["--config=/etc/otelcol/config.yaml"]
    volumes:
      - ./otel-collector.yaml:/etc/otelcol/config.yaml:ro
    ports:
      - "4317:4317"

volumes:
  lavira-data:
