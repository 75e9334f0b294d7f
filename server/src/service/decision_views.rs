//! The images each model stage was sent for a decision: kept after the decision commits
//! (when the episode's `keep_decision_images` is on, within `[decision_media]`), listed in
//! the trace (`Trace.kept_views`, apart from the decisions, which stay as answered), served one by one (`GetDecisionView`, the viewer), pruned by age.
use super::{Core, now_s};
use crate::decision::SentView;
use crate::error::ServiceError;
use crate::model::Stage;
use crate::store::{ViewListing, ViewRecord};
use crate::tenants::Tenant;
use lavira_proto::v1 as pb;

/// A stored stage name on the wire (a name this build does not know: unspecified).
fn pb_stage(stage: &str) -> pb::Stage {
    [Stage::LanguageAction, Stage::VisionAction]
        .into_iter()
        .find(|s| s.as_str() == stage)
        .map_or(pb::Stage::Unspecified, crate::decision::pb_stage)
}

/// The store's form of what the stages were sent.
pub(super) fn to_records(sent: Vec<SentView>) -> Vec<ViewRecord> {
    sent.into_iter()
        .map(|v| ViewRecord {
            name: v.name,
            stage: v.stage.as_str().to_string(),
            width: v.image.width,
            height: v.image.height,
            jpeg: v.image.jpeg.to_vec(),
        })
        .collect()
}

pub(super) fn kept_view(v: &ViewListing) -> pb::KeptView {
    pb::KeptView {
        name: v.name.clone(),
        stage: pb_stage(&v.stage).into(),
        width: v.width,
        height: v.height,
        bytes: v.bytes,
        decision_index: v.decision,
    }
}

impl Core {
    /// Keeps a committed decision's images. Best effort: the decision is committed and
    /// answered whatever happens here, so a failure is logged, not returned.
    pub(super) async fn keep_views(&self, episode: &str, decision: u32, views: Vec<ViewRecord>) {
        if views.is_empty() {
            return;
        }
        let cap = self.settings.decision_media.max_episode_bytes;
        let e = episode.to_string();
        if let Err(error) = self
            .blocking(move |s| s.put_views(&e, decision, &views, now_s(), cap))
            .await
        {
            tracing::warn!(%episode, decision, %error, "keeping the decision's images failed");
        }
    }

    /// One kept image of a decision of the caller's episode.
    pub async fn decision_view(
        &self,
        tenant: &Tenant,
        id: &str,
        decision: u32,
        name: &str,
    ) -> Result<pb::DecisionView, ServiceError> {
        crate::field_limits::check_bytes("name", name, crate::field_limits::MAX_ID_BYTES)?;
        let (record, _) = self.summary(tenant, id).await?;
        let (e, n) = (record.id.clone(), name.to_string());
        let view = self
            .blocking(move |s| s.view(&e, decision, &n))
            .await?
            .ok_or_else(|| {
                ServiceError::not_found(format!(
                    "view {name:?} of decision {decision} of episode {id} (not kept, pruned, \
                     or no such decision)"
                ))
            })?;
        Ok(pb::DecisionView {
            episode_id: record.id,
            decision_index: decision,
            name: view.name,
            stage: pb_stage(&view.stage).into(),
            jpeg: view.jpeg,
            width: view.width,
            height: view.height,
        })
    }

    /// Deletes the images older than `[decision_media] max_age_s` (0: none); returns how many.
    pub async fn prune_old_views(&self) -> Result<u64, ServiceError> {
        let age = self.settings.decision_media.max_age_s;
        if age <= 0.0 {
            return Ok(0);
        }
        let before = now_s() - age;
        self.blocking(move |s| s.prune_views(before)).await
    }
}
