//! Typed client of the navigation service: a thin layer over the generated gRPC client that
//! adds the API key to every call (`authorization: Bearer <key>`) and the episode's id to
//! every call about one ([`EPISODE_HEADER`]), TLS for `https://` URLs, and a step-by-step
//! handle on the `Drive` stream. It needs nothing of the server crate, so
//! it is what runs on a robot's computer.

use std::path::Path;
use std::time::Duration;

use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Request;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// The metadata key naming the episode a call is about, sent with every such call: a load
/// balancer in front of several replicas routes on it (the id is otherwise inside the
/// protobuf body), so one episode's calls reach the replica that holds it
/// (`docker/nginx.conf`). Servers ignore it.
pub const EPISODE_HEADER: &str = "x-lavira-episode";

/// Largest response accepted (trace and map replies can be large).
const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// What went wrong. A variant's text shows the error it wraps, so its `source` is that
/// error's own cause, not the error again: a chain printer (`anyhow`'s `{:#}`) tells each
/// cause once.
#[derive(Debug)]
pub enum ClientError {
    InvalidUrl {
        url: String,
        message: String,
    },
    InvalidKey,
    Io(std::io::Error),
    Transport(tonic::transport::Error),
    Status(tonic::Status),
    StreamClosed,
    /// The stream answered another observation than the one just sent.
    OutOfOrder {
        sent: u64,
        got: Option<u64>,
    },
}

impl std::fmt::Display for ClientError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ClientError::InvalidUrl { url, message } => {
                write!(f, "invalid server URL {url:?}: {message}")
            }
            ClientError::InvalidKey => {
                f.write_str("the API key cannot be sent as metadata (it must be visible ASCII)")
            }
            ClientError::Io(e) => write!(f, "reading the CA certificate: {e}"),
            ClientError::Transport(e) => write!(f, "connecting: {e}"),
            ClientError::Status(s) => write!(f, "{}: {}", s.code(), s.message()),
            ClientError::StreamClosed => f.write_str("the drive stream closed before answering"),
            ClientError::OutOfOrder { sent, got } => write!(
                f,
                "the drive stream answered sequence {got:?} to the observation with sequence {sent}"
            ),
        }
    }
}

impl std::error::Error for ClientError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ClientError::Io(e) => e.source(),
            ClientError::Transport(e) => std::error::Error::source(e),
            _ => None,
        }
    }
}

impl From<std::io::Error> for ClientError {
    fn from(e: std::io::Error) -> Self {
        ClientError::Io(e)
    }
}

impl From<tonic::transport::Error> for ClientError {
    fn from(e: tonic::transport::Error) -> Self {
        ClientError::Transport(e)
    }
}

impl From<tonic::Status> for ClientError {
    fn from(e: tonic::Status) -> Self {
        ClientError::Status(e)
    }
}

/// How to reach the service.
#[derive(Debug, Clone, Default)]
pub struct ConnectOptions {
    /// `http://host:port` or `https://host:port`.
    pub url: String,
    /// Sent as `authorization: Bearer <key>`; None for a development server without tenants
    /// that still wants a key is an error on the server side, not here.
    pub api_key: Option<String>,
    /// Extra CA certificate (PEM) to trust for https, besides the system roots.
    pub ca_cert_pem: Option<Vec<u8>>,
    /// Per-call timeout; None waits as long as the server takes.
    pub timeout: Option<Duration>,
}

impl ConnectOptions {
    pub fn new(url: &str, api_key: Option<&str>) -> Self {
        Self {
            url: url.to_string(),
            api_key: api_key.map(str::to_string),
            ..Self::default()
        }
    }

    /// Trusts the PEM certificate in `path` for https.
    pub fn with_ca_cert_file(mut self, path: &Path) -> Result<Self, ClientError> {
        self.ca_cert_pem = Some(std::fs::read(path)?);
        Ok(self)
    }
}

/// A connected client. Cloning is cheap and clones share the connection.
#[derive(Clone)]
pub struct NavClient {
    inner: NavigationClient<Channel>,
    auth: Option<MetadataValue<Ascii>>,
}

impl NavClient {
    /// Connects with `api_key` (if any) to `url`.
    pub async fn connect(url: &str, api_key: Option<&str>) -> Result<NavClient, ClientError> {
        NavClient::connect_with(&ConnectOptions::new(url, api_key)).await
    }

