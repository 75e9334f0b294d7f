//! gRPC handlers (tonic) for `lavira.v1.Navigation`.
use crate::error::ServiceError;
use crate::service::Core;
use crate::tenants::Tenant;
use futures::StreamExt;
use lavira_proto::v1 as pb;
use std::pin::Pin;
use std::sync::Arc;
use tonic::{Request, Response, Status};
use tracing::Instrument;

pub struct GrpcApi {
    core: Arc<Core>,
}

impl GrpcApi {
    pub fn new(core: Arc<Core>) -> Self {
        Self { core }
    }

    /// The tenant the front door (`front_door::GrpcLayer`) admitted before the message was
    /// decoded; a service served without it authenticates here, by the TCP peer.
    fn tenant<T>(&self, req: &Request<T>) -> Result<Tenant, ServiceError> {
        if let Some(super::front_door::Admitted(outcome)) = req.extensions().get() {
            return outcome.clone();
        }
        let header = req
            .metadata()
            .get("authorization")
            .map(|v| v.to_str().unwrap_or_default());
        self.core
            .authenticate(header, req.remote_addr().map(|a| a.ip()))
    }

    /// Runs one unary call: authenticate, span with tenant and episode, count, map errors.
    async fn unary<T, R, F, Fut>(
        &self,
        method: &'static str,
        req: Request<T>,
        episode: impl Fn(&T) -> String,
        f: F,
    ) -> Result<Response<R>, Status>
    where
        F: FnOnce(Arc<Core>, Tenant, T) -> Fut,
        Fut: std::future::Future<Output = Result<R, ServiceError>>,
    {
        let result = match self.tenant(&req) {
            Ok(tenant) => {
                let inner = req.into_inner();
                let span = tracing::info_span!(
                    "grpc",
                    method,
                    tenant = %tenant.id,
                    episode = %episode(&inner)
                );
                f(self.core.clone(), tenant, inner).instrument(span).await
            }
            Err(e) => Err(e),
        };
        let code = match &result {
            Ok(_) => "OK",
            Err(e) => e.code(),
        };
        self.core.metrics.count("grpc", method, code);
        result.map(Response::new).map_err(Status::from)
    }
}

type DriveStream = Pin<Box<dyn futures::Stream<Item = Result<pb::ObserveResponse, Status>> + Send>>;

#[tonic::async_trait]
impl pb::navigation_server::Navigation for GrpcApi {
    async fn create_episode(
        &self,
        req: Request<pb::CreateEpisodeRequest>,
    ) -> Result<Response<pb::Episode>, Status> {
        self.unary(
            "CreateEpisode",
            req,
            |_| String::new(),
            |core, t, r| async move { core.create_episode(&t, r).await },
        )
        .await
    }

    async fn get_episode(
        &self,
        req: Request<pb::GetEpisodeRequest>,
    ) -> Result<Response<pb::Episode>, Status> {
        self.unary(
            "GetEpisode",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { core.get_episode(&t, &r.episode_id).await },
        )
        .await
    }

    async fn list_episodes(
        &self,
        req: Request<pb::ListEpisodesRequest>,
    ) -> Result<Response<pb::ListEpisodesResponse>, Status> {
        self.unary(
            "ListEpisodes",
            req,
            |_| String::new(),
            |core, t, r| async move { core.list_episodes(&t, r).await },
        )
        .await
    }

    async fn end_episode(
        &self,
        req: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::Episode>, Status> {
        self.unary(
            "EndEpisode",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { core.end_episode(&t, &r.episode_id).await },
        )
        .await
    }

    async fn observe(
        &self,
        req: Request<pb::ObserveRequest>,
    ) -> Result<Response<pb::ObserveResponse>, Status> {
        self.unary(
            "Observe",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { Core::observe_detached(core, t, r).await },
        )
        .await
    }

    type DriveStream = DriveStream;

    async fn drive(
        &self,
        req: Request<tonic::Streaming<pb::ObserveRequest>>,
    ) -> Result<Response<Self::DriveStream>, Status> {
        let tenant = self.tenant(&req).map_err(Status::from)?;
        let core = self.core.clone();
        let mut inbound = req.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<pb::ObserveResponse, Status>>(4);
        let span = tracing::info_span!("grpc", method = "Drive", tenant = %tenant.id);
        tokio::spawn(
            async move {
                loop {
                    // A draining server ends the stream UNAVAILABLE between observations, so
                    // the robot reconnects to another replica.
                    let item = tokio::select! {
                        item = inbound.next() => item,
                        _ = core.drained() => {
                            core.metrics.count("grpc", "Drive", "UNAVAILABLE");
                            let _ = tx.send(Err(Status::from(crate::service::shutting_down()))).await;
                            break;
                        }
                    };
                    let Some(item) = item else { break };
                    let result = match item {
                        Ok(r) => Core::observe_detached(core.clone(), tenant.clone(), r)
                            .await
                            .map_err(|e| {
                                core.metrics.count("grpc", "Drive", e.code());
                                Status::from(e)
                            }),
                        Err(status) => Err(super::grpc_status::promised(status)),
                    };
                    let failed = result.is_err();
                    if result.is_ok() {
                        core.metrics.count("grpc", "Drive", "OK");
                    }
                    if tx.send(result).await.is_err() || failed {
                        // The client went away, or the stream ends with the error status.
                        break;
                    }
                }
            }
            .instrument(span),
        );
        let stream = tokio_stream::wrappers::ReceiverStream::new(rx);
        Ok(Response::new(Box::pin(stream) as DriveStream))
    }

    async fn get_usage(
        &self,
        req: Request<pb::GetUsageRequest>,
    ) -> Result<Response<pb::UsageReport>, Status> {
        self.unary(
            "GetUsage",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { core.usage(&t, r).await },
        )
        .await
    }

    async fn get_trace(
        &self,
        req: Request<pb::GetTraceRequest>,
    ) -> Result<Response<pb::Trace>, Status> {
        self.unary(
            "GetTrace",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { core.trace(&t, &r.episode_id).await },
        )
        .await
    }

    async fn get_map(
        &self,
        req: Request<pb::GetMapRequest>,
    ) -> Result<Response<pb::MapImage>, Status> {
        self.unary(
            "GetMap",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move { core.map(&t, &r.episode_id, r.include_grid).await },
        )
        .await
    }

    async fn get_decision_view(
        &self,
        req: Request<pb::GetDecisionViewRequest>,
    ) -> Result<Response<pb::DecisionView>, Status> {
        self.unary(
            "GetDecisionView",
            req,
            |r| r.episode_id.clone(),
            |core, t, r| async move {
                core.decision_view(&t, &r.episode_id, r.decision_index, &r.name)
                    .await
            },
        )
        .await
    }

    async fn get_budgets(
        &self,
        req: Request<pb::GetBudgetsRequest>,
    ) -> Result<Response<pb::BudgetReport>, Status> {
        self.unary(
            "GetBudgets",
            req,
            |_| String::new(),
            |core, t, _| async move { core.budgets(&t).await },
        )
        .await
    }
}
