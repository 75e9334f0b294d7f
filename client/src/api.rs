//! Typed client of the navigation service: a thin layer over the generated gRPC client that
//! adds the API key to every call (`authorization: Bearer <key>`), TLS for `https://` URLs,
//! and a step-by-step handle on the `Drive` stream. It needs nothing of the server crate, so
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

/// Largest response accepted (trace and map replies can be large).
const MAX_MESSAGE_BYTES: usize = 64 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("invalid server URL {url:?}: {message}")]
    InvalidUrl { url: String, message: String },
    #[error("the API key cannot be sent as metadata (it must be visible ASCII)")]
    InvalidKey,
    #[error("reading the CA certificate: {0}")]
    Io(#[from] std::io::Error),
    #[error("connecting: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    #[error("the drive stream closed before answering")]
    StreamClosed,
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

    pub async fn create_episode(
        &self,
        req: pb::CreateEpisodeRequest,
    ) -> Result<pb::Episode, ClientError> {
        let r = self.request(req);
        Ok(self.inner.clone().create_episode(r).await?.into_inner())
    }

    pub async fn get_episode(&self, id: &str) -> Result<pb::Episode, ClientError> {
        let r = self.request(pb::GetEpisodeRequest { id: id.into() });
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
        let r = self.request(req);
        Ok(self.inner.clone().observe(r).await?.into_inner())
    }

    /// Ends an episode (idempotent).
    pub async fn end_episode(&self, id: &str) -> Result<pb::Episode, ClientError> {
        let r = self.request(pb::EndEpisodeRequest { id: id.into() });
        Ok(self.inner.clone().end_episode(r).await?.into_inner())
    }

    /// Usage of one episode, or of the caller's tenant when `episode_id` is None.
    pub async fn usage(&self, episode_id: Option<&str>) -> Result<pb::UsageReport, ClientError> {
        let r = self.request(pb::GetUsageRequest {
            episode_id: episode_id.unwrap_or("").into(),
            ..Default::default()
        });
        Ok(self.inner.clone().get_usage(r).await?.into_inner())
    }

    pub async fn trace(&self, episode_id: &str) -> Result<pb::Trace, ClientError> {
        let r = self.request(pb::GetTraceRequest {
            episode_id: episode_id.into(),
        });
        Ok(self.inner.clone().get_trace(r).await?.into_inner())
    }

    pub async fn map(&self, episode_id: &str) -> Result<pb::MapImage, ClientError> {
        let r = self.request(pb::GetMapRequest {
            episode_id: episode_id.into(),
        });
        Ok(self.inner.clone().get_map(r).await?.into_inner())
    }

    /// Opens a `Drive` stream; the call itself is made with the first observation.
    pub fn drive(&self) -> DriveSession {
        DriveSession {
            client: self.clone(),
            tx: None,
            responses: None,
        }
    }
}

/// A control loop over the `Drive` stream: each [`DriveSession::step`] sends one observation
/// and waits for its answer (the stream answers in order, one response per observation).
pub struct DriveSession {
    client: NavClient,
    tx: Option<mpsc::Sender<pb::ObserveRequest>>,
    responses: Option<tonic::Streaming<pb::ObserveResponse>>,
}

impl DriveSession {
    pub async fn step(
        &mut self,
        req: pb::ObserveRequest,
    ) -> Result<pb::ObserveResponse, ClientError> {
        if let (Some(tx), Some(_)) = (&self.tx, &self.responses) {
            tx.send(req).await.map_err(|_| ClientError::StreamClosed)?;
        } else {
            // Queue the first message before the call, so a server that waits for it
            // before sending headers cannot deadlock us.
            let (tx, rx) = mpsc::channel(4);
            tx.send(req).await.map_err(|_| ClientError::StreamClosed)?;
            let r = self.client.request(ReceiverStream::new(rx));
            let streaming = self.client.inner.clone().drive(r).await?.into_inner();
            self.tx = Some(tx);
            self.responses = Some(streaming);
        }
        let Some(responses) = self.responses.as_mut() else {
            return Err(ClientError::StreamClosed);
        };
        responses.message().await?.ok_or(ClientError::StreamClosed)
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