    pub async fn connect_with(opts: &ConnectOptions) -> Result<NavClient, ClientError> {
        let bad_url = |message: String| ClientError::InvalidUrl {
            url: opts.url.clone(),
            message,
        };
        let mut endpoint =
            Endpoint::from_shared(opts.url.clone()).map_err(|e| bad_url(e.to_string()))?;
        if opts.url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new().with_enabled_roots();
            if let Some(pem) = &opts.ca_cert_pem {
                tls = tls.ca_certificate(Certificate::from_pem(pem));
            }
            endpoint = endpoint.tls_config(tls)?;
        } else if !opts.url.starts_with("http://") {
            return Err(bad_url("expected http:// or https://".into()));
        }
        if let Some(t) = opts.timeout {
            endpoint = endpoint.timeout(t);
        }
        let channel = endpoint.connect().await?;
        NavClient::from_channel(channel, opts.api_key.as_deref())
    }

    /// Wraps an existing channel (e.g. one shared with other gRPC clients).
    pub fn from_channel(channel: Channel, api_key: Option<&str>) -> Result<NavClient, ClientError> {
        let auth = match api_key {
            Some(k) => Some(
                format!("Bearer {k}")
                    .parse::<MetadataValue<Ascii>>()
                    .map_err(|_| ClientError::InvalidKey)?,
            ),
            None => None,
        };
        let inner = NavigationClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(NavClient { inner, auth })
    }

    fn request<T>(&self, msg: T) -> Request<T> {
        let mut r = Request::new(msg);
        if let Some(a) = &self.auth {
            r.metadata_mut().insert("authorization", a.clone());
        }
        r
    }

    /// As [`NavClient::request`], for a call about `episode`: with [`EPISODE_HEADER`]. An
    /// id that cannot be metadata (not visible ASCII) goes without it, and the server
    /// answers for the id itself.
    fn episode_request<T>(&self, episode: &str, msg: T) -> Request<T> {
        let mut r = self.request(msg);
        if !episode.is_empty()
            && let Ok(v) = episode.parse::<MetadataValue<Ascii>>()
        {
            r.metadata_mut().insert(EPISODE_HEADER, v);
        }
        r
    }

    pub async fn create_episode(
        &self,
        req: pb::CreateEpisodeRequest,
    ) -> Result<pb::Episode, ClientError> {
        let r = self.request(req);
        Ok(self.inner.clone().create_episode(r).await?.into_inner())
    }

    pub async fn get_episode(&self, id: &str) -> Result<pb::Episode, ClientError> {
        let r = self.episode_request(
            id,
            pb::GetEpisodeRequest {
                episode_id: id.into(),
            },
        );
        Ok(self.inner.clone().get_episode(r).await?.into_inner())
    }

    pub async fn list_episodes(
        &self,
        page_size: u32,
        page_token: &str,
    ) -> Result<pb::ListEpisodesResponse, ClientError> {
        let r = self.request(pb::ListEpisodesRequest {
            page_size,
            page_token: page_token.into(),
        });
        Ok(self.inner.clone().list_episodes(r).await?.into_inner())
    }

    /// One observation in, the command to execute out.
    pub async fn observe(
        &self,
        req: pb::ObserveRequest,
    ) -> Result<pb::ObserveResponse, ClientError> {
        let id = req.episode_id.clone();
        let r = self.episode_request(&id, req);
        Ok(self.inner.clone().observe(r).await?.into_inner())
    }

    /// Ends an episode (idempotent).
    pub async fn end_episode(&self, id: &str) -> Result<pb::Episode, ClientError> {
        let r = self.episode_request(
            id,
            pb::EndEpisodeRequest {
                episode_id: id.into(),
            },
        );
        Ok(self.inner.clone().end_episode(r).await?.into_inner())
    }

    /// Usage of one episode, or of the caller's tenant when `episode_id` is None.
    pub async fn usage(&self, episode_id: Option<&str>) -> Result<pb::UsageReport, ClientError> {
        let id = episode_id.unwrap_or("");
        let r = self.episode_request(
            id,
            pb::GetUsageRequest {
                episode_id: id.into(),
                ..Default::default()
            },
        );
        Ok(self.inner.clone().get_usage(r).await?.into_inner())
    }

    pub async fn trace(&self, episode_id: &str) -> Result<pb::Trace, ClientError> {
        let r = self.episode_request(
            episode_id,
            pb::GetTraceRequest {
                episode_id: episode_id.into(),
            },
        );
        Ok(self.inner.clone().get_trace(r).await?.into_inner())
    }

    pub async fn map(&self, episode_id: &str) -> Result<pb::MapImage, ClientError> {
        let r = self.episode_request(
            episode_id,
            pb::GetMapRequest {
                episode_id: episode_id.into(),
                include_grid: false,
            },
        );
        Ok(self.inner.clone().get_map(r).await?.into_inner())
    }

    /// The map picture and its cells (`MapImage.grid`), e.g. for an occupancy grid.
    pub async fn map_with_grid(&self, episode_id: &str) -> Result<pb::MapImage, ClientError> {
        let r = self.episode_request(
            episode_id,
            pb::GetMapRequest {
                episode_id: episode_id.into(),
                include_grid: true,
            },
        );
        Ok(self.inner.clone().get_map(r).await?.into_inner())
    }

    /// Opens a `Drive` stream; the call itself is made with the first observation.
    pub fn drive(&self) -> DriveSession {
        DriveSession {
            client: self.clone(),
            tx: None,
            responses: None,
            unread: 0,
        }
    }
}

