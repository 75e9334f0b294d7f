# Multi-stage build of lavira-server. Build context: the repository root
#   docker build -f docker/Dockerfile -t lavira-server .
FROM rust:1.90-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p lavira-server --bin lavira-server \
 && strip target/release/lavira-server

FROM debian:bookworm-slim AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/lavira --create-home lavira
COPY --from=build /src/target/release/lavira-server /usr/local/bin/lavira-server
COPY --from=build /src/prompts /usr/share/lavira/prompts
USER 10001:10001
WORKDIR /var/lib/lavira
# Inside a container the server must listen on all interfaces, which requires [[tenants]]
# in the configuration file (the development tenant is loopback-only).
# The admin listener (metrics) is reachable from outside the container too; keep it on a
# private network (compose.yaml publishes it nowhere: Prometheus scrapes it on compose's own).
ENV LAVIRA_GRPC_ADDR=0.0.0.0:50051 \
    LAVIRA_HTTP_ADDR=0.0.0.0:8080 \
    LAVIRA_ADMIN_ADDR=0.0.0.0:9090 \
    LAVIRA_DATA_DIR=/var/lib/lavira/data \
    LAVIRA_LOG_FORMAT=json
EXPOSE 50051 8080 9090
VOLUME ["/var/lib/lavira/data"]
ENTRYPOINT ["/usr/local/bin/lavira-server"]
CMD ["serve"]