/// A control loop over the `Drive` stream: each [`DriveSession::step`] sends one observation
/// and waits for its answer (the stream answers in order, one response per observation).
///
/// `step` is cancellation-safe: a step dropped before its answer arrived (e.g. under a
/// timeout) leaves that answer owed, and the next step reads and discards it before its
/// own, so it never returns the previous observation's command.
pub struct DriveSession {
    client: NavClient,
    tx: Option<mpsc::Sender<pb::ObserveRequest>>,
    responses: Option<tonic::Streaming<pb::ObserveResponse>>,
    /// Answers owed to observations sent but not yet read (cancelled steps').
    unread: usize,
}

impl DriveSession {
    pub async fn step(
        &mut self,
        req: pb::ObserveRequest,
    ) -> Result<pb::ObserveResponse, ClientError> {
        // Every await below is cancel-safe: `Sender::send` sends nothing when dropped,
        // `Streaming::message` keeps a partly read message, and `unread` changes only once
        // a send or a read has completed.
        let sent = req.sequence;
        if let (Some(tx), Some(responses)) = (&self.tx, self.responses.as_mut()) {
            // First the answers of steps that were cancelled: the stream answers in order.
            while self.unread > 0 {
                responses
                    .message()
                    .await?
                    .ok_or(ClientError::StreamClosed)?;
                self.unread -= 1;
            }
            tx.send(req).await.map_err(|_| ClientError::StreamClosed)?;
            self.unread += 1;
        } else {
            // Queue the first message before the call, so a server that waits for it
            // before sending headers cannot deadlock us. Cancelled before the call
            // returns, the stream is dropped whole and the next step opens another.
            // The stream is routed by its first observation's episode: one stream drives
            // one episode.
            let (tx, rx) = mpsc::channel(4);
            let episode = req.episode_id.clone();
            tx.send(req).await.map_err(|_| ClientError::StreamClosed)?;
            let r = self
                .client
                .episode_request(&episode, ReceiverStream::new(rx));
            let streaming = self.client.inner.clone().drive(r).await?.into_inner();
            self.tx = Some(tx);
            self.responses = Some(streaming);
            self.unread = 1;
        }
        let Some(responses) = self.responses.as_mut() else {
            return Err(ClientError::StreamClosed);
        };
        let resp = responses
            .message()
            .await?
            .ok_or(ClientError::StreamClosed)?;
        self.unread -= 1;
        // The server echoes the sequence: a mismatch means answers and observations no
        // longer pair up, and no later answer on this stream can be trusted either.
        if let Some(sent) = sent
            && resp.sequence != Some(sent)
        {
            self.tx = None;
            self.responses = None;
            return Err(ClientError::OutOfOrder {
                sent,
                got: resp.sequence,
            });
        }
        Ok(resp)
    }

    /// Closes the sending side; the server ends the stream.
    pub fn close(mut self) {
        self.tx = None;
    }
}

/// A raw RGB8 image (row-major, 3 bytes per pixel).
pub fn rgb8_image(width: u32, height: u32, data: Vec<u8>) -> pb::Image {
    pb::Image {
        encoding: pb::ImageEncoding::Rgb8 as i32,
        width,
        height,
        data,
    }
}

/// A raw float32 depth image in metres (little-endian, row-major).
pub fn depth_f32_image(width: u32, height: u32, depth: &[f32]) -> pb::Image {
    let mut data = Vec::with_capacity(depth.len() * 4);
    for d in depth {
        data.extend_from_slice(&d.to_le_bytes());
    }
    pb::Image {
        encoding: pb::ImageEncoding::DepthF32 as i32,
        width,
        height,
        data,
    }
}

/// The command's kind, defaulting to HOLD for values this client does not know.
pub fn command_kind(cmd: &pb::Command) -> pb::CommandKind {
    pb::CommandKind::try_from(cmd.kind).unwrap_or(pb::CommandKind::Hold)
}

/// The episode status, UNSPECIFIED for unknown values.
pub fn episode_status(value: i32) -> pb::EpisodeStatus {
    pb::EpisodeStatus::try_from(value).unwrap_or(pb::EpisodeStatus::Unspecified)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use std::time::Instant;
    use tonic::{Response, Status, Streaming};

    /// Answers each Drive observation with its own sequence in `command.reason`, the one
    /// with sequence 1 only after 300 ms; records each call's [`EPISODE_HEADER`].
    #[derive(Default, Clone)]
    struct SlowFirst {
        seen: std::sync::Arc<std::sync::Mutex<Vec<Seen>>>,
    }

    /// A call's method and its episode header.
    type Seen = (&'static str, Option<String>);

    impl SlowFirst {
        fn saw<T>(&self, method: &'static str, r: &Request<T>) {
            let header = r
                .metadata()
                .get(EPISODE_HEADER)
                .and_then(|v| v.to_str().ok())
                .map(str::to_string);
            self.seen.lock().unwrap().push((method, header));
        }
    }

    type DriveStream = ReceiverStream<Result<pb::ObserveResponse, Status>>;

    #[tonic::async_trait]
    impl pb::navigation_server::Navigation for SlowFirst {
        async fn create_episode(
            &self,
            r: Request<pb::CreateEpisodeRequest>,
        ) -> Result<Response<pb::Episode>, Status> {
            self.saw("CreateEpisode", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn get_episode(
            &self,
            r: Request<pb::GetEpisodeRequest>,
        ) -> Result<Response<pb::Episode>, Status> {
            self.saw("GetEpisode", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn list_episodes(
            &self,
            r: Request<pb::ListEpisodesRequest>,
        ) -> Result<Response<pb::ListEpisodesResponse>, Status> {
            self.saw("ListEpisodes", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn end_episode(
            &self,
            r: Request<pb::EndEpisodeRequest>,
        ) -> Result<Response<pb::Episode>, Status> {
            self.saw("EndEpisode", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn observe(
            &self,
            r: Request<pb::ObserveRequest>,
        ) -> Result<Response<pb::ObserveResponse>, Status> {
            self.saw("Observe", &r);
            Err(Status::unimplemented("stub"))
        }
        type DriveStream = DriveStream;
        async fn drive(
            &self,
            request: Request<Streaming<pb::ObserveRequest>>,
        ) -> Result<Response<DriveStream>, Status> {
            self.saw("Drive", &request);
            let mut incoming = request.into_inner();
            let (tx, rx) = mpsc::channel(8);
            tokio::spawn(async move {
                while let Ok(Some(obs)) = incoming.message().await {
                    if obs.sequence == Some(1) {
                        tokio::time::sleep(Duration::from_millis(300)).await;
                    }
                    let resp = pb::ObserveResponse {
                        command: Some(pb::Command {
                            reason: format!("for {:?}", obs.sequence),
                            ..Default::default()
                        }),
                        sequence: obs.sequence,
                        ..Default::default()
                    };
                    if tx.send(Ok(resp)).await.is_err() {
                        return;
                    }
                }
            });
            Ok(Response::new(ReceiverStream::new(rx)))
        }
        async fn get_usage(
            &self,
            r: Request<pb::GetUsageRequest>,
        ) -> Result<Response<pb::UsageReport>, Status> {
            self.saw("GetUsage", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn get_trace(
            &self,
            r: Request<pb::GetTraceRequest>,
        ) -> Result<Response<pb::Trace>, Status> {
            self.saw("GetTrace", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn get_map(
            &self,
            r: Request<pb::GetMapRequest>,
        ) -> Result<Response<pb::MapImage>, Status> {
            self.saw("GetMap", &r);
            Err(Status::unimplemented("stub"))
        }
        async fn get_decision_view(
            &self,
            _: Request<pb::GetDecisionViewRequest>,
        ) -> Result<Response<pb::DecisionView>, Status> {
            Err(Status::unimplemented("stub"))
        }
        async fn get_budgets(
            &self,
            _: Request<pb::GetBudgetsRequest>,
        ) -> Result<Response<pb::BudgetReport>, Status> {
            Err(Status::unimplemented("stub"))
        }
    }

    async fn serve(svc: SlowFirst) -> String {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(pb::navigation_server::NavigationServer::new(svc))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        format!("http://{addr}")
    }

    fn obs(sequence: u64) -> pb::ObserveRequest {
        pb::ObserveRequest {
            episode_id: "e".into(),
            sequence: Some(sequence),
            ..Default::default()
        }
    }

    fn reason(r: &pb::ObserveResponse) -> &str {
        r.command.as_ref().map_or("", |c| c.reason.as_str())
    }

    #[tokio::test]
    async fn a_step_cancelled_by_a_timeout_does_not_leak_its_answer_into_the_next() {
        let client = NavClient::connect(&serve(SlowFirst::default()).await, None)
            .await
            .unwrap();
        let mut drive = client.drive();
        assert_eq!(reason(&drive.step(obs(0)).await.unwrap()), "for Some(0)");
        // Sequence 1 is answered after 300 ms: the caller gives up at 50.
        let cancelled = tokio::time::timeout(Duration::from_millis(50), drive.step(obs(1))).await;
        assert!(cancelled.is_err());
        let t = Instant::now();
        let r = drive.step(obs(2)).await.unwrap();
        assert_eq!(r.sequence, Some(2));
        assert_eq!(reason(&r), "for Some(2)", "not the cancelled step's answer");
        assert!(t.elapsed() < Duration::from_secs(2));
        // Back in step: the next one pairs up as usual.
        assert_eq!(drive.step(obs(3)).await.unwrap().sequence, Some(3));
    }

    /// Every call about an episode names it in [`EPISODE_HEADER`] (the load balancer's
    /// routing key), the Drive stream by its first observation's; the others do not.
    #[tokio::test]
    async fn calls_about_an_episode_carry_its_id_for_the_load_balancer() {
        let stub = SlowFirst::default();
        let client = NavClient::connect(&serve(stub.clone()).await, Some("k"))
            .await
            .unwrap();
        let _ = client.create_episode(Default::default()).await;
        let _ = client.list_episodes(10, "").await;
        let _ = client.usage(None).await;
        let _ = client.get_episode("ep-1").await;
        let _ = client.observe(obs(0)).await;
        let _ = client.end_episode("ep-1").await;
        let _ = client.usage(Some("ep-1")).await;
        let _ = client.trace("ep-1").await;
        let _ = client.map("ep-1").await;
        let mut drive = client.drive();
        drive.step(obs(0)).await.unwrap();
        drive.step(obs(2)).await.unwrap();
        let seen = stub.seen.lock().unwrap().clone();
        let e = || Some("ep-1".to_string());
        let ep = || Some("e".to_string());
        assert_eq!(
            seen,
            [
                ("CreateEpisode", None),
                ("ListEpisodes", None),
                ("GetUsage", None),
                ("GetEpisode", e()),
                ("Observe", ep()),
                ("EndEpisode", e()),
                ("GetUsage", e()),
                ("GetTrace", e()),
                ("GetMap", e()),
                ("Drive", ep()),
            ]
        );
    }

    /// The chain `anyhow`'s `{:#}` prints (every source's text after the error's own).
    fn chain(e: &dyn std::error::Error) -> String {
        let mut out = e.to_string();
        let mut cause = e.source();
        while let Some(c) = cause {
            out.push_str(&format!(": {c}"));
            cause = c.source();
        }
        out
    }

    #[tokio::test]
    async fn an_error_tells_its_cause_once() {
        let status = ClientError::from(Status::unavailable("the provider is down"));
        assert_eq!(
            chain(&status),
            "The service is currently unavailable: the provider is down"
        );
        let io = ClientError::from(std::io::Error::other("no such file"));
        assert_eq!(chain(&io), "reading the CA certificate: no such file");
        // Nothing listens on port 1.
        let refused = NavClient::connect("http://127.0.0.1:1", None)
            .await
            .err()
            .unwrap();
        let text = chain(&refused);
        assert!(text.starts_with("connecting: transport error: "), "{text}");
        assert_eq!(text.matches("transport error").count(), 1, "{text}");
        // What lies beneath is still told.
        assert!(text.to_lowercase().contains("refused"), "{text}");
    }

    #[tokio::test]
    async fn a_cancelled_first_step_leaves_a_usable_session() {
        let client = NavClient::connect(&serve(SlowFirst::default()).await, None)
            .await
            .unwrap();
        let mut drive = client.drive();
        let cancelled = tokio::time::timeout(Duration::from_millis(50), drive.step(obs(1))).await;
        assert!(cancelled.is_err());
        assert_eq!(drive.step(obs(2)).await.unwrap().sequence, Some(2));
    }
}
